"""Per-point neighbourhood sizes (k="adaptive") and the noise level, estimated from the data.

Both come from plain (uniform) PCA of prefixes of the sorted neighbourhoods: the k nearest
neighbours of a point, sorted by distance, contain its k' nearest for every k' < k, so all
candidate sizes are evaluated in one pass over the largest neighbourhood with cumulative sums.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ._types import K_CRITERIA  # noqa: F401  (re-exported: the criteria this module implements)
from .batching import gather_centred
from .linalg import eigvalsh3, smallest_eigenpair

# "residual": a neighbourhood fits the noise while its plane residual is at most this many times
# the cloud's median (measured on the mesh samples of benchmarks/quality.py, docs/beyond.md).
RESIDUAL_SLACK = 2.0
# The median absolute deviation of a Gaussian times this is its standard deviation.
MAD_TO_SIGMA = 1.4826


def cloud_medians(values: torch.Tensor, cloud: torch.Tensor, num_clouds: int) -> torch.Tensor:
    """Per cloud (num_clouds,), the median of values (M,) over its rows (cloud (M,) ids); 0 for a cloud without rows."""
    medians = values.new_zeros(num_clouds)
    for b in cloud.unique().tolist():
        medians[b] = values[cloud == b].median()
    return medians


def prefix_eigenvalues(points: torch.Tensor, neighbours: torch.Tensor, sizes: Sequence[int]) -> torch.Tensor:
    """Ascending covariance eigenvalues (M, len(sizes), D) of the first s neighbours, for each s.

    Args:
        points: (P, D) table.
        neighbours: (M, K) sorted indices, self first, no empty slots among the first max(sizes).
        sizes: the prefix sizes s, each at most K.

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


def candidate_scores(eigenvalues: torch.Tensor, criterion: str) -> torch.Tensor:
    """Per neighbourhood and candidate (M, C), from the eigenvalues (M, C, D), what :func:`choose_sizes` compares.

    - "residual": the plane-fit residual l_0 itself; the chosen size is the largest whose
      residual is still explained by noise (at most RESIDUAL_SLACK times the cloud's median
      residual at the middle size), so that flat parts get large neighbourhoods and edges,
      corners and fine detail small ones.
    - "eigenentropy" (Weinmann et al. 2015): -sum e_i ln e_i of the normalised eigenvalues,
      lowest for the most structured neighbourhood; lower is chosen.
    - "surface_variation" (Pauly et al. 2002): l_0 / sum l_i, the normalised plane-fit
      residual; lower is chosen.
    """
    lam = eigenvalues.clamp(min=0)
    if criterion == "residual":
        return lam[..., 0]
    total = lam.sum(-1, keepdim=True)
    share = lam / torch.where(total > 0, total, 1.0)
    if criterion == "surface_variation":
        return share[..., 0]
    return -(share * torch.log(share.clamp(min=torch.finfo(share.dtype).tiny))).sum(-1)


def choose_sizes(
    scores: torch.Tensor, candidates: Sequence[int], criterion: str, available: torch.Tensor, cloud: torch.Tensor
) -> torch.Tensor:
    """Per neighbourhood (M,), the chosen candidate size (see :func:`candidate_scores`).

    Args:
        scores: (M, C) from :func:`candidate_scores`.
        candidates: the C ascending sizes.
        criterion: one of K_CRITERIA, as for :func:`candidate_scores`.
        available: (M,) real neighbours of each row (a row never gets more).
        cloud: (M,) cloud id of each row (the "residual" reference is per cloud).
    """
    sizes = torch.as_tensor(candidates, device=scores.device)
    allowed = sizes[None, :] <= available[:, None]
    column = torch.arange(len(candidates), device=scores.device)
    if criterion == "residual":
        middle = len(candidates) // 2
        reference = cloud_medians(scores[:, middle], cloud, int(cloud.max()) + 1 if len(cloud) else 0)
        fits = (scores <= RESIDUAL_SLACK * reference[cloud][:, None]) & allowed
        best = torch.where(fits, column, -1).amax(1).clamp(min=0)
    else:
        best = torch.where(allowed, scores, float("inf")).argmin(1)
    return torch.minimum(sizes[best], available)


def truncate(neighbours: torch.Tensor, sizes: torch.Tensor) -> torch.Tensor:
    """Neighbours (M, K) with the slots at and beyond each row's size (M,) emptied (-1)."""
    slot = torch.arange(neighbours.shape[1], device=neighbours.device)
    return neighbours.masked_fill(slot[None, :] >= sizes[:, None], -1)


def noise_scale(points: torch.Tensor, neighbours: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each point's distance to its PCA plane and its neighbourhood's radius.

    Per neighbourhood (M,): the point's distance to its plain PCA plane and the neighbourhood's
    radius (distance to its farthest neighbour). The median of the first, over a cloud, times
    MAD_TO_SIGMA, estimates the noise's standard deviation (noise_level).
    """
    with torch.no_grad():
        mask, nb, mean, centred = gather_centred(points, neighbours, complete=False)
        cov = centred.transpose(1, 2) @ centred
        _, normal = smallest_eigenpair(cov, "closed_form" if points.shape[-1] == 3 else "eigh")
        residual = ((points[neighbours[:, 0]] - mean) * normal).sum(-1).abs()
        radius = ((nb - nb[:, :1]).norm(dim=-1) * mask).amax(1)
    return residual, radius
