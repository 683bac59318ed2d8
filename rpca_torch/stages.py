"""The paper's per-neighbourhood stages, and the sharp variant's, as small pure functions of tensors.

All coordinates here are relative to the plain mean m of the neighbourhood,
which keeps float32 exact for clouds far from the origin.
"""

from __future__ import annotations

import math

import torch

from .linalg import vector_length

Strength = float | torch.Tensor  # a float, or a 0-dim tensor when learned

# A distance to the mean below this fraction of the neighbourhood's mean
# distance counts as this fraction: it bounds a weight to a finite multiple of
# the others, scale-free, and gives identical points equal weights.
WEIGHT_FLOOR = 1e-3


def robust_weights(
    centred: torch.Tensor, mask: torch.Tensor | None, weighting: str, exponent: Strength = 1.0
) -> torch.Tensor:
    """Weights of the neighbours (eq. 3): w_i proportional to 1/d_i, d_i = |p_i - m|, summing to 1.

    Args:
        centred: (..., k, D) neighbours minus their plain mean m.
        mask: (..., k) True for real neighbours, at least one per row; None when all are.
        weighting: "inverse" (the paper) or "uniform" (classic PCA).
        exponent: alpha in w_i proportional to d_i^-alpha (1 is the paper; a tensor to learn it).

    Returns:
        (..., k) weights, zero where ``mask`` is False.

    Written as u_i = f / max(d_i, f) with the floor f = WEIGHT_FLOOR * mean_i d_i,
    which equals (1/d_i) up to the normalisation and stays in (0, 1], so it
    neither overflows for tiny coordinates nor underflows for huge ones.

    >>> robust_weights(torch.tensor([[-1.0, 0.0], [3.0, 0.0]]), None, "inverse")
    tensor([0.7500, 0.2500])
    """
    maskf = None if mask is None else mask.to(centred.dtype)
    count = centred.shape[-2] if maskf is None else maskf.sum(-1, keepdim=True)
    if weighting == "uniform":
        return centred.new_full(centred.shape[:-1], 1.0 / count) if maskf is None else maskf / count
    dist = vector_length(centred)
    if maskf is not None:
        dist = dist * maskf
    floor = WEIGHT_FLOOR * dist.sum(-1, keepdim=True) / count
    floor = torch.where(floor > 0, floor, 1.0)  # all neighbours at m: any floor gives equal weights
    inverse = floor / torch.maximum(dist, floor)
    if not (isinstance(exponent, float) and exponent == 1.0):
        inverse = inverse.pow(exponent)
    if maskf is not None:
        inverse = inverse * maskf
    return inverse / inverse.sum(-1, keepdim=True)


def feature_shift(weighted_mean: torch.Tensor, normal: torch.Tensor, strength: Strength = 1.0) -> torch.Tensor:
    """Shift the weighted mean along the normal (eq. 6-7): p' = p_w + strength t n (strength 1: the paper).

    t = mean_i n . (p_i - p_w) is the plain mean of the normal offsets; since
    the mean of the p_i is m, t = n . (m - p_w) = -n . p_w in coordinates
    relative to m. So p' is p_w projected onto the plane through m.

    Args:
        weighted_mean: (..., D) p_w - m.
        normal: (..., D) unit normals n.
        strength: the shift's factor (a float or a 0-dim tensor).

    Returns:
        (..., D) p' - m.
    """
    t = -(normal * weighted_mean).sum(-1, keepdim=True)
    return weighted_mean + (strength * t) * normal


def shrink_back(
    point: torch.Tensor, fitted: torch.Tensor, normal: torch.Tensor, strength: Strength = 1.0
) -> torch.Tensor:
    """Shrinkage prevention (eq. 8-9): p' plus ``strength`` times the tangential part of p - p'.

    With strength 1 (the paper) that is p projected onto the plane through p' with normal n.

    Args:
        point: (..., D) the original point p (any common origin).
        fitted: (..., D) p' (same origin).
        normal: (..., D) unit normals n.
        strength: 1 the paper, 0 no shrinkage prevention; a tensor to learn it.

    Returns:
        (..., D) p - ((p - p') . n) n - (1 - strength) (tangential part of p - p').
    """
    offset = ((point - fitted) * normal).sum(-1, keepdim=True)
    projected = point - offset * normal
    if isinstance(strength, float) and strength == 1.0:
        return projected
    return projected - (1.0 - strength) * (projected - fitted)


