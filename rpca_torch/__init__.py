"""rpca_torch: batched, differentiable robust-PCA point-cloud denoising in PyTorch."""

from .functional import auto_k, rpca_denoise
from .module import RPCADenoiser
from .neighbors import knn, knn_points
from .net import RPCANet
from .normals import estimate_normals, orient_normals
from .options import OPTION_NAMES, CloudDecision, DenoiseOptions, FilterParams, RPCAResult
from .outliers import outlier_scores, remove_outliers
from .survey import denoise_tiles
from .tiling import rpca_denoise_tiled

__all__ = [
    "OPTION_NAMES",
    "CloudDecision",
    "DenoiseOptions",
    "FilterParams",
    "RPCADenoise",
    "RPCADenoiser",
    "RPCANet",
    "RPCAResult",
    "auto_k",
    "denoise_tiles",
    "estimate_normals",
    "knn",
    "knn_points",
    "orient_normals",
    "outlier_scores",
    "remove_outliers",
    "rpca_denoise",
    "rpca_denoise_tiled",
]


def __getattr__(name: str):
    """``RPCADenoise`` on first use: it imports PyTorch Geometric where installed, which is slow."""
    if name == "RPCADenoise":
        from .transforms import RPCADenoise

        return RPCADenoise
    raise AttributeError(f"module 'rpca_torch' has no attribute {name!r}")


__version__ = "0.1.0"
