"""``RPCADenoiser``: the filter as an ``nn.Module`` that holds its hyperparameters."""

from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from . import _checks
from ._types import KNN_BACKENDS
from .functional import DEFAULT_CHUNK_SIZE, rpca_denoise
from .linalg import EIGEN_SOLVERS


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
        eigen_solver: "auto" (closed form for D = 3), "eigh" or "closed_form".
        chunk_size: neighbourhoods processed at once (memory bound; the result does not change).
        recompute_knn: search neighbourhoods again for the second pass (the paper); False reuses the first.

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
        eigen_solver: str = "auto",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        recompute_knn: bool = True,
    ) -> None:
        super().__init__()
        self.k = _checks.check_k(k, 3)
        self.weighting = _checks.check_weighting(weighting)
        self.shift = bool(shift)
        self.shrink = bool(shrink)
        self.bias_correction = bool(bias_correction)
        self.knn_backend = _checks.check_choice(knn_backend, KNN_BACKENDS, "knn_backend")
        self.eigen_solver = _checks.check_choice(eigen_solver, EIGEN_SOLVERS, "eigen_solver")
        self.chunk_size = _checks.check_k(chunk_size, 1, "chunk_size")
        self.recompute_knn = bool(recompute_knn)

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
            eigen_solver=self.eigen_solver,
            chunk_size=self.chunk_size,
            recompute_knn=self.recompute_knn,
        ).points

    def extra_repr(self) -> str:
        """The paper's hyperparameters always; the engineering ones where they differ from the defaults."""
        text = (
            f"k={self.k}, weighting={self.weighting!r}, shift={self.shift}, shrink={self.shrink}, "
            f"bias_correction={self.bias_correction}, knn_backend={self.knn_backend!r}"
        )
        extras = {"eigen_solver": "auto", "chunk_size": DEFAULT_CHUNK_SIZE, "recompute_knn": True}
        for name, default in extras.items():
            if getattr(self, name) != default:
                text += f", {name}={getattr(self, name)!r}"
        return text
