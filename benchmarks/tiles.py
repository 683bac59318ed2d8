"""A tiled survey denoised seamlessly, file by file, in one piece, and on a Dask LocalCluster.

    python benchmarks/tiles.py [--points 10000000] [--per-side 8] [--workers 2] [--quick]

A doc: writes docs/tiles.md and docs/tiles.json.

The survey: rpca_torch.data.scenes.terrain_scan (rolling ground with box buildings on the unit
square, noise sigma = half the mean point spacing) cut into per-side x per-side square LAS tiles
(quanta 1e-7). Each run is `rpca-denoise` in a process of its own, the paper's defaults (k 16, one
pass and the bias correction, float32): the merged survey as one file (in memory), the tiles file
by file (seams), the tiles with --seamless here, and with --seamless --scheduler on a
distributed.LocalCluster of --workers processes of one thread. Peak memory is each process's
VmHWM (the cluster's: each worker's, read from the workers after the run). The seam error is the
distance of each output point from the in-memory run's, for points within 3 mean spacings of a
tile border and for the rest.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import PEAK_MB_SOURCE, ROOT

from rpca_torch.data.io import read_cloud
from rpca_torch.data.scenes import terrain_scan, tile_index

RUN = (
    PEAK_MB_SOURCE
    + """
import json, sys, time
from rpca_torch.cli import main
start = time.perf_counter()
code = main(sys.argv[1:])
print(json.dumps({"code": code, "seconds": time.perf_counter() - start, "peak_mb": peak_mb()}))
"""
)


def write_las(path: Path, points: np.ndarray) -> None:
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = [1e-7] * 3, [0.0] * 3
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = np.arange(len(points)) % 65536
    las.write(str(path))


def command(*argv: str) -> dict:
    """rpca-denoise in a process of its own: exit code, seconds of main() and peak MB."""
    done = subprocess.run([sys.executable, "-c", RUN, *argv], capture_output=True, text=True, check=True)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["code"] == 0, done.stderr[-2000:]
    return result


def on_cluster(workers: int, argv: list[str]) -> dict:
    """The --seamless run sent to a LocalCluster; the workers' peak MB (each worker's VmHWM)."""
    from distributed import Client, LocalCluster

    namespace: dict = {}
    exec(PEAK_MB_SOURCE, namespace)
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        result = command(*argv, "--scheduler", cluster.scheduler_address)
        with Client(cluster.scheduler_address) as client:
            result["worker_peak_mb"] = sorted(client.run(namespace["peak_mb"]).values())
    return result


def seam_errors(outputs: list[np.ndarray], reference: list[np.ndarray], near: list[np.ndarray], sigma: float):
    """Distances (in noise sigmas) of outputs from the in-memory run's: near borders and elsewhere."""
    moved = np.concatenate([np.linalg.norm(a - b, axis=1) for a, b in zip(outputs, reference, strict=True)]) / sigma
    border = np.concatenate(near)

    def summary(d):
        return {"median": float(np.median(d)), "p99": float(np.percentile(d, 99)), "max": float(d.max())}

    return {"border": summary(moved[border]), "inside": summary(moved[~border]), "border_points": int(border.sum())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=10_000_000)
    parser.add_argument("--per-side", type=int, default=8)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="10^6 points in 16 tiles, the doc left alone")
    args = parser.parse_args()
    if args.quick:
        args.points, args.per_side = 1_000_000, 4
    spacing = 1 / np.sqrt(args.points)
    sigma = 0.5 * spacing
    began = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        points = terrain_scan(args.points, seed=0, noise=sigma)
        which = tile_index(points, args.per_side)
        (root / "tiles").mkdir()
        (root / "merged").mkdir()
        tiles = [np.flatnonzero(which == i) for i in range(args.per_side**2)]
        for i, rows in enumerate(tiles):
            write_las(root / "tiles" / f"t{i:03d}.las", points[rows])
        write_las(root / "merged" / "all.las", points[np.concatenate(tiles)])
        del points
        common = ["-q", "--overwrite"]
        runs = {
            "in memory (one file)": command(str(root / "merged"), "-o", str(root / "one"), *common),
            "file by file": command(str(root / "tiles"), "-o", str(root / "files"), *common),
            "seamless, here": command(str(root / "tiles"), "-o", str(root / "seamless"), "--seamless", *common),
            f"seamless, LocalCluster of {args.workers}": on_cluster(
                args.workers, [str(root / "tiles"), "-o", str(root / "cluster"), "--seamless", *common]
            ),
        }
        merged = read_cloud(root / "one" / "all.las").points
        reference = np.split(merged, np.cumsum([len(t) for t in tiles])[:-1])
        names = [f"t{i:03d}.las" for i in range(len(tiles))]
        originals = [read_cloud(root / "tiles" / n).points for n in names]
        near = [_near_border(p, args.per_side, 3 * spacing) for p in originals]
        for name, folder in zip(runs, ("one", "files", "seamless", "cluster"), strict=True):
            if folder != "one":
                outputs = [read_cloud(root / folder / n).points for n in names]
                runs[name]["error"] = seam_errors(outputs, reference, near, sigma)
    figures = {
        "points": args.points,
        "tiles": args.per_side**2,
        "sigma": sigma,
        "runs": runs,
        "benchmark_seconds": time.perf_counter() - began,
    }
    print(json.dumps(figures, indent=1))
    if not args.quick:
        (ROOT / "docs" / "tiles.json").write_text(json.dumps(figures, indent=1) + "\n")
        (ROOT / "docs" / "tiles.md").write_text(render(figures))


