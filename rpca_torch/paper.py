"""The paper's experiments, redone with measurable outcomes.

Used by tests/test_paper.py and notebooks/paper_reproduction.ipynb.

Setups are ours where the paper gives none; each function states its own.
Noise is Gaussian along the true normals, as in the paper.
"""

from __future__ import annotations

import numpy as np
import torch

from .data import cube, normal_noise, parabola
from .functional import rpca_denoise
from .linalg import smallest_eigenpair, weighted_mean_cov
from .metrics import normal_angle_error
from .module import PRESETS
from .stages import robust_weights

# The paper's reported figures, for side-by-side tables.
PAPER = {
    "parabola_area_error_without_shrink": 0.34,
    "parabola_area_error_with_shrink": 0.10,
    "parabola_bias_correction_distance_reduction": 0.57,
}


def outlier_points(seed: int, inliers: int = 20) -> torch.Tensor:
    """Figure 1's data: points on a segment and three outliers.

    Figure 1: ``inliers`` points on the segment y = 0, x in [-1, 1] (noise 0.02), and three
    outliers above its right end; (inliers + 3, 2) float64.
    """
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(inliers, generator=g, dtype=torch.float64) * 2 - 1
    line = torch.stack([x, 0.02 * torch.randn(inliers, generator=g, dtype=torch.float64)], -1)
    outliers = torch.tensor([[0.8, 1.5], [0.9, 1.6], [1.0, 1.4]], dtype=torch.float64)
    return torch.cat([line, outliers])


def outlier_experiment(seeds: int = 200, inliers: int = 20) -> dict[str, float]:
    """Figure 1: the error of the line's normal, by plain PCA and by the robust weights.

    Figure 1: mean angle error (degrees) of the line's normal fitted to all 23 points, by plain
    PCA ("uniform") and by the paper's robust weights ("inverse").
    """
    truth = torch.tensor([0.0, 1.0], dtype=torch.float64)
    errors = {"uniform": [], "inverse": []}
    for seed in range(seeds):
        points = outlier_points(seed, inliers)
        centred = points - points.mean(0)
        for weighting, values in errors.items():
            _, cov = weighted_mean_cov(centred, robust_weights(centred, None, weighting))
            _, normal = smallest_eigenpair(cov, "eigh")
            values.append(normal_angle_error(normal, truth).item())
    return {weighting: float(np.mean(values)) for weighting, values in errors.items()}


def curve_area(points: torch.Tensor, order: torch.Tensor) -> float:
    """The area between an open 2-D curve and its chord.

    Area between an open 2-D curve, its points (N, 2) taken in ``order``, and the chord joining
    its ends (shoelace formula): for y = x^2 on [-1, 1], the region below y = 1, area 4/3.
    """
    q = points[order].double()
    x, y = q[:, 0], q[:, 1]
    return 0.5 * abs(float((x * y.roll(-1)).sum() - (y * x.roll(-1)).sum()))


def parabola_experiment(k: int = 45, n: int = 200, sigma: float = 0.03, seeds: int = 20) -> dict[str, float]:
    """Figures 3 and 4: shrinkage and bias on a noisy parabola.

    Figures 3 and 4: the parabola y = x^2, ``n`` points uniform in x on [-1, 1], noise ``sigma``
    along the normals, one neighbourhood of ``k`` points covering k / n of the curve.

    Returns the relative area error (:func:`curve_area`) without and with shrinkage prevention
    (both without bias correction), and the mean distance to the true curve without and with
    bias correction (both with shrinkage prevention), averaged over ``seeds``.
    """
    names = (
        "area_error_without_shrink",
        "area_error_with_shrink",
        "distance_noisy",
        "distance_without_bias_correction",
        "distance_with_bias_correction",
    )
    out = {name: [] for name in names}
    for seed in range(seeds):
        g = torch.Generator().manual_seed(seed)
        curve = parabola(n, generator=g, dtype=torch.float64)
        noisy = normal_noise(curve.points, curve.normals, sigma, g)
        order = torch.argsort(curve.points[:, 0])
        true_area = curve_area(curve.points, order)
        no_shrink = rpca_denoise(noisy, k, shrink=False, bias_correction=False).points
        one_pass = rpca_denoise(noisy, k, bias_correction=False).points
        corrected = rpca_denoise(noisy, k).points
        out["area_error_without_shrink"].append(abs(curve_area(no_shrink, order) - true_area) / true_area)
        out["area_error_with_shrink"].append(abs(curve_area(one_pass, order) - true_area) / true_area)
        out["distance_noisy"].append(curve.distance(noisy).mean().item())
        out["distance_without_bias_correction"].append(curve.distance(one_pass).mean().item())
        out["distance_with_bias_correction"].append(curve.distance(corrected).mean().item())
    means = {name: float(np.mean(values)) for name, values in out.items()}
    means["bias_correction_distance_reduction"] = (
        1 - means["distance_with_bias_correction"] / means["distance_without_bias_correction"]
    )
    return means


CUBE_METHODS = {
    "paper defaults": {},
    "preset('sharp')": PRESETS["sharp"],
    "no bias correction": {"bias_correction": False},
    "no shift": {"shift": False},
    "plain PCA (uniform, no shift)": {"weighting": "uniform", "shift": False},
    "plain PCA, no bias correction": {"weighting": "uniform", "shift": False, "bias_correction": False},
}


def cube_points(seed: int, n: int = 20_000, noise: float = 0.05):
    """Figure 5's data: a noisy cube.

    Figure 5: the cube [-1, 1]^3, ``n`` points, noise along the normals with sigma = ``noise``
    times the average |z| of the points (2/3 here), our reading of the paper's "5 % of the average
    z"; sigma = 0.033, 1.7 % of the edge. Returns the shape and the noisy points.
    """
    g = torch.Generator().manual_seed(seed)
    shape = cube(n, generator=g, dtype=torch.float64)
    sigma = noise * shape.points[:, 2].abs().mean().item()
    return shape, normal_noise(shape.points, shape.normals, sigma, g)


def cube_experiment(
    n: int = 20_000, noise: float = 0.05, k: int = 16, seeds: int = 2, band: float = 0.05
) -> dict[str, dict[str, float]]:
    """Figure 5: the errors near the cube's edges and over all of it, for each method.

    Figure 5: distance to the cube and normal error (degrees), over all points and over the
    points within ``band`` of an edge (of two faces), for the paper's defaults against plain PCA
    and the sharp variant (whose preset chooses its own k).
    """
    rows: dict[str, list] = {name: [] for name in CUBE_METHODS}
    for seed in range(seeds):
        shape, noisy = cube_points(seed, n, noise)
        edge = ((1 - shape.points.abs()) < band).sum(-1) >= 2
        for name, switches in CUBE_METHODS.items():
            res = rpca_denoise(noisy, **{"k": k, **switches})
            dist = shape.distance(res.points)
            angle = normal_angle_error(res.normals, shape.normals)
            rows[name].append(
                [dist.mean().item(), dist[edge].mean().item(), angle.mean().item(), angle[edge].mean().item()]
            )
    keys = ("distance", "distance_near_edges", "normal_error", "normal_error_near_edges")
    return {name: dict(zip(keys, np.mean(values, 0).tolist(), strict=True)) for name, values in rows.items()}
