"""Test shapes with exact ground truth, noise models, meshes and point-cloud files."""

from .io import load_points, save_ply
from .noise import bounding_box_diagonal, gaussian_noise, normal_noise, uniform_outliers, unit_sphere
from .shapes import Shape, circle, cube, parabola, plane, sphere, torus

__all__ = [
    "Shape",
    "bounding_box_diagonal",
    "circle",
    "cube",
    "gaussian_noise",
    "load_points",
    "normal_noise",
    "parabola",
    "plane",
    "save_ply",
    "sphere",
    "torus",
    "uniform_outliers",
    "unit_sphere",
]
