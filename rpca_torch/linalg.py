"""Weighted neighbourhood statistics and the smallest eigenpair of their covariance."""

from __future__ import annotations

import math

import torch

from ._types import EIGEN_SOLVERS  # noqa: F401  (re-exported: the solvers this module offers)


def weighted_mean_cov(points: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted mean and covariance of each neighbourhood (eq. 4-5 of the paper).

    The covariance is formed from points centred on their weighted mean (never
    as E[xx^T] - mu mu^T, which cancels catastrophically in float32), one distinct
    entry at a time as a weighted sum over k, so no (..., k, D, D) outer products are built.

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
    coords = points.unbind(-1)  # (..., k) each: elementwise products and sums over k, no strided D-reductions
    mean = [(weights * x).sum(-1) for x in coords]
    centred = [x - m[..., None] for x, m in zip(coords, mean, strict=True)]
    weighted = [weights * x for x in centred]
    dim = len(coords)
    entries = [[None] * dim for _ in range(dim)]
    for i in range(dim):
        for j in range(i, dim):
            entries[i][j] = entries[j][i] = (weighted[i] * centred[j]).sum(-1)
    mean = torch.stack(mean, -1)
    cov = torch.stack([torch.stack(row, -1) for row in entries], -2)
    return mean, cov


def resolve_eigen_solver(solver: str, dim: int) -> str:
    """The solver ``solver`` names for D x D matrices.

    ``"auto"`` means the closed form for 3 x 3 matrices (4.3x faster than eigh on CPU, the whole filter 1.4x:
    docs/choices.md), eigh otherwise.
    """
    if solver == "auto":
        return "closed_form" if dim == 3 else "eigh"
    if solver == "closed_form" and dim != 3:
        raise ValueError(f"eigen_solver 'closed_form' solves 3 x 3 matrices only, got {dim} x {dim}")
    return solver


Vec = tuple[torch.Tensor, ...]  # vectors as their components, each (...,): elementwise ops, not strided reductions
Sym3 = tuple[torch.Tensor, ...]  # symmetric 3 x 3 matrices as their entries (a00, a01, a02, a11, a12, a22), each (...,)


def _upper(cov: torch.Tensor) -> Sym3:
    """The six distinct entries of symmetric matrices cov (..., 3, 3), each copied contiguous: no strided arithmetic."""
    return tuple(cov[..., i, j].contiguous() for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))


def _dot(a: Vec, b: Vec) -> torch.Tensor:
    total = a[0] * b[0]
    for x, y in zip(a[1:], b[1:], strict=True):
        total = total + x * y
    return total


def vector_length(v: torch.Tensor) -> torch.Tensor:
    """|v| (...,) of vectors v (..., D), with a zero gradient where v = 0, as torch.linalg.vector_norm.

    Summed component by component: on a CPU a reduction over a last axis of 2 or 3 is a slow strided
    one. |v| = s r with s = |v|^2 and r = 1 / sqrt(max(s, tiny)): exactly 0 at v = 0, within 2 ulp of
    sqrt(s) for s >= tiny. The gradient flows through s alone, as d|v| = r ds / 2: finite at v = 0,
    where sqrt's backward is 0 / 0, and without torch.where, which on a CPU costs about 20
    multiplications on a million values. First order only: a second derivative would treat r as a
    constant and be wrong. Every caller's graph also runs through the eigen solve, whose backward
    refuses second order outright (:class:`_SmallestEigenpair`).
    """
    coords = v.unbind(-1)
    squared = _dot(coords, coords)
    length = squared * squared.detach().clamp_min(torch.finfo(v.dtype).tiny).rsqrt()
    return 0.5 * length + 0.5 * length.detach()  # the value s r exactly; the gradient half of s r's


def _cross(a: Vec, b: Vec) -> Vec:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def _where(condition: torch.Tensor, a: Vec, b: Vec) -> Vec:
    return tuple(torch.where(condition, x, y) for x, y in zip(a, b, strict=True))


def _unit(v: Vec) -> Vec:
    length = _dot(v, v).sqrt()
    return tuple(x / length for x in v)


def _matvec(a: Sym3, v: Vec) -> Vec:
    a00, a01, a02, a11, a12, a22 = a
    x, y, z = v
    return a00 * x + a01 * y + a02 * z, a01 * x + a11 * y + a12 * z, a02 * x + a12 * y + a22 * z


def _longest(vectors: list[Vec]) -> tuple[Vec, torch.Tensor]:
    """The longest of the vectors (the first of equals), and its squared length."""
    best, best_length = vectors[0], _dot(vectors[0], vectors[0])
    for v in vectors[1:]:
        length = _dot(v, v)
        longer = length > best_length
        best, best_length = _where(longer, v, best), torch.where(longer, length, best_length)
    return best, best_length


def _perpendicular(v: Vec) -> Vec:
    """A non-zero vector orthogonal to v: v x e with e the axis least aligned with v; e_x where v is zero."""
    x, y, z = (c.abs() for c in v)
    zero = torch.zeros_like(x)
    least_x, least_y = (x <= y) & (x <= z), y <= z
    crossed = _where(least_x, (zero, v[2], -v[1]), _where(least_y, (-v[2], zero, v[0]), (v[1], -v[0], zero)))
    return _where(_dot(v, v) > 0, crossed, (torch.ones_like(x), zero, zero))


