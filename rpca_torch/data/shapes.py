"""Synthetic shapes sampled with their exact normals and distance-to-surface function."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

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


def sphere(n: int, radius: float = 1.0, generator: torch.Generator | None = None, dtype=torch.float32) -> Shape:
    """``n`` points uniformly distributed on the sphere of ``radius`` centred at the origin.

    >>> s = sphere(100, generator=torch.Generator().manual_seed(0))
    >>> s.points.shape, float(s.distance(s.points).max()) < 1e-6
    (torch.Size([100, 3]), True)
    """
    normals = torch.randn(n, 3, generator=generator, dtype=dtype)
    normals = normals / normals.norm(dim=-1, keepdim=True)
    return Shape(radius * normals, normals, lambda q: (q.norm(dim=-1) - radius).abs())


def cube(n: int, half_size: float = 1.0, generator: torch.Generator | None = None, dtype=torch.float32) -> Shape:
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


def circle(n: int, radius: float = 1.0, generator: torch.Generator | None = None, dtype=torch.float32) -> Shape:
    """``n`` points uniformly distributed on the circle of ``radius`` (2-D)."""
    t = torch.rand(n, generator=generator, dtype=dtype) * (2 * math.pi)
    normals = torch.stack([t.cos(), t.sin()], -1)
    return Shape(radius * normals, normals, lambda q: (q.norm(dim=-1) - radius).abs())


def parabola(n: int, generator: torch.Generator | None = None, dtype=torch.float32) -> Shape:
    """The paper's 2-D curve y = x^2 for x in [-1, 1], ``n`` points uniform in x.

    The distance to the curve is exact: the nearest curve point solves the
    cubic 2x^3 + (1 - 2y)x - x_q = 0 (or is an end point).
    """
    x = torch.rand(n, generator=generator, dtype=dtype) * 2 - 1
    points = torch.stack([x, x * x], -1)
    normals = torch.stack([-2 * x, torch.ones_like(x)], -1)
    return Shape(points, normals / normals.norm(dim=-1, keepdim=True), _parabola_distance)


def _parabola_distance(q: torch.Tensor) -> torch.Tensor:
    flat = q.reshape(-1, 2).double()
    u, v = flat[:, 0], flat[:, 1]
    # companion matrix of x^3 + p x + r with p = (1 - 2v) / 2, r = -u / 2
    companion = torch.zeros(len(flat), 3, 3, dtype=torch.float64)
    companion[:, 1, 0] = 1.0
    companion[:, 2, 1] = 1.0
    companion[:, 0, 2] = u / 2
    companion[:, 1, 2] = -(1 - 2 * v) / 2
    roots = torch.linalg.eigvals(companion).real.clamp(
        -1.0, 1.0
    )  # complex roots' real parts are harmless extra candidates
    candidates = torch.cat([roots, torch.tensor([-1.0, 1.0], dtype=torch.float64).expand(len(flat), 2)], -1)
    dist = ((candidates - u[:, None]).square() + (candidates.square() - v[:, None]).square()).amin(-1).sqrt()
    return dist.to(q.dtype).reshape(q.shape[:-1])


def plane(n: int, half_size: float = 1.0, generator: torch.Generator | None = None, dtype=torch.float32) -> Shape:
    """``n`` points uniform on the square [-half_size, half_size]^2 in the plane z = 0."""
    xy = (torch.rand(n, 2, generator=generator, dtype=dtype) * 2 - 1) * half_size
    points = torch.cat([xy, torch.zeros(n, 1, dtype=dtype)], -1)
    normals = torch.zeros(n, 3, dtype=dtype)
    normals[:, 2] = 1.0

    def distance(q: torch.Tensor) -> torch.Tensor:
        outside = (q[..., :2].abs() - half_size).clamp(min=0)
        return (outside.square().sum(-1) + q[..., 2].square()).sqrt()

    return Shape(points, normals, distance)


def torus(
    n: int, major: float = 1.0, minor: float = 0.3, generator: torch.Generator | None = None, dtype=torch.float32
) -> Shape:
    """``n`` points uniformly distributed (by area) on a torus around the z axis."""
    phi = torch.rand(n, generator=generator, dtype=torch.float64) * (2 * math.pi)
    theta = torch.empty(0, dtype=torch.float64)
    while len(theta) < n:  # the area element grows with major + minor cos(theta): rejection sampling
        t = torch.rand(2 * n, generator=generator, dtype=torch.float64) * (2 * math.pi)
        keep = torch.rand(2 * n, generator=generator, dtype=torch.float64) * (major + minor) <= major + minor * t.cos()
        theta = torch.cat([theta, t[keep]])
    theta = theta[:n]
    normals = torch.stack([theta.cos() * phi.cos(), theta.cos() * phi.sin(), theta.sin()], -1)
    ring = torch.stack([phi.cos(), phi.sin(), torch.zeros_like(phi)], -1) * major
    points = ring + minor * normals

    def distance(q: torch.Tensor) -> torch.Tensor:
        radial = q[..., :2].norm(dim=-1) - major
        return ((radial.square() + q[..., 2].square()).sqrt() - minor).abs()

    return Shape(points.to(dtype), normals.to(dtype), distance)
