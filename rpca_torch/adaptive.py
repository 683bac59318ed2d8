"""Neighbourhood sizes chosen per point, and the noise level estimated from the data.

Both come from plain (uniform) PCA of prefixes of the sorted neighbourhoods: the k nearest
neighbours of a point, sorted by distance, contain its k' nearest for every k' < k, so all
candidate sizes are evaluated in one pass over the largest neighbourhood with cumulative sums.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import torch

from .linalg import eigvalsh3, smallest_eigenpair

K_CRITERIA = ("eigenentropy", "surface_variation")


def prefix_eigenvalues(points: torch.Tensor, neighbours: torch.Tensor, sizes: Sequence[int]) -> torch.Tensor:
    """Ascending covariance eigenvalues (M, len(sizes), D) of the first s neighbours, for each s.

    Args:
        points: (P, D) table; neighbours: (M, K) sorted indices, self first, no empty slots
            among the first max(sizes).

    Prefix sums of the coordinates and of their D (D + 1) / 2 distinct products, taken relative
    to the point itself (neighbourhoods are small, so the one-pass covariance keeps its digits).
    """
    with torch.no_grad():
        dim = points.shape[-1]
        local = points[neighbours[:, : max(sizes)]] - points[neighbours[:, :1]]  # (M, K, D)
        rows, cols = torch.triu_indices(dim, dim, device=points.device)
        first = torch.cumsum(local, 1)
        second = torch.cumsum(local[..., rows] * local[..., cols], 1)  # (M, K, D (D + 1) / 2)
        at = torch.as_tensor([s - 1 for s in sizes], device=points.device)
        count = torch.as_tensor(sizes, dtype=points.dtype, device=points.device)[None, :, None]
        mean = first[:, at] / count
        upper = second[:, at] / count - mean[..., rows] * mean[..., cols]
        cov = points.new_zeros(*upper.shape[:2], dim, dim)
        cov[..., rows, cols] = upper
        cov[..., cols, rows] = upper
        return eigvalsh3(cov) if dim == 3 else torch.linalg.eigvalsh(cov)


def neighbourhood_scores(eigenvalues: torch.Tensor, criterion: str) -> torch.Tensor:
    """Score (…,) of each candidate neighbourhood from its eigenvalues (…, D); lower is better.

    - "eigenentropy" (Weinmann et al. 2015): -sum e_i ln e_i of the normalised eigenvalues, lowest
      for the most structured (flattest or most linear) neighbourhood.
    - "surface_variation" (Pauly et al. 2002): l_0 / sum l_i, the normalised plane-fit residual.
    """
    lam = eigenvalues.clamp(min=0)
    total = lam.sum(-1, keepdim=True)
    share = lam / torch.where(total > 0, total, 1.0)
    if criterion == "surface_variation":
        return share[..., 0]
    return -(share * torch.log(share.clamp(min=torch.finfo(share.dtype).tiny))).sum(-1)


def choose_sizes(points: torch.Tensor, neighbours: torch.Tensor, candidates: Sequence[int], criterion: str) -> torch.Tensor:
    """Per neighbourhood (M,), the candidate size with the lowest score; a row with fewer real
    neighbours than a candidate cannot pick it."""
    available = (neighbours >= 0).sum(1)
    usable = [c for c in candidates if c <= neighbours.shape[1]]
    safe = torch.where(neighbours >= 0, neighbours, neighbours[:, :1])  # empty slots repeat the point
    scores = neighbourhood_scores(prefix_eigenvalues(points, safe, usable), criterion)
    sizes = torch.as_tensor(usable, device=points.device)
    scores = scores.masked_fill(sizes[None, :] > available[:, None], float("inf"))
    best = torch.where(torch.isfinite(scores).any(1), scores.argmin(1), 0)
    return torch.minimum(sizes[best], available)


def truncate(neighbours: torch.Tensor, sizes: torch.Tensor) -> torch.Tensor:
    """neighbours (M, K) with the slots at and beyond each row's size (M,) emptied (-1)."""
    slot = torch.arange(neighbours.shape[1], device=neighbours.device)
    return neighbours.masked_fill(slot[None, :] >= sizes[:, None], -1)


def noise_scale(points: torch.Tensor, neighbours: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Per neighbourhood (M,): the point's distance to its plain PCA plane and the neighbourhood's
    radius (distance to its farthest neighbour). The median of the first, over a cloud, times
    1.4826, estimates the noise's standard deviation (noise_level)."""
    with torch.no_grad():
        mask = neighbours >= 0
        nb = points[neighbours.clamp(min=0)]
        maskf = mask[..., None].to(points.dtype)
        mean = (nb * maskf).sum(1) / maskf.sum(1)
        centred = (nb - mean[:, None]) * maskf
        cov = centred.transpose(1, 2) @ centred
        _, normal = smallest_eigenpair(cov, "closed_form" if points.shape[-1] == 3 else "eigh")
        residual = ((points[neighbours[:, 0]] - mean) * normal).sum(-1).abs()
        radius = ((nb - nb[:, :1]).norm(dim=-1) * mask).amax(1)
    return residual, radius
