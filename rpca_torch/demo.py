"""Denoise a noisy cube, print the error against the true surface, write PLY and PNG.

Run with ``python -m rpca_torch.demo [--output-dir DIR]`` (``make demo``).
Everything it needs is generated here; no data files are read.
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path

import torch

from .data import cube, gaussian_noise, save_ply
from .data.noise import bounding_box_diagonal
from .functional import rpca_denoise
from .module import PRESETS


def near_edges(points: torch.Tensor, half_size: float, band: float) -> torch.Tensor:
    """Mask of the points (N, 3) within ``band`` of two faces at once, i.e. of an edge or corner."""
    return ((half_size - points.abs()) < band).sum(-1) >= 2


def main(argv=None) -> int:
    """Run the demo on ``argv`` (None: sys.argv); the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output-dir", type=Path, default=Path("out/demo"), help="where to write (default: out/demo)")
    parser.add_argument("--points", type=int, default=20_000, help="points on the cube (default: 20000)")
    parser.add_argument(
        "--noise",
        type=float,
        default=0.005,
        help="noise sigma as a fraction of the bounding-box diagonal (default: 0.005)",
    )
    parser.add_argument(
        "--k", type=int, default=16, help="neighbourhood size (default: 16; preset('auto') chooses its own)"
    )
    args = parser.parse_args(argv)

    generator = torch.Generator().manual_seed(0)
    shape = cube(args.points, generator=generator)
    sigma = args.noise * float(bounding_box_diagonal(shape.points))
    noisy = gaussian_noise(shape.points, sigma, generator)

    methods = {
        "noisy input": None,
        "plain PCA projection": dict(weighting="uniform", shift=False),
        "rpca_torch (paper defaults)": dict(),
        "rpca_torch preset('auto')": PRESETS["auto"],
    }
    edges = near_edges(shape.points, 1.0, 4 * sigma)
    print(
        f"cube [-1, 1]^3, {args.points} points, Gaussian noise sigma = {sigma:.4f} ({args.noise:.1%} of the diagonal), "
        f"k = {args.k} (preset('auto'): from the data)"
    )
    print(f"{'method':<30} {'mean dist':>10} {'near edges':>11} {'seconds':>8}")
    results = {}
    for name, switches in methods.items():
        start = time.perf_counter()
        points = (
            noisy if switches is None else rpca_denoise(noisy, **{"k": args.k, **switches}).points
        )  # the preset picks its k
        seconds = time.perf_counter() - start
        dist = shape.distance(points)
        results[name] = points
        print(f"{name:<30} {dist.mean():10.5f} {dist[edges].mean():11.5f} {seconds:8.2f}")

    args.output_dir.mkdir(parents=True, exist_ok=True)
    final = rpca_denoise(noisy, args.k)
    save_ply(args.output_dir / "noisy.ply", noisy)
    save_ply(args.output_dir / "denoised.ply", final.points, final.normals)
    written = f"{args.output_dir / 'noisy.ply'}, {args.output_dir / 'denoised.ply'} (with normals)"
    if importlib.util.find_spec("matplotlib") is None:  # the viz extra
        print(f"wrote {written}; no picture: matplotlib is not installed (pip install 'rpca-torch[viz]')")
        return 0
    picture = args.output_dir / "before_after.png"
    _plot(noisy, final.points, shape.distance, sigma, picture)
    print(f"wrote {written} and {picture}")
    return 0


def _plot(noisy: torch.Tensor, denoised: torch.Tensor, distance, sigma: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 10))
    for column, (title, points) in enumerate([("noisy", noisy), ("denoised", denoised)]):
        dist = distance(points).numpy()
        ax = fig.add_subplot(2, 2, column + 1, projection="3d")
        p = points.numpy()
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=dist, s=0.3, cmap="viridis", vmin=0, vmax=2 * sigma)
        ax.set_title(f"{title}: mean distance to the cube {dist.mean():.4f}")
        ax.view_init(elev=25, azim=35)
        ax.set_axis_off()
        slab = points[points[:, 2].abs() < 0.3].numpy()
        ax2 = fig.add_subplot(2, 2, column + 3)
        ax2.scatter(slab[:, 0], slab[:, 1], s=0.5, c="k")
        ax2.set_xlim(0.75, 1.05)
        ax2.set_ylim(0.75, 1.05)
        ax2.set_aspect("equal")
        ax2.set_title(f"{title}: corner of the slice |z| < 0.3")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
