"""rpca_torch: batched, differentiable robust-PCA point-cloud denoising in PyTorch."""

from .functional import FilterParams, RPCAResult, rpca_denoise
from .module import RPCADenoiser
from .neighbors import knn
from .outliers import outlier_scores, remove_outliers

__all__ = ["FilterParams", "RPCADenoiser", "RPCAResult", "knn", "outlier_scores", "remove_outliers", "rpca_denoise"]
__version__ = "0.1.0"
