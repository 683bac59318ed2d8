"""Outlier scores from the robust fit, and their removal.

A point far from the surface sits in a sparse neighbourhood and far from its neighbourhood's
plain mean, so the paper's robust weights give it little weight. The score combines both:

    s_i = (dbar_i / median_j dbar_j) * (k w_i)^(-1/2)

with dbar_i the mean distance to its k - 1 nearest other points and w_i its own robust weight
(eq. 3; k w_i is 1 for a point of average weight). The returned score is log s_i standardised
by the cloud's median and MAD, so a threshold reads as robust standard deviations.
"""

from __future__ import annotations

import torch

from . import _checks
from .adaptive import MAD_TO_SIGMA
from .batching import cloud_frame, compute_dtype, lengths_to_mask, to_padded
from .neighbors import knn
from .stages import robust_weights

# The smallest spread of the log scores. A cloud without outliers (a clean grid) has a tiny MAD
# and would turn its own boundary into "outliers" (all 116 boundary points of a 30 x 30 grid);
# with this floor a point needs e^(3 * 0.4) = 3.3x the typical score to pass the default
# threshold 3, which keeps all but the grid's 4 corners. Larger floors cost recall where there
# are many outliers (0.5: 0.57 instead of 0.82 at 20 %, benchmarks/outliers.py protocol).
MIN_LOG_SPREAD = 0.4


def outlier_scores(
    x: torch.Tensor,
    k: int = 16,
    lengths: torch.Tensor | None = None,
    batch: torch.Tensor | None = None,
    knn_backend: str = "auto",
) -> torch.Tensor:
    """Robust z-scores of the outlier score of each point; higher is more outlying.

    Args:
        x: (N, D) one cloud, (B, N, D) a padded batch, or (N, D) packed clouds with ``batch``
            (the layouts of :func:`rpca_torch.rpca_denoise`); each cloud is scored on its own.
        k: neighbourhood size, an integer >= 3 (a cloud with fewer points uses all of them).
        lengths: (B,) real points of each padded cloud.
        batch: (N,) sorted cloud id of each point of a packed input.
        knn_backend: as in :func:`rpca_torch.knn`.

    Returns:
        (N,) or (B, N) scores, x's layout without D; padding rows score 0.

    Computed in each cloud's unit frame, so any finite scale gives the same scores. Points whose
    neighbours all coincide with them (duplicates, such as the zeros of invalid depth pixels)
    score lowest and are left out of the median and MAD, so a cloud that is mostly duplicates
    keeps its surface; the MAD is floored at MIN_LOG_SPREAD.

    >>> x = torch.cat([torch.rand(500, 2) * torch.tensor([1.0, 0.01]), torch.tensor([[0.5, 0.5]])])
    >>> bool(outlier_scores(x, k=8).argmax() == 500)
    True
    """
    _checks.check_points(x)
    k = _checks.check_int(k, 3, "k")
    lengths, batch = _checks.check_lengths(lengths, x), _checks.check_batch(batch, x)
    padded, lengths, restore = to_padded(x.detach(), lengths, batch)
    _checks.check_finite(padded, lengths_to_mask(lengths, padded.shape[1]))
    scores = padded.new_zeros(padded.shape[:2])
    for b, n in enumerate(lengths.tolist()):
        scores[b, :n] = _cloud_scores(padded[b, :n], k, knn_backend)
    return restore(scores[..., None])[..., 0]


def _cloud_scores(x: torch.Tensor, k: int, knn_backend: str) -> torch.Tensor:
    """:func:`outlier_scores` of one cloud x (N, D)."""
    if len(x) < 2:
        return x.new_zeros(len(x))
    with torch.no_grad():
        points = x.to(compute_dtype(x.dtype))
        everything = torch.ones(1, len(points), dtype=torch.bool, device=points.device)
        centre, radius = cloud_frame(points[None], everything)
        points = (points - centre[0]) / radius[0]
        idx = knn(points, min(k, len(points)), backend=knn_backend)
        neighbourhood = points[idx]
        mean_distance = (neighbourhood[:, 1:] - points[:, None]).norm(dim=-1).mean(1)
        centred = neighbourhood - neighbourhood.mean(1, keepdim=True)
        own_weight = robust_weights(centred, None, "inverse")[:, 0] * idx.shape[1]
        spread_out = mean_distance > 0
        typical = spread_out if bool(spread_out.any()) else torch.ones_like(spread_out)
        tiny = torch.finfo(points.dtype).tiny
        reference = mean_distance[typical].median().clamp_min(tiny)
        score = torch.log(mean_distance.clamp_min(tiny) / reference) - 0.5 * torch.log(own_weight.clamp_min(tiny))
        centre = score[typical].median()
        spread = (MAD_TO_SIGMA * (score[typical] - centre).abs().median()).clamp_min(MIN_LOG_SPREAD)
        return ((score - centre) / spread).to(x.dtype)


def remove_outliers(
    x: torch.Tensor,
    k: int = 16,
    threshold: float = 3.0,
    lengths: torch.Tensor | None = None,
    batch: torch.Tensor | None = None,
    knn_backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Remove the points whose outlier score is above a threshold.

    The points of x whose :func:`outlier_scores` is at most ``threshold`` (a finite number,
    robust standard deviations), and the keep mask.

    Args:
        x: (N, D) one cloud, (B, N, D) a padded batch, or (N, D) packed clouds with ``batch``.
        k: neighbourhood size, an integer >= 3.
        threshold: the largest score kept, in robust standard deviations.
        lengths: (B,) real points of each padded cloud.
        batch: (N,) sorted cloud id of each point of a packed input.
        knn_backend: as in :func:`rpca_torch.knn`.

    Returns:
        (kept (M, D), keep): keep is (N,) bool, or (B, N) for a padded batch (padding rows
        False); kept is ``x[keep]``, for a batch the kept points packed cloud after cloud
        (``keep.sum(-1)`` of each padded cloud; ``batch[keep]`` their ids when packed).

    Open3D's ``remove_statistical_outlier`` returns the kept cloud and the kept *indices*; this
    returns a mask, ``keep.nonzero()`` gives the indices.
    """
    threshold = _checks.check_strength(threshold, "threshold")
    keep = outlier_scores(x, k, lengths, batch, knn_backend) <= threshold
    if lengths is not None:  # a padded batch's padding rows are never kept
        keep &= lengths_to_mask(_checks.check_lengths(lengths, x), x.shape[1])
    return x[keep], keep
