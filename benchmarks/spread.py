"""What ``spread`` does where the truth is known exactly: a square patch with a boundary, and a sphere.

    python benchmarks/spread.py [--seeds 3]

A patch of the plane z = 0, [-0.7, 0.7]^2, 10,000 points (a jittered 100 x 100 grid), and the unit
sphere, 10,000 uniform points; Gaussian noise of 1 % and 2 % (of the patch's half-diagonal, about 1,
and of the sphere's radius). Each is denoised by preset('auto') with 0, 3 and 6 rounds of ``spread``;
per setting, the mean over the seeds of: the spacing's variation (standard deviation over mean of each
point's distance to its nearest), the distance to the true surface (RMS), and, for the patch, how far
the output reaches beyond its boundary (share of the points outside, 99th percentile of the distance
outside in grid spacings), and the seconds of the call (its k search included).

A study: prints its table, writes no doc (docs/beyond_the_paper.md quotes it).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from rpca_torch import RPCADenoiser
from rpca_torch.neighbors import knn

HALF_WIDTH, GRID = 0.7, 100
ROUNDS = (0, 3, 6)


def patch(rng: np.random.Generator) -> np.ndarray:
    """(GRID^2, 3) points of [-HALF_WIDTH, HALF_WIDTH]^2 x {0}, one per grid cell at a random place in it."""
    cells = np.stack(np.meshgrid(np.arange(GRID), np.arange(GRID)), -1).reshape(-1, 2)
    uv = (cells + rng.uniform(0.2, 0.8, cells.shape)) / GRID * 2 * HALF_WIDTH - HALF_WIDTH
    return np.c_[uv, np.zeros(len(uv))]


def sphere_points(rng: np.random.Generator) -> np.ndarray:
    x = rng.standard_normal((GRID * GRID, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def spacing_variation(x: torch.Tensor) -> float:
    nearest = (x - x[knn(x, 2)[:, 1]]).norm(dim=1)
    return float(nearest.std() / nearest.mean())


def measure(shape: str, points: torch.Tensor) -> dict:
    p = points.double().numpy()
    row = {"variation": spacing_variation(points.double())}
    if shape == "patch":
        outside = np.maximum(np.abs(p[:, :2]).max(1) - HALF_WIDTH, 0)
        row["rms"] = float(np.sqrt((p[:, 2] ** 2).mean()))
        row["outside"] = float((outside > 0).mean())
        row["p99"] = float(np.percentile(outside, 99)) / (2 * HALF_WIDTH / GRID)
    else:
        row["rms"] = float(np.sqrt(((np.linalg.norm(p, axis=1) - 1) ** 2).mean()))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args()
    results: dict = {}
    for seed in range(args.seeds):
        rng = np.random.default_rng(seed)
        for shape, make in (("patch", patch), ("sphere", sphere_points)):
            clean = make(rng)
            for sigma in (0.01, 0.02):
                noisy = torch.as_tensor(clean + sigma * rng.standard_normal(clean.shape), dtype=torch.float32)
                results.setdefault((shape, sigma, "noisy input"), []).append((measure(shape, noisy), 0.0))
                for rounds in ROUNDS:
                    model = RPCADenoiser.preset("auto", spread=rounds)
                    start = time.perf_counter()
                    with torch.no_grad():
                        out = model(noisy)
                    seconds = time.perf_counter() - start
                    results.setdefault((shape, sigma, f"spread={rounds}"), []).append((measure(shape, out), seconds))
    print(
        "| shape | noise | preset('auto') | spacing variation | RMS to the surface | outside the patch | "
        "p99 outside (spacings) | seconds |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|")
    for (shape, sigma, label), runs in results.items():
        cells = [statistics.mean(r[key] for r, _ in runs) for key in ("variation", "rms")]
        edge = (
            [
                f"{statistics.mean(r['outside'] for r, _ in runs):.3f}",
                f"{statistics.mean(r['p99'] for r, _ in runs):.2f}",
            ]
            if shape == "patch"
            else ["-", "-"]
        )
        seconds = statistics.mean(s for _, s in runs)
        print(
            f"| {shape} | {sigma:.0%} | {label} | {cells[0]:.3f} | {cells[1]:.4f} | "
            + " | ".join(edge)
            + f" | {seconds:.2f} |"
        )


if __name__ == "__main__":
    main()
