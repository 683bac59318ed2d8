"""Synthetic shapes sampled with their exact normals and distance-to-surface function."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch


@dataclass(frozen=True)
class Shape:
    """Points sampled on a known surface.

    points: (N, D) samples on the surface.
    normals: (N, D) unit outward normals at the samples.
    distance: maps query points (..., D) to their unsigned distance (...) to the surface.
    """

    points: torch.Tensor
    normals: torch.Tensor
    distance: Callable[[torch.Tensor], torch.Tensor]


def sphere(n: int, radius: float = 1.0, generator: Optional[torch.Generator] = None, dtype=torch.float32) -> Shape:
    """``n`` points uniformly distributed on the sphere of ``radius`` centred at the origin.

    >>> s = sphere(100, generator=torch.Generator().manual_seed(0))
    >>> s.points.shape, float(s.distance(s.points).max()) < 1e-6
    (torch.Size([100, 3]), True)
    """
    normals = torch.randn(n, 3, generator=generator, dtype=dtype)
    normals = normals / normals.norm(dim=-1, keepdim=True)
    return Shape(radius * normals, normals, lambda q: (q.norm(dim=-1) - radius).abs())


def cube(n: int, half_size: float = 1.0, generator: Optional[torch.Generator] = None, dtype=torch.float32) -> Shape:
    """``n`` points uniformly distributed on the surface of the cube [-half_size, half_size]^3.

    Its 12 sharp edges and 8 corners are what feature-preserving filters must keep.
    Normals on a face are the face's normal.
    """
    face = torch.randint(0, 6, (n,), generator=generator)
    axis, sign = face // 2, (face % 2) * 2 - 1
    points = (torch.rand(n, 3, generator=generator, dtype=dtype) * 2 - 1) * half_size
    rows = torch.arange(n)
    points[rows, axis] = sign.to(dtype) * half_size
    normals = torch.zeros(n, 3, dtype=dtype)
    normals[rows, axis] = sign.to(dtype)

    def distance(q: torch.Tensor) -> torch.Tensor:
        excess = q.abs() - half_size  # > 0 outside along that axis
        outside = excess.clamp(min=0).norm(dim=-1)
        inside = excess.amax(-1).clamp(max=0)
        return (outside + inside).abs()

    return Shape(points, normals, distance)
