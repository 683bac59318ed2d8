"""Pictures of point clouds with matplotlib (the ``viz`` extra).

An orthographic view drawn far to near, so the front of a surface hides its back, each point
coloured by a value on a shared scale.

Used by the command line's ``--preview`` and by the gallery (benchmarks/gallery.py).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

# A point cloud's picture holds at most this many points (an even sample): more only blur.
MAX_DRAWN_POINTS = 40_000
COLOUR_MAP = "viridis"


def view_matrix(elevation: float, azimuth: float) -> np.ndarray:
    """The rotation to a camera's axes.

    (3, 3) rotation to camera axes (right, up, towards the viewer) for a camera at ``elevation``
    and ``azimuth`` degrees (matplotlib's convention: z up).
    """
    e, a = math.radians(elevation), math.radians(azimuth)
    towards = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    right = np.array([-math.sin(a), math.cos(a), 0.0])
    return np.stack([right, np.cross(towards, right), towards])


def even_sample(count: int, most: int = MAX_DRAWN_POINTS) -> np.ndarray:
    """Indices of at most ``most`` of ``count`` points, evenly spread over their order."""
    return np.arange(count) if count <= most else np.linspace(0, count - 1, most).round().astype(np.int64)


def framing(points: np.ndarray, view: tuple[float, float]) -> tuple[np.ndarray, float]:
    """The centre (3,) and half-width of a view of points (N, 3) that holds them all, 2 % to spare.

    Pass both to :func:`draw_cloud` so that pictures of the same points line up.
    """
    centre = (points.max(0) + points.min(0)) / 2
    return centre, float(np.abs((points - centre) @ view_matrix(*view).T)[:, :2].max()) * 1.02


def point_size(count: int) -> float:
    """The marker area for a picture of a cloud.

    Marker area (points^2) for a picture of ``count`` points about 3 inches wide: sparse clouds
    get larger dots, so that their surface still reads.
    """
    return float(min(4.0, max(0.3, 15_000 / max(count, 1))))


def draw_cloud(
    ax,
    points: np.ndarray,
    values: np.ndarray,
    scale: tuple[float, float],
    view: tuple[float, float] = (20.0, 35.0),
    size: float = 1.0,
    centre: np.ndarray | None = None,
    extent: float | None = None,
):
    """Draw points (N, 3) on a 2-D axes, coloured by values (N,) on the fixed scale (low, high).

    centre (3,) and extent (half-width) fix the framing, so that pictures of the same shape line up;
    default: the points' own bounding box. Returns the scatter (for a colour bar).
    """
    rotation = view_matrix(*view)
    centre = (points.max(0) + points.min(0)) / 2 if centre is None else centre
    camera = (points - centre) @ rotation.T
    order = np.argsort(camera[:, 2])  # far to near: the nearest are drawn last, on top
    half = float(np.abs(camera[:, :2]).max()) if extent is None else extent
    drawn = ax.scatter(
        camera[order, 0],
        camera[order, 1],
        c=values[order],
        s=size,
        cmap=COLOUR_MAP,
        vmin=scale[0],
        vmax=scale[1],
        linewidths=0,
        rasterized=True,
    )
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.set_axis_off()
    return drawn


def before_after(
    path: Path, before: np.ndarray, after: np.ndarray, title: str, view: tuple[float, float] = (20.0, 35.0)
) -> None:
    """Write a small before/after PNG of a cloud.

    A small PNG of a cloud before (N, 3) and after (N, 3) denoising, both coloured by how far each
    point moved (one scale, the 99th percentile at the top), framed alike.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pick = even_sample(len(before))
    before, after = before[pick], after[pick]
    moved = np.linalg.norm(after - before, axis=1)
    top = float(np.quantile(moved, 0.99)) if len(moved) else 0.0
    centre, extent = framing(before, view)
    fig, axes = plt.subplots(1, 2, figsize=(8, 4.3), layout="constrained")
    for ax, points, name in zip(axes, (before, after), ("before", "after"), strict=True):
        drawn = draw_cloud(
            ax, points, moved, (0.0, top or 1.0), view, size=point_size(len(points)), centre=centre, extent=extent
        )
        ax.set_title(name, fontsize=10)
    bar = fig.colorbar(drawn, ax=axes, shrink=0.8, pad=0.02)
    bar.set_label("distance moved (file units)")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def is_blank(path: Path, share: float = 0.01) -> bool:
    """Whether a PNG is (nearly) one colour: fewer than ``share`` of its pixels differ from the most common colour."""
    import matplotlib.image

    pixels = matplotlib.image.imread(str(path))[..., :3].reshape(-1, 3)
    _, counts = np.unique((pixels * 255).round().astype(np.uint8), axis=0, return_counts=True)
    return 1.0 - counts.max() / len(pixels) < share
