"""Outlier scores from the robust fit, and their removal.

A point far from the surface sits in a sparse neighbourhood and far from its neighbourhood's
plain mean, so the paper's robust weights give it little weight. The score combines both:

    s_i = (dbar_i / median_j dbar_j) * (k w_i)^(-1/2)

with dbar_i the mean distance to its k - 1 nearest other points and w_i its own robust weight
(eq. 3; k w_i is 1 for a point of average weight). The returned score is log s_i standardised
by the cloud's median and MAD, so a threshold reads as robust standard deviations.
"""

from __future__ import annotations

from typing import Tuple

import torch

from . import _checks
from .adaptive import MAD_TO_SIGMA
from .neighbors import knn
from .stages import robust_weights


def outlier_scores(x: torch.Tensor, k: int = 16, knn_backend: str = "auto") -> torch.Tensor:
    """Robust z-scores (N,) of the outlier score of each point of x (N, D); higher is more outlying.

    >>> x = torch.cat([torch.rand(500, 2) * torch.tensor([1.0, 0.01]), torch.tensor([[0.5, 0.5]])])
    >>> bool(outlier_scores(x, k=8).argmax() == 500)
    True
    """
    _checks.check_points(x)
    if x.dim() != 2:
        raise ValueError(f"outlier_scores takes one cloud of shape (N, D), got {tuple(x.shape)}")
    k = _checks.check_k(k, 3)
    if len(x) < 2:
        return x.new_zeros(len(x))
    with torch.no_grad():
        points = x.detach().to(torch.float32 if x.dtype in (torch.float16, torch.bfloat16) else x.dtype)
        idx = knn(points, min(k, len(points)), backend=knn_backend)
        neighbourhood = points[idx]
        mean_distance = (neighbourhood[:, 1:] - points[:, None]).norm(dim=-1).mean(1)
        centred = neighbourhood - neighbourhood.mean(1, keepdim=True)
        own_weight = robust_weights(centred, None, "inverse")[:, 0] * idx.shape[1]
        tiny = torch.finfo(points.dtype).tiny
        score = torch.log(mean_distance.clamp_min(tiny) / mean_distance.median().clamp_min(tiny)) - 0.5 * torch.log(own_weight.clamp_min(tiny))
        centre = score.median()
        spread = MAD_TO_SIGMA * (score - centre).abs().median()
        return ((score - centre) / spread.clamp_min(tiny)).to(x.dtype)


def remove_outliers(x: torch.Tensor, k: int = 16, threshold: float = 3.0, knn_backend: str = "auto") -> Tuple[torch.Tensor, torch.Tensor]:
    """The points of x (N, D) whose :func:`outlier_scores` is at most ``threshold``, and the
    keep mask (N,) (the return convention of Open3D's ``remove_statistical_outlier``)."""
    keep = outlier_scores(x, k, knn_backend) <= threshold
    return x[keep], keep
