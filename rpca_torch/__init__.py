"""rpca_torch: batched, differentiable robust-PCA point-cloud denoising in PyTorch."""

from .functional import RPCAResult, rpca_denoise
from .module import RPCADenoiser
from .neighbors import knn

__all__ = ["RPCADenoiser", "RPCAResult", "knn", "rpca_denoise"]
__version__ = "0.1.0"
