"""Synthetic scans: an aerial survey to tile, and one sensor's ground scan.

The survey serves the seamless survey's tests and benchmark, the ground scan the neighbour searches'.
"""

from __future__ import annotations

import numpy as np


def terrain_scan(n: int, seed: int = 0, noise: float = 0.002, buildings: int = 12) -> np.ndarray:
    """``n`` points of an aerial scan of rolling ground with box-shaped buildings, on [0, 1]^2.

    The ground is z = 0.03 sin(6x) cos(4y); each building is a box of random footprint and height
    whose flat roof replaces the ground under it; its walls get a tenth of the points their area
    would get seen from above (a scanner looking down sees little of them). Gaussian noise of
    ``noise`` in each coordinate.

    Returns:
        (n, 3) float64 points.
    """
    rng = np.random.default_rng(seed)
    corners = rng.uniform(0.05, 0.85, (buildings, 2))
    sizes = rng.uniform(0.04, 0.12, (buildings, 2))
    heights = rng.uniform(0.03, 0.1, buildings)
    perimeters = 2 * sizes.sum(1) * heights
    walls = min(n // 2, int(0.1 * n * perimeters.sum()))
    xy = rng.uniform(0, 1, (n - walls, 2))
    z = 0.03 * np.sin(6 * xy[:, 0]) * np.cos(4 * xy[:, 1])
    for corner, size, height in zip(corners, sizes, heights, strict=True):
        roof = ((xy >= corner) & (xy <= corner + size)).all(1)
        z[roof] = height
    points = [np.column_stack([xy, z])]
    which = rng.choice(buildings, walls, p=perimeters / perimeters.sum())
    along, up, side = rng.uniform(0, 1, walls), rng.uniform(0, 1, walls), rng.integers(0, 4, walls)
    corner, size = corners[which], sizes[which]
    x = np.where(side < 2, corner[:, 0] + along * size[:, 0], corner[:, 0] + (side == 3) * size[:, 0])
    y = np.where(side < 2, corner[:, 1] + (side == 1) * size[:, 1], corner[:, 1] + along * size[:, 1])
    points.append(np.column_stack([x, y, up * heights[which]]))
    return np.concatenate(points) + rng.normal(0, noise, (n, 3))


def ground_scan(n: int, seed: int = 0, max_range: float = 50.0, min_range: float = 0.0) -> np.ndarray:
    """``n`` points of flat ground seen by one sensor at the origin, as a terrestrial LiDAR sees it.

    The range is ``min_range + (max_range - min_range) * u**4`` (u uniform), so points crowd near the
    sensor: with no minimum range a third of them lie within 1 % of the range, the density grows
    without bound towards the sensor, and the spacing grows as range^(7/8), 56 times wider at the far
    edge than at 1 % of the range. A real scanner sees nothing nearer than its minimum range (0.5 m to
    a few metres). Heights have Gaussian noise of 0.02.

    Returns:
        (n, 3) float64 points.
    """
    rng = np.random.default_rng(seed)
    r = min_range + (max_range - min_range) * rng.uniform(0, 1, n) ** 4
    angle = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([r * np.cos(angle), r * np.sin(angle), rng.normal(0, 0.02, n)])


def tile_index(points: np.ndarray, per_side: int) -> np.ndarray:
    """The square tile of each point (N, 3): a per_side x per_side grid over the x-y bounding box.

    A point on a border between two tiles belongs to the one above it (the last row and column
    keep the box's far edges).

    Returns:
        (N,) int64 tile numbers, row-major, in 0 .. per_side**2 - 1.
    """
    lowest, highest = points[:, :2].min(0), points[:, :2].max(0)
    cell = np.clip(((points[:, :2] - lowest) / (highest - lowest) * per_side).astype(np.int64), 0, per_side - 1)
    return cell[:, 1] * per_side + cell[:, 0]
