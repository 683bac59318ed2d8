"""Neighbourhood sizes and the noise level, estimated from the data.

The sizes are per cloud for k="auto" and per point for k="adaptive".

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
# k="auto" (choose_cloud_sizes): per cloud, the largest of AUTO_K_CANDIDATES at which the
# AUTO_K_QUANTILE of the points' plane residuals is at most a slack times the cloud's median
# residual at AUTO_K_REFERENCE neighbours (the noise floor). The slack is AUTO_K_SLACK, or
# AUTO_K_SLACK_NOISY for a cloud whose input is noise-bound: the median ratio of the two smallest
# eigenvalues at AUTO_K_ISOTROPY_SIZE neighbours is at least AUTO_K_ISOTROPY (the neighbourhoods
# are nearly as thick as they are wide, so the floor at 12 underestimates the noise).
# Calibrated on synthetic shapes and the training meshes (bunny, cow, spot) only: docs/auto_k.md.
AUTO_K_CANDIDATES = (8, 12, 16, 24, 32, 48, 64, 96)
AUTO_K_REFERENCE = 12
AUTO_K_QUANTILE = 0.9
AUTO_K_SLACK = 4.0
AUTO_K_SLACK_NOISY = 8.0
AUTO_K_ISOTROPY_SIZE = 24
AUTO_K_ISOTROPY = 0.4
# With iterations="auto", a noise-bound cloud gets a second pass (never more) where the size
# chosen on the first pass's output is at least AUTO_K_KEEP_GOING of the first's.
AUTO_K_KEEP_GOING = 2 / 3
AUTO_K_MAX_PASSES = 2
# Rows per cloud (about) whose residuals k="auto" measures; more change the quantiles little.
AUTO_K_SAMPLE = 16384
# The median absolute deviation of a Gaussian times this is its standard deviation.
MAD_TO_SIGMA = 1.4826
# The noise level reported per cloud: from the plane residuals of the 16 nearest (the paper's k).
NOISE_NEIGHBOURS = 16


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


def choose_cloud_sizes(
    eigenvalues: torch.Tensor,
    candidates: Sequence[int],
    available: torch.Tensor,
    cloud: torch.Tensor,
    num_clouds: int,
    noisy: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The neighbourhood size k="auto" uses for each cloud, and each cloud's regime.

    Per cloud (num_clouds,), the size k="auto" uses: the largest candidate whose residual quantile
    the cloud's noise floor explains (module constants above); the smallest candidate if none does.

    Args:
        eigenvalues: (M, C, D) ascending covariance eigenvalues of each row's first s neighbours
            for each candidate s (:func:`prefix_eigenvalues`).
        candidates: the C ascending sizes, AUTO_K_REFERENCE and AUTO_K_ISOTROPY_SIZE among them.
        available: (M,) real neighbours of each row; a cloud's sizes stop at its fewest.
        cloud: (M,) cloud id of each row.
        num_clouds: B, the number of clouds (ids 0 to B - 1).
        noisy: (num_clouds,) bool, each cloud's regime; None: decide it from these eigenvalues
            (a cloud keeps the regime of its input for every pass).

    Returns:
        the sizes (num_clouds,) and the regimes (num_clouds,) bool, True where noise-bound.

    Noise makes the residual flat in k, curvature makes it grow like k^2: a quantile near the top
    (not the median) stops the growth at the edges and thin parts that a minority of points sit on.
    """
    candidates = list(candidates)
    lam = eigenvalues.clamp(min=0)
    residuals = lam[..., 0]
    sizes = torch.full((num_clouds,), candidates[0], dtype=torch.long, device=residuals.device)
    decide = noisy is None
    noisy = torch.zeros(num_clouds, dtype=torch.bool, device=residuals.device) if decide else noisy.clone()
    for b in cloud.unique().tolist():
        mine = cloud == b
        rows = residuals[mine]
        if decide:
            wide = lam[mine, candidates.index(AUTO_K_ISOTROPY_SIZE)]
            noisy[b] = bool(
                (wide[:, 0] / wide[:, 1].clamp(min=torch.finfo(wide.dtype).tiny)).median() >= AUTO_K_ISOTROPY
            )
        floor = rows[:, candidates.index(AUTO_K_REFERENCE)].median()
        # kthvalue, not torch.quantile, which refuses more than 2^24 elements.
        rank = max(1, min(len(rows), round(AUTO_K_QUANTILE * len(rows))))
        high = rows.kthvalue(rank, dim=0).values  # (C,)
        fits = (high <= (AUTO_K_SLACK_NOISY if bool(noisy[b]) else AUTO_K_SLACK) * floor).tolist()
        most = int(available[mine].min())
        chosen = [c for c, ok in zip(candidates, fits, strict=True) if ok and c <= most]
        sizes[b] = max(chosen) if chosen else min(candidates[0], most)
    return sizes, noisy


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
