"""The paper's per-neighbourhood stages as small pure functions of tensors.

All coordinates here are relative to the plain mean m of the neighbourhood,
which keeps float32 exact for clouds far from the origin.
"""

from __future__ import annotations

from typing import Optional, Union

import torch

Strength = Union[float, torch.Tensor]  # a float, or a 0-dim tensor when learned

# A distance to the mean below this fraction of the neighbourhood's mean
# distance counts as this fraction: it bounds a weight to a finite multiple of
# the others, scale-free, and gives identical points equal weights.
WEIGHT_FLOOR = 1e-3


def robust_weights(
    centred: torch.Tensor, mask: Optional[torch.Tensor], weighting: str, exponent: Strength = 1.0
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
    dist = torch.linalg.vector_norm(centred, dim=-1)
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

    Returns:
        (..., D) p' - m.
    """
    t = -(normal * weighted_mean).sum(-1, keepdim=True)
    return weighted_mean + (strength * t) * normal


def shrink_back(point: torch.Tensor, fitted: torch.Tensor, normal: torch.Tensor, strength: Strength = 1.0) -> torch.Tensor:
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