def normal_agreement(
    normal: torch.Tensor, neighbour_normals: torch.Tensor, mask: torch.Tensor | None, sharpness_angle: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """How much each neighbour's normal counts as the point's own (the sharp variant's range kernel).

    psi_j = exp(-((1 - |n . n_j|) / (1 - cos angle))^2), the normal kernel of CGAL's
    ``bilateral_smooth_point_set`` (Huang et al. 2013) made sign-blind: 1 for parallel normals,
    exp(-1) at ``sharpness_angle``, and below 1e-8 at twice that angle, so the other side of an
    edge sharper than it drops out.

    Args:
        normal: (..., D) unit normals n (zero where unknown: every psi_j is then 0).
        neighbour_normals: (..., k, D) the neighbours' unit normals n_j.
        mask: (..., k) True for real neighbours; None when all are.
        sharpness_angle: degrees, in (0, 90).

    Returns:
        psi (..., k), zero where ``mask`` is False, and the signs (..., k) of n . n_j (+1 for 0),
        which orient each n_j like n.
    """
    cos = torch.einsum("...d,...kd->...k", normal, neighbour_normals)
    width = 1.0 - math.cos(math.radians(sharpness_angle))
    psi = torch.exp(-((1.0 - cos.abs()) / width).square())
    known = normal.detach().abs().amax(-1, keepdim=True) > 0  # in float64 exp(-1/width^2) is not yet 0
    psi = psi * (known if mask is None else known & mask).to(psi.dtype)
    return psi, torch.where(cos < 0, -1.0, 1.0).to(cos.dtype)


def plane_agreement(
    point: torch.Tensor, neighbours: torch.Tensor, neighbour_normals: torch.Tensor, variance: torch.Tensor, scale: float
) -> torch.Tensor:
    """How well each neighbour's tangent plane passes through the point (the sharp variant's residual kernel).

    rho_j = exp(-((p_j - p) . n_j)^2 / (scale^2 v)), with v a residual variance of the fits near p:
    planes that miss p by much more than the noise count little, as in robust implicit MLS
    (Oztireli et al. 2009). Where v is 0 (a noiseless plane) only planes through p count.

    Args:
        point: (..., D) the point p.
        neighbours: (..., k, D) its neighbours p_j (same origin).
        neighbour_normals: (..., k, D) their unit normals n_j.
        variance: (...,) v, the noise variance (a smallest eigenvalue of a weighted covariance nearby).
        scale: how many standard deviations of residual still count (exp(-1) there).

    Returns:
        (..., k) rho, 1 for a plane through p.
    """
    offsets = torch.einsum("...kd,...kd->...k", neighbours - point[..., None, :], neighbour_normals)
    spread = (scale * scale * variance)[..., None].clamp_min(torch.finfo(offsets.dtype).tiny)
    return torch.exp(-offsets.square() / spread)


def filtered_normal(neighbour_normals: torch.Tensor, psi: torch.Tensor, signs: torch.Tensor) -> torch.Tensor:
    """One round of bilateral normal filtering: the unit sum_j psi_j s_j n_j.

    Args:
        neighbour_normals: (..., k, D) unit normals n_j of the neighbours.
        psi: (..., k) the neighbours' agreement weights, from :func:`normal_agreement`.
        signs: (..., k) the signs that turn each n_j towards the point's own normal, from there too.

    Returns:
        (..., D) unit normals; zero where no neighbour agrees (every psi_j 0).
    """
    total = torch.einsum("...k,...kd->...d", psi * signs, neighbour_normals)
    length = torch.linalg.vector_norm(total, dim=-1, keepdim=True)
    return torch.where(length > 0, total / length.clamp_min(torch.finfo(total.dtype).tiny), 0.0)


def planes_projection(
    point: torch.Tensor, neighbours: torch.Tensor, neighbour_normals: torch.Tensor, psi: torch.Tensor
) -> torch.Tensor:
    """The sharp variant's position update: p moved onto the agreeing neighbours' tangent planes.

    p + sum_j psi_j ((p_j - p) . n_j) n_j / sum_j psi_j. With every n_j = n and psi_j = 1 this is
    p - ((p - m) . n) n, the paper's shift and shrinkage prevention (eq. 6-9: p projected onto the
    plane through the plain mean m); here each neighbour keeps its own plane and only neighbours
    on the point's side of an edge count, so points near an edge stay on their face.

    Args:
        point: (..., D) the point p.
        neighbours: (..., k, D) its neighbours p_j (same origin).
        neighbour_normals: (..., k, D) their unit normals n_j.
        psi: (..., k) :func:`normal_agreement` of the point's normal with the n_j.

    Returns:
        (..., D) the moved point; p itself where every psi_j is 0.
    """
    offsets = torch.einsum("...kd,...kd->...k", neighbours - point[..., None, :], neighbour_normals)
    total = psi.sum(-1, keepdim=True)
    move = torch.einsum("...k,...kd->...d", psi * offsets, neighbour_normals)
    return point + torch.where(total > 0, move / total.clamp_min(torch.finfo(move.dtype).tiny), 0.0)


def best_plane(
    point: torch.Tensor,
    centres: torch.Tensor,
    normals: torch.Tensor,
    variances: torch.Tensor,
    mask: torch.Tensor | None,
    residual_weight: float,
) -> torch.Tensor:
    """The normal of the candidate plane that best explains the point (the sharp variant's output normals).

    Of the fitted planes of the point's neighbours, the one of least v_j + residual_weight * ((p - c_j) . n_j)^2:
    flat (small residual variance v_j) and passing through p. Near an edge that is a fit lying wholly
    on p's face, where p's own neighbourhood straddles the edge: the shifted-neighbourhood idea of Cao
    et al. ("Normal estimation via shifted neighborhood for point cloud", J. Comput. Appl. Math. 2018),
    with this score of ours. Meant for points already denoised: on noisy points the residual term
    favours planes tilted through the noise.

    Args:
        point: (..., D) the point p.
        centres: (..., c, D) the c candidate planes' points c_j (their weighted means).
        normals: (..., c, D) their unit normals n_j; a zero normal (a fit with no extent) never wins.
        variances: (..., c) their residual variances v_j (smallest eigenvalues).
        mask: (..., c) True for real candidates; None when all are.
        residual_weight: how much p's squared distance to a plane counts against its variance.

    Returns:
        (..., D) the winning n_j; zero where no candidate is known.
    """
    residual = torch.einsum("...cd,...cd->...c", point[..., None, :] - centres, normals)
    score = variances + residual_weight * residual.square()
    known = normals.detach().abs().amax(-1) > 0
    known = known if mask is None else known & mask
    best = torch.where(known, score.detach(), math.inf).argmin(-1, keepdim=True)
    winner = torch.gather(normals, -2, best[..., None].expand(*best.shape, normals.shape[-1])).squeeze(-2)
    return winner * known.any(-1, keepdim=True).to(winner.dtype)


def spread_step(
    point: torch.Tensor, neighbours: torch.Tensor, normal: torch.Tensor, width: torch.Tensor, mask: torch.Tensor | None
) -> torch.Tensor:
    """One round of ``spread``: p pushed away from its nearest neighbours within its tangent plane, along the surface.

    The push is sum_j g_j (p - p_j) / k with g_j = exp(-|p - p_j|^2 / h^2), less its part along n: the
    repulsion of WLOP (Huang et al. 2009, "Consolidation of unorganized point clouds for surface
    reconstruction") kept in the tangent plane, as edge-aware resampling does (Huang et al. 2013), and
    divided by the number k of neighbours rather than by sum_j g_j, so that a point far from all of them (an
    outlier) stays where it is. The move then follows the surface instead of the plane: p's height
    along n changes by H(push) - H(0), where H(t) is the mean height of the neighbours over p's
    tangent plane, weighted by exp(-|t_j - t|^2 / h^2) of their tangential offsets t_j: a point of a
    sphere stays near the sphere, a point of a plane in it.

    Args:
        point: (..., D) the point p.
        neighbours: (..., k, D) its k nearest p_j (same origin), p itself not among them.
        normal: (..., D) p's unit normal n; zero where unknown (p does not move).
        width: (...,) h, the kernel width (a multiple of the point spacing).
        mask: (..., k) True for real neighbours; None when all are.

    Returns:
        (..., D) the moved point.
    """
    away = point[..., None, :] - neighbours
    scale = width.square()[..., None].clamp_min(torch.finfo(point.dtype).tiny)
    kernel = torch.exp(-away.square().sum(-1) / scale)
    count = away.shape[-2]
    if mask is not None:
        kernel = kernel * mask.to(kernel.dtype)
        count = mask.sum(-1, keepdim=True).clamp_min(1).to(kernel.dtype)
    push = torch.einsum("...k,...kd->...d", kernel, away) / count
    along = (push * normal).sum(-1, keepdim=True)
    known = normal.detach().abs().amax(-1, keepdim=True) > 0
    push = torch.where(known, push - along * normal, 0.0)
    heights = -torch.einsum("...kd,...d->...k", away, normal)
    tangential = -away - heights[..., None] * normal[..., None, :]
    rise = _mean_height(tangential, heights, push, scale, mask) - _mean_height(
        tangential, heights, torch.zeros_like(push), scale, mask
    )
    return point + push + rise[..., None] * normal


def _mean_height(
    tangential: torch.Tensor, heights: torch.Tensor, at: torch.Tensor, scale: torch.Tensor, mask: torch.Tensor | None
) -> torch.Tensor:
    """The neighbours' mean height H(at) (...,), weighted by exp(-|t_j - at|^2 / scale); 0 where none counts.

    Args:
        tangential: (..., k, D) the neighbours' tangential offsets t_j.
        heights: (..., k) their heights.
        at: (..., D) the tangential position.
        scale: (..., 1) the kernel's h^2.
        mask: (..., k) True for real neighbours; None when all are.
    """
    kernel = torch.exp(-(tangential - at[..., None, :]).square().sum(-1) / scale)
    if mask is not None:
        kernel = kernel * mask.to(kernel.dtype)
    total = kernel.sum(-1)
    return torch.where(total > 0, (kernel * heights).sum(-1) / total.clamp_min(torch.finfo(total.dtype).tiny), 0.0)
