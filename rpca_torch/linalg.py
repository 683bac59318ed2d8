"""Weighted neighbourhood statistics and the smallest eigenpair of their covariance."""

from __future__ import annotations

import math

import torch

from ._types import EIGEN_SOLVERS  # noqa: F401  (re-exported: the solvers this module offers)


def weighted_mean_cov(points: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted mean and covariance of each neighbourhood (eq. 4-5 of the paper).

    The covariance is formed from points centred on their weighted mean (never
    as E[xx^T] - mu mu^T, which cancels catastrophically in float32), as one
    contraction over k, so no (..., k, D, D) outer products are built.

    Args:
        points: (..., k, D) neighbourhood coordinates, ideally already centred
            near the neighbourhood.
        weights: (..., k) non-negative weights summing to 1 over k.

    Returns:
        mean (..., D) = sum_i w_i p_i and cov (..., D, D) = sum_i w_i (p_i - mean)(p_i - mean)^T.

    >>> mean, cov = weighted_mean_cov(torch.tensor([[0.0, 0.0], [2.0, 0.0]]), torch.tensor([0.5, 0.5]))
    >>> mean, cov
    (tensor([1., 0.]), tensor([[1., 0.],
            [0., 0.]]))
    """
    mean = torch.einsum("...k,...kd->...d", weights, points)
    centred = points - mean[..., None, :]
    cov = torch.einsum("...k,...ki,...kj->...ij", weights, centred, centred)
    return mean, cov


def resolve_eigen_solver(solver: str, dim: int) -> str:
    """The solver ``solver`` names for D x D matrices.

    ``"auto"`` means the closed form for 3 x 3 matrices (3.3x faster than eigh on CPU, the whole filter 1.4x:
    docs/choices.md), eigh otherwise.
    """
    if solver == "auto":
        return "closed_form" if dim == 3 else "eigh"
    if solver == "closed_form" and dim != 3:
        raise ValueError(f"eigen_solver 'closed_form' solves 3 x 3 matrices only, got {dim} x {dim}")
    return solver


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _null_vector(m: torch.Tensor) -> torch.Tensor:
    """A unit vector (..., 3) in the null space of singular symmetric m (..., 3, 3), scaled to |m| <= 1.

    The largest cross product of two rows; where m has rank 1 (two equal
    eigenvalues) a vector orthogonal to its largest row; where m is zero, e_x.
    """
    rows = m.unbind(-2)
    crosses = torch.stack([_cross(rows[0], rows[1]), _cross(rows[0], rows[2]), _cross(rows[1], rows[2])], -2)
    vector = _largest(crosses)
    tiny = torch.finfo(m.dtype).eps ** 2  # |m| <= 1, so a cross product this small is rounding
    vector = torch.where(vector.square().sum(-1, keepdim=True) > tiny, vector, _perpendicular(_largest(m)))
    return vector / vector.norm(dim=-1, keepdim=True)


def _matvec(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """A batched 3 x 3 matrix-vector product, written out.

    A (..., 3, 3) times v (..., 3), written out: the same rounding for any batch size (a batched
    matmul may pick another kernel, and so other bits, by the number of matrices).
    """
    return a[..., 0] * v[..., :1] + a[..., 1] * v[..., 1:2] + a[..., 2] * v[..., 2:]


def _largest(vectors: torch.Tensor) -> torch.Tensor:
    """The longest of the vectors (..., n, 3), (..., 3)."""
    best = vectors.square().sum(-1).argmax(-1, keepdim=True)
    return torch.gather(vectors, -2, best[..., None].expand(*best.shape, 3)).squeeze(-2)


def _perpendicular(v: torch.Tensor) -> torch.Tensor:
    """A non-zero vector (..., 3) orthogonal to v (..., 3); e_x where v is zero."""
    axis = torch.nn.functional.one_hot(v.abs().argmin(-1), 3).to(v.dtype)  # the axis least aligned with v
    unit_x = torch.zeros_like(v)
    unit_x[..., 0] = 1.0
    return torch.where(v.square().sum(-1, keepdim=True) > 0, _cross(v, axis), unit_x)


def _scaled(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cov / s with s (...,) its largest |entry| (1 for a zero matrix), and s."""
    scale = cov.abs().amax((-2, -1))
    scale = torch.where(scale > 0, scale, 1.0)
    return cov / scale[..., None, None], scale


def _eigvalsh3_scaled(a: torch.Tensor) -> torch.Tensor:
    """Ascending eigenvalues (..., 3) of symmetric a (..., 3, 3) with |entries| <= 1 (trigonometric method)."""
    a00, a11, a22 = a[..., 0, 0], a[..., 1, 1], a[..., 2, 2]
    a01, a02, a12 = a[..., 0, 1], a[..., 0, 2], a[..., 1, 2]
    q = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = ((b00 * b00 + b11 * b11 + b22 * b22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6).sqrt()
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    half_det = det / (2 * torch.where(p > 0, p, 1.0) ** 3)
    phi = torch.acos(half_det.clamp(-1.0, 1.0)) / 3
    largest = q + 2 * p * torch.cos(phi)
    smallest = q + 2 * p * torch.cos(phi + 2 * math.pi / 3)
    return torch.stack([smallest, 3 * q - smallest - largest, largest], -1)


def eigvalsh3(cov: torch.Tensor) -> torch.Tensor:
    """Ascending eigenvalues (..., 3) of symmetric matrices (..., 3, 3), closed form, scale-normalised."""
    a, scale = _scaled(cov)
    return _eigvalsh3_scaled(a) * scale[..., None]


def _eigenpairs_closed_form(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The eigen decomposition of symmetric 3 x 3 matrices in closed form.

    Ascending eigenvalues (..., 3), the smallest one's eigenvector (..., 3) and the other
    two eigenvectors (..., 3, 2) of symmetric 3 x 3 matrices.

    Scale-normalised first, so no tolerance depends on the coordinates' units. A null vector
    of a - l I is only accurate where l is isolated (where two eigenvalues tie, a - l I has
    rank 1 and the cross products of its rows are rounding noise). So the vector of the
    isolated extreme eigenvalue, l_0 if l_1 - l_0 >= l_2 - l_1 else l_2, is found first (its
    trigonometric value is accurate to eps of the scale even where the other two tie, so no
    refinement is needed), and the other two as the axes of the 2 x 2
    restriction of a to the plane orthogonal to it (Eberly's deflation, "A Robust
    Eigensolver for 3 x 3 Symmetric Matrices"), from half-angle formulas
    (:func:`_major_axis_2x2`); where those two eigenvalues tie, any orthonormal pair of that
    plane is right.
    """
    a, scale = _scaled(cov)
    values = _eigvalsh3_scaled(a)
    eye = torch.eye(3, dtype=cov.dtype, device=cov.device)
    low_isolated = (values[..., 1] - values[..., 0] >= values[..., 2] - values[..., 1])[..., None]
    isolated = torch.where(low_isolated, values[..., :1], values[..., 2:])
    first = _null_vector(a - isolated[..., None] * eye)
    u = _perpendicular(first)
    u = u / u.norm(dim=-1, keepdim=True)
    w = _cross(first, u)
    au, aw = _matvec(a, u), _matvec(a, w)
    m00, m11, m01 = (u * au).sum(-1), (w * aw).sum(-1), (u * aw).sum(-1)
    cos, sin = _major_axis_2x2(m00, m11, m01)
    major, minor = cos * u + sin * w, cos * w - sin * u
    v0 = torch.where(low_isolated, first, minor)
    v1 = torch.where(low_isolated, minor, major)
    v2 = torch.where(low_isolated, major, first)
    return values * scale[..., None], v0, torch.stack([v1, v2], -1)


def _major_axis_2x2(m00: torch.Tensor, m11: torch.Tensor, m01: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(cos t, sin t), each (..., 1), of the larger eigenvalue's eigenvector of [[m00, m01], [m01, m11]].

    t = atan2(m01, (m00 - m11) / 2) / 2 through the half-angle formulas, each branch free of
    cancellation (torch's atan2 rounds differently for short and long tensors, which would make
    results depend on the chunk size); (1, 0) where the two eigenvalues tie.
    """
    half = 0.5 * (m00 - m11)
    radius = (half * half + m01 * m01).sqrt()  # |m| <= 1: no overflow
    tie = radius == 0
    radius = torch.where(tie, 1.0, radius)
    big = ((radius + half.abs()) / (2 * radius)).sqrt()  # cos t where half >= 0, else |sin t|
    other = m01 / (2 * radius * big)
    cos = torch.where(half >= 0, big, other.abs())
    sin = torch.where(half >= 0, other, torch.where(m01 < 0, -big, big))
    return torch.where(tie, 1.0, cos)[..., None], torch.where(tie, 0.0, sin)[..., None]


def _gap_floor(eigenvalues: torch.Tensor) -> torch.Tensor:
    """Smallest eigenvalue gap (…, 1) the backward divides by: sqrt(eps) of the matrix scale."""
    rel = torch.finfo(eigenvalues.dtype).eps ** 0.5
    return rel * eigenvalues.abs().amax(-1, keepdim=True)


class _SmallestEigenpair(torch.autograd.Function):
    """The smallest eigenpair; a backward that uses only the gaps to the smallest eigenvalue.

    For symmetric C with eigenpairs (l_j, v_j), l_0 smallest:
        d l_0 = v_0^T dC v_0,      d v_0 = -sum_{j>0} v_j (v_j^T dC v_0) / (l_j - l_0).
    Ties among the larger eigenvalues (a regular planar grid has l_1 = l_2),
    which make torch.linalg.eigh's own backward NaN, never enter. Gaps to l_0
    are floored at sqrt(eps) times the largest |l|; when the whole matrix is
    zero the normal is undefined and gets no gradient. The same backward
    serves both solvers. It is first order only: a backward asked to build its
    own graph (create_graph=True, for second-order gradients) raises instead of
    returning a second derivative without this term.
    """

    @staticmethod
    def forward(ctx, cov: torch.Tensor, solver: str) -> tuple[torch.Tensor, torch.Tensor]:
        if solver == "eigh":
            values, vectors = torch.linalg.eigh(cov)
            v0, others = vectors[..., :, 0], vectors[..., :, 1:]
        else:
            values, v0, others = _eigenpairs_closed_form(cov)
        ctx.save_for_backward(values, v0, others)
        return values[..., 0], v0

    @staticmethod
    def backward(ctx, grad_value: torch.Tensor, grad_vector: torch.Tensor):
        if torch.is_grad_enabled():  # create_graph=True: a graph of this backward is asked for
            raise RuntimeError(
                "rpca_torch's eigen solve is differentiable once: its backward has no derivative of its own, so "
                "create_graph=True (second-order gradients, Hessian-vector products, gradgradcheck) is not supported"
            )
        values, v0, others = ctx.saved_tensors
        gaps = torch.maximum(values[..., 1:] - values[..., :1], _gap_floor(values))
        positive = gaps > 0
        inverse_gaps = torch.where(positive, 1.0 / torch.where(positive, gaps, 1.0), 0.0)
        coeff = -(grad_vector[..., None, :] @ others)[..., 0, :] * inverse_gaps  # (..., D-1)
        direction = (others @ coeff[..., None])[..., 0] + grad_value[..., None] * v0  # (..., D)
        grad = direction[..., :, None] * v0[..., None, :]
        return 0.5 * (grad + grad.transpose(-1, -2)), None


def smallest_eigenpair(cov: torch.Tensor, solver: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """Smallest eigenvalue and its unit eigenvector of symmetric matrices.

    Args:
        cov: (..., D, D) symmetric matrices.
        solver: "eigh" (``torch.linalg.eigh``), "closed_form" (trigonometric
            3 x 3 solver, D = 3 only) or "auto" (closed form for D = 3).

    Returns:
        eigenvalue (...,) and eigenvector (..., D), differentiable with finite
        gradients when other eigenvalues tie (see :class:`_SmallestEigenpair`).
        The eigenvector's sign is arbitrary.

    >>> value, vector = smallest_eigenpair(torch.diag(torch.tensor([3.0, 1.0, 2.0])))
    >>> round(value.item(), 6), vector.abs().tolist()
    (1.0, [0.0, 1.0, 0.0])
    """
    return _SmallestEigenpair.apply(cov, resolve_eigen_solver(solver, cov.shape[-1]))
