"""Time each k-NN backend at several cloud sizes, to justify what knn_backend="auto" picks.

    python benchmarks/knn_backends.py [--quick] [--output docs/knn_backends.md]

Points are uniform on the unit sphere (float32, k = 16), and two hostile clouds:
a sensor's ground scan (density falling steeply with the range) and a sphere with
10 far outliers; each figure is the median of several runs after a warm-up, all
backends measured in this one process so their ratios are comparable.

Writes a doc: docs/knn_backends.md (`make docs`).
"""

from __future__ import annotations

import argparse
import platform
import textwrap
from pathlib import Path

import torch
from _common import ROOT, timed

from rpca_torch import data, knn
from rpca_torch.data import scenes
from rpca_torch.neighbors import has_pykdtree, has_torch_cluster

HOSTILE = ("ground scan", "ground scan from 0.5 m", "far outliers")


def cloud(kind: str, batch: int, n: int, generator: torch.Generator) -> torch.Tensor:
    """(batch, n, 3) float32 points: "sphere", clean unit spheres (rpca_torch.data); "ground scan", one
    sensor's ground scan (rpca_torch.data.scenes), from the sensor or from a minimum range of 0.5 m
    (of 50); "far outliers", a unit sphere whose last 10 points are moved 100 radii out."""
    if kind.startswith("ground scan"):
        min_range = 0.5 if kind == "ground scan from 0.5 m" else 0.0
        return torch.from_numpy(scenes.ground_scan(n, min_range=min_range)).float()[None].repeat(batch, 1, 1)
    spheres = torch.stack([data.sphere(n, generator=generator).points for _ in range(batch)])
    if kind == "far outliers":
        spheres[:, -10:] *= 100.0
    return spheres


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "knn_backends.md")
    parser.add_argument("--device", default="cpu", help="cpu, or cuda (kdtree left out: it is CPU only)")
    args = parser.parse_args()

    backends = ["brute", "kdtree", "grid"] + (["torch_cluster"] if has_torch_cluster() else [])
    backends += ["pykdtree"] if has_pykdtree() else []
    if args.device != "cpu":
        backends = [b for b in backends if b not in ("kdtree", "pykdtree")]
    sizes = [(1, 256), (1, 512), (1, 1024), (1, 4096), (1, 10_000), (1, 16384), (1, 65536)]
    sizes += [(256, 256), (256, 2048), (16, 4096)]
    if not args.quick:
        sizes += [(1, 262144), (1, 1_000_000), (1, 4_000_000), (1, 10_000_000)]
    elif args.device != "cpu":  # where grid should overtake brute force on a GPU (CUDA_GRID_MIN_POINTS)
        sizes += [(1, 262144), (1, 1_000_000)]
    hostile_n = 65536 if args.quick else 1_000_000
    cases = [("sphere", *size) for size in sizes] + [(kind, 1, hostile_n) for kind in HOSTILE]
    generator = torch.Generator().manual_seed(0)
    rows = []
    for kind, batch, n in cases:
        x = cloud(kind, batch, n, generator).to(args.device)
        times = {}
        for backend in backends:
            if backend == "brute" and batch * n * n > 4e10 or backend == "torch_cluster" and n > 1_000_000:
                times[backend] = None  # quadratic (brute) or minutes (torch-cluster at 10^7): not informative
                continue
            repeats = 1 if batch * n >= 262144 else (3 if args.quick else 5)
            times[backend] = timed(lambda x=x, backend=backend: knn(x, 16, backend=backend), repeats)
        best = min((t, b) for b, t in times.items() if t is not None)[1]
        rows.append((kind, batch, n, times, best))
        cells = "  ".join(f"{b}={t * 1e3:9.1f} ms" if t is not None else f"{b}=      n/a" for b, t in times.items())
        print(f"{kind:<12} B={batch:<3} N={n:<8} {cells}  fastest: {best}", flush=True)

    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(render(rows, backends, args))
    print(f"wrote {args.output}")