def _orthonormal_basis(n: Vec) -> tuple[Vec, Vec]:
    """Two unit vectors that make an orthonormal basis with unit n, without branches.

    Duff et al., "Building an Orthonormal Basis, Revisited" (JCGT 6(1), 2017), listing 3:
    accurate to a few eps for every unit n, the sign flip keeping 1 / (sign + z) away from 0.
    """
    x, y, z = n
    sign = torch.copysign(torch.ones_like(z), z)
    a = -1.0 / (sign + z)
    b = x * y * a
    return (1.0 + sign * x * x * a, sign * b, -sign * x), (b, sign + y * y * a, -y)


def _null_vector(a: Sym3, value: torch.Tensor) -> Vec:
    """A unit vector in the null space of a - value I, singular, for a scaled to |a| <= 1.

    The longest cross product of two rows; where a - value I has rank 1 (two equal
    eigenvalues) a vector orthogonal to its longest row; where it is zero, e_x.
    """
    a00, a01, a02, a11, a12, a22 = a
    rows = (a00 - value, a01, a02), (a01, a11 - value, a12), (a02, a12, a22 - value)
    crossed, length = _longest([_cross(rows[0], rows[1]), _cross(rows[0], rows[2]), _cross(rows[1], rows[2])])
    tiny = torch.finfo(value.dtype).eps ** 2  # |a| <= 1, so a cross product this small is rounding
    return _unit(_where(length > tiny, crossed, _perpendicular(_longest(list(rows))[0])))


def _scaled(cov: torch.Tensor) -> tuple[Sym3, torch.Tensor]:
    """The entries of cov (..., 3, 3) over s, s (...,) its largest |entry| (1 for a zero matrix), and s."""
    entries = _upper(cov)
    scale = entries[0].abs()
    for entry in entries[1:]:
        scale = torch.maximum(scale, entry.abs())
    scale = torch.where(scale > 0, scale, 1.0)
    return tuple(entry / scale for entry in entries), scale


def _eigvalsh3_scaled(a: Sym3) -> Vec:
    """Ascending eigenvalues of symmetric a with |entries| <= 1 (trigonometric method)."""
    a00, a01, a02, a11, a12, a22 = a
    q = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = ((b00 * b00 + b11 * b11 + b22 * b22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6).sqrt()
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    half_det = det / (2 * torch.where(p > 0, p, 1.0) ** 3)
    phi = torch.acos(half_det.clamp(-1.0, 1.0)) / 3
    largest = q + 2 * p * torch.cos(phi)
    smallest = q + 2 * p * torch.cos(phi + 2 * math.pi / 3)
    return smallest, 3 * q - smallest - largest, largest


def eigvalsh3(cov: torch.Tensor) -> torch.Tensor:
    """Ascending eigenvalues (..., 3) of symmetric matrices (..., 3, 3), closed form, scale-normalised."""
    a, scale = _scaled(cov)
    return torch.stack(_eigvalsh3_scaled(a), -1) * scale[..., None]


def _eigenpairs_closed_form(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The eigen decomposition of symmetric 3 x 3 matrices in closed form.

    Ascending eigenvalues (..., 3), the smallest one's eigenvector (..., 3) and the other
    two eigenvectors (..., 3, 2) of symmetric matrices cov (..., 3, 3).

    Scale-normalised first, so no tolerance depends on the coordinates' units. A null vector
    of a - l I is only accurate where l is isolated (where two eigenvalues tie, a - l I has
    rank 1 and the cross products of its rows are rounding noise). So the vector of the
    isolated extreme eigenvalue, l_0 if l_1 - l_0 >= l_2 - l_1 else l_2, is found first (its
    trigonometric value is accurate to eps of the scale even where the other two tie, so no
    refinement is needed), and the other two as the axes of the 2 x 2
    restriction of a to the plane orthogonal to it (Eberly's deflation, "A Robust
    Eigensolver for 3 x 3 Symmetric Matrices"), from half-angle formulas
    (:func:`_major_axis_2x2`); where those two eigenvalues tie, any orthonormal pair of that
    plane is right. Written on the matrices' entries and the vectors' components, each
    (...,), as elementwise arithmetic: on a CPU about 2.5x faster than the same steps on
    (..., 3) vectors, whose length-3 reductions and stacks dominate (16 x 65,536 matrices, 2 cores).
    """
    a, scale = _scaled(cov)
    values = _eigvalsh3_scaled(a)
    low_isolated = values[1] - values[0] >= values[2] - values[1]
    first = _null_vector(a, torch.where(low_isolated, values[0], values[2]))
    u, w = _orthonormal_basis(first)
    aw = _matvec(a, w)
    cos, sin = _major_axis_2x2(_dot(u, _matvec(a, u)), _dot(w, aw), _dot(u, aw))
    major = tuple(cos * x + sin * y for x, y in zip(u, w, strict=True))
    minor = tuple(cos * y - sin * x for x, y in zip(u, w, strict=True))
    v0 = torch.stack(_where(low_isolated, first, minor), -1)
    v1 = torch.stack(_where(low_isolated, minor, major), -1)
    v2 = torch.stack(_where(low_isolated, major, first), -1)
    return torch.stack(values, -1) * scale[..., None], v0, torch.stack([v1, v2], -1)


def _major_axis_2x2(m00: torch.Tensor, m11: torch.Tensor, m01: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(cos t, sin t), each (...,), of the larger eigenvalue's eigenvector of [[m00, m01], [m01, m11]].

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
    return torch.where(tie, 1.0, cos), torch.where(tie, 0.0, sin)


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
