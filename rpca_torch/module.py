"""``RPCADenoiser``: the filter as an ``nn.Module`` that holds its hyperparameters."""

from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from . import _checks
from ._types import KNN_BACKENDS
from .functional import rpca_denoise


class RPCADenoiser(nn.Module):
    """Robust-PCA point-cloud denoiser (Leal Narváez & Leal Narváez, GRAPP 2006).

    Holds the hyperparameters of :func:`rpca_torch.rpca_denoise` and calls it;
    it has no parameters or buffers, so it follows any device and dtype.

    Args:
        k: neighbourhood size (>= 3), the point itself included.
        weighting: "inverse" (the paper's 1/d weights) or "uniform" (classic PCA).
        shift: feature-preserving shift along the normal (eq. 6-7).
        shrink: shrinkage prevention, the tangent-plane projection (eq. 8-9).
        bias_correction: bootstrap bias correction 2 F(P) - F(F(P)) (eq. 10).
        knn_backend: "auto", "brute", "kdtree" or "torch_cluster".

    Shape:
        - x: (N, D), (B, N, D) with optional ``lengths`` (B,), or packed (N, D)
          with ``batch`` (N,); D is 2 or 3.
        - output: same shape, dtype and device as x.

    Example:
        >>> den = RPCADenoiser(k=8)
        >>> den
        RPCADenoiser(k=8, weighting='inverse', shift=True, shrink=True, bias_correction=True, knn_backend='auto')
        >>> den(torch.rand(2, 100, 3)).shape
        torch.Size([2, 100, 3])
    """

    def __init__(
        self,
        k: int = 16,
        weighting: str = "inverse",
        shift: bool = True,
        shrink: bool = True,
        bias_correction: bool = True,
        knn_backend: str = "auto",
    ) -> None:
        super().__init__()
        self.k = _checks.check_k(k, 3)
        self.weighting = _checks.check_weighting(weighting)
        self.shift = bool(shift)
        self.shrink = bool(shrink)
        self.bias_correction = bool(bias_correction)
        self.knn_backend = _checks.check_choice(knn_backend, KNN_BACKENDS, "knn_backend")

    def forward(
        self,
        x: torch.Tensor,
        lengths: Optional[torch.Tensor] = None,
        batch: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """Denoised points, x's shape; see :func:`rpca_torch.rpca_denoise` for the layouts."""
        return rpca_denoise(
            x,
            self.k,
            lengths,
            batch,
            weighting=self.weighting,
            shift=self.shift,
            shrink=self.shrink,
            bias_correction=self.bias_correction,
            knn_backend=self.knn_backend,
        ).points

    def extra_repr(self) -> str:
        return (
            f"k={self.k}, weighting={self.weighting!r}, shift={self.shift}, shrink={self.shrink}, "
            f"bias_correction={self.bias_correction}, knn_backend={self.knn_backend!r}"
        )