def render(rows: list, backends: list[str], args: argparse.Namespace) -> str:
    """docs/knn_backends.md from the rows (cloud, B, N, seconds per backend, fastest) of a run."""
    lines = [
        f"# k-NN backends on {'CPU' if args.device == 'cpu' else args.device}",
        "",
        f"`python benchmarks/knn_backends.py{' --quick' if args.quick else ''}`; "
        f"{platform.processor() or platform.machine()}, "
        f"{torch.get_num_threads()} torch threads, torch {torch.__version__}; k = 16, float32, points on the unit "
        "sphere, then a sensor's ground scan (`rpca_torch.data.scenes.ground_scan`: a third of the points within "
        "1 % of its range; again with a real scanner's minimum range, 0.5 m of 50) and a unit sphere whose last "
        "10 points lie 100 radii out; "
        "median wall time of the full `knn()` call (search, sorting, self-first fix).",
        "",
        "| cloud | clouds B | points per cloud N | " + " | ".join(f"{b} (ms)" for b in backends) + " | fastest |",
        "|---|---:|---:|" + "---:|" * len(backends) + "---|",
    ]
    for kind, batch, n, times, best in rows:
        cells = " | ".join(f"{times[b] * 1e3:.1f}" if times[b] is not None else "n/a" for b in backends)
        lines.append(f"| {kind} | {batch} | {n} | {cells} | {best} |")
    single = {n: times for kind, batch, n, times, _ in rows if kind == "sphere" and batch == 1 and n >= 10_000}
    smallest = min(single)
    lines += ["", f"Time per point against N = {smallest} (single clouds; flat is linear):", ""]
    for backend in [b for b in ("kdtree", "pykdtree", "grid") if b in backends]:
        ratios = ", ".join(
            f"{n}: {single[n][backend] / n / (single[smallest][backend] / smallest):.2f}" for n in sorted(single)
        )
        lines.append(f"- {backend}: {ratios}")
    for kind, _, n, times, _ in rows:
        if kind != "sphere" and n in single:
            ratios = ", ".join(f"{b} {times[b] / single[n][b]:.2f}" for b in backends if times[b] and single[n][b])
            lines.append(f"- {kind} over the sphere at {n} points: {ratios}")
    if 1_000_000 in single and "kdtree" in backends:
        for other in [b for b in ("grid", "pykdtree") if b in backends]:
            ratio = single[1_000_000][other] / single[1_000_000]["kdtree"]
            lines.append(f"- {other} / kdtree at 10^6 points: {ratio:.2f}")
    lines += ["", *auto_rule_text(rows, backends)]
    return "\n".join(lines) + "\n"


def auto_rule_text(rows: list, backends: list[str]) -> list[str]:
    """What knn_backend="auto" picks on CPU and why, with this run's wins where the run can show them."""
    wins = sum(best == "pykdtree" for *_, best in rows)
    million = next((t for kind, batch, n, t, _ in rows if kind == "sphere" and batch == 1 and n == 1_000_000), None)
    if million and million.get("torch_cluster") and million.get("kdtree"):
        against_cluster = (
            f"torch-cluster took {million['torch_cluster'] / million['kdtree']:.1f}x its time at 10^6 points"
        )
    else:
        against_cluster = "torch-cluster slower at large sizes in the runs that set this rule"
    pykdtree = (
        f"the fastest in {wins} of {len(rows)} rows of this run" if "pykdtree" in backends else "not installed here"
    )
    grid = (
        "The grid search (`rpca_torch/grid.py`) is pure torch and runs on any device; on this CPU it is slower than "
        "the k-d trees and `auto` does not pick it here; on CUDA without torch-cluster `auto` takes it from "
        "CUDA_GRID_MIN_POINTS points, an estimate until a GPU run measures the crossover."
    )
    cpu = (
        '`knn_backend="auto"` on CPU (`rpca_torch/neighbors.py`): pykdtree, where installed, for every cloud of more '
        f"than 256 points (the same neighbours as cKDTree; {pykdtree}). Without it: torch-cluster, when installed, "
        "for clouds of up to 1024 points (in the runs that set this rule it won on batches of many small clouds and "
        "tied with cKDTree on single clouds of 512-1024 points), else brute force up to 256 points; cKDTree for "
        f"everything larger ({against_cluster}). Brute force grows quadratically and is only a fallback beyond a "
        "few hundred points."
    )
    return [textwrap.fill(grid, 105), "", textwrap.fill(cpu, 105)]


if __name__ == "__main__":
    main()
