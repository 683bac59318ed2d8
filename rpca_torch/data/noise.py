"""Seeded noise models."""

from __future__ import annotations

from typing import Optional

import torch


def bounding_box_diagonal(points: torch.Tensor) -> torch.Tensor:
    """Length of the axis-aligned bounding-box diagonal of points (N, D), a scalar tensor."""
    return (points.amax(0) - points.amin(0)).norm()


def gaussian_noise(points: torch.Tensor, sigma: float, generator: Optional[torch.Generator] = None) -> torch.Tensor:
    """points (..., D) plus isotropic Gaussian noise of standard deviation ``sigma`` per coordinate."""
    noise = torch.randn(points.shape, generator=generator, dtype=points.dtype)
    return points + sigma * noise.to(points.device)
