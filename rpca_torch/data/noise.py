"""Seeded noise models and the PU-Net protocol's unit sphere.

Gaussian noise along the normals (the paper), isotropic Gaussian noise in the unit sphere (the
PU-Net protocol), and uniformly scattered outliers.
"""

from __future__ import annotations

import torch


def bounding_box_diagonal(points: torch.Tensor) -> torch.Tensor:
    """Length of the axis-aligned bounding-box diagonal of points (N, D), a scalar tensor."""
    return (points.amax(0) - points.amin(0)).norm()


def gaussian_noise(points: torch.Tensor, sigma: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Points (..., D) plus isotropic Gaussian noise of standard deviation ``sigma`` per coordinate."""
    noise = torch.randn(points.shape, generator=generator, dtype=points.dtype)
    return points + sigma * noise.to(points.device)


def normal_noise(
    points: torch.Tensor, normals: torch.Tensor, sigma: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Gaussian noise along the normals: the paper's noise model.

    Points (N, D) moved along their unit normals (N, D) by Gaussian offsets of deviation ``sigma``,
    the paper's noise model.
    """
    offset = torch.randn(points.shape[:-1], generator=generator, dtype=points.dtype).to(points.device)
    return points + sigma * offset[..., None] * normals


def unit_sphere(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points moved and scaled into the unit sphere (the PU-Net protocol).

    Points (N, D) moved and scaled into the unit sphere as in the PU-Net protocol (bounding-box
    centre to the origin, farthest point to distance 1); also the centre and the scale.
    """
    centre = (points.amax(0) + points.amin(0)) / 2
    scale = (points - centre).norm(dim=-1).amax()
    return (points - centre) / scale, centre, scale


def uniform_outliers(
    points: torch.Tensor, fraction: float, generator: torch.Generator | None = None, margin: float = 0.1
) -> tuple[torch.Tensor, torch.Tensor]:
    """Points with uniformly scattered outliers appended.

    Points (N, D) with round(fraction N) outliers appended, uniform in the bounding box grown by
    ``margin`` times its diagonal; also the mask (N + n_out,) that is True for the outliers.
    """
    count = int(round(fraction * len(points)))
    lowest, highest = points.amin(0), points.amax(0)
    pad = margin * (highest - lowest).norm()
    u = torch.rand(count, points.shape[-1], generator=generator, dtype=points.dtype).to(points.device)
    outliers = lowest - pad + u * (highest - lowest + 2 * pad)
    mask = torch.cat([torch.zeros(len(points), dtype=torch.bool), torch.ones(count, dtype=torch.bool)]).to(
        points.device
    )
    return torch.cat([points, outliers]), mask
