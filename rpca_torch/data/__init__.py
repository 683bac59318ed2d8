"""Test shapes with exact ground truth, noise models and point-cloud files."""

from .io import save_ply
from .noise import gaussian_noise
from .shapes import Shape, cube, sphere

__all__ = ["Shape", "cube", "gaussian_noise", "save_ply", "sphere"]