def _near_border(points: np.ndarray, per_side: int, band: float) -> np.ndarray:
    """Points (N, 3) of the unit-square survey within band of an inner tile border: (N,) bool."""
    xy = points[:, :2] * per_side
    offset = np.abs(xy - np.round(xy)) / per_side
    inner = (np.round(xy) > 0) & (np.round(xy) < per_side)
    return ((offset < band) & inner).any(1)


def render(f: dict) -> str:
    one = f["runs"]["in memory (one file)"]["seconds"]
    lines = [
        "# Tiled surveys: seamless against file by file",
        "",
        "Generated by `python benchmarks/tiles.py` (a doc; this run took "
        f"{f['benchmark_seconds'] / 60:.1f} min on this 2-core CPU). {f['points']:,} points of a synthetic aerial "
        f"scan (`rpca_torch.data.scenes.terrain_scan`: rolling ground and box buildings, noise sigma "
        f"{f['sigma']:.2e} = half the mean spacing) in {f['tiles']} square LAS tiles; every run is `rpca-denoise` "
        "with the paper's defaults (k 16, one pass, bias correction, float32) in a process of its own.",
        "",
        "| run | seconds | / in memory | peak memory (MB) | border points: median / p99 / max error (sigma) | "
        "other points: max error (sigma) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, r in f["runs"].items():
        peak = f"{r['peak_mb']:.0f}"
        if "worker_peak_mb" in r:
            peak = f"client {r['peak_mb']:.0f}, workers " + " / ".join(f"{m:.0f}" for m in r["worker_peak_mb"])
        error = r.get("error")
        border = (
            "reference" if error is None else " / ".join(f"{error['border'][q]:.3g}" for q in ("median", "p99", "max"))
        )
        inside = "reference" if error is None else f"{error['inside']['max']:.3g}"
        lines.append(f"| {name} | {r['seconds']:.1f} | {r['seconds'] / one:.2f} | {peak} | {border} | {inside} |")
    lines += [
        "",
        "Error: the distance of each output point from the in-memory run's, in noise sigmas; border points are "
        "those within 3 mean spacings of an inner tile border "
        f"({next(iter(r['error']['border_points'] for r in f['runs'].values() if 'error' in r)):,} of them). "
        "File by file, a border point loses the neighbours in the next tile: that is the seam. The seamless runs "
        "give the in-memory run's points (an error of 0 is bit-identical coordinates in the LAS files).",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
