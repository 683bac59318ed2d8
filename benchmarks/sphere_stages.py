"""Effect of each stage on a noisy unit sphere (10,000 points, Gaussian noise sigma = 0.01, k = 16).

    python benchmarks/sphere_stages.py [--seeds 5]

Prints the mean distance to the sphere after denoising, as a fraction of the
noisy input's, for the paper's defaults and with each stage switched off.

A study: prints its table, writes no doc (docs/api.md quotes it).
"""

from __future__ import annotations

import argparse
import statistics

import torch

from rpca_torch import rpca_denoise
from rpca_torch.data import gaussian_noise, sphere

VARIANTS = {
    "paper defaults": {},
    "weighting='uniform'": {"weighting": "uniform"},
    "shift=False": {"shift": False},
    "shrink=False": {"shrink": False},
    "bias_correction=False": {"bias_correction": False},
    "plain PCA projection (uniform, no shift, no bias correction)": {
        "weighting": "uniform",
        "shift": False,
        "bias_correction": False,
    },
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    ratios = {name: [] for name in VARIANTS}
    for seed in range(args.seeds):
        generator = torch.Generator().manual_seed(seed)
        shape = sphere(10_000, generator=generator)
        noisy = gaussian_noise(shape.points, 0.01, generator)
        before = shape.distance(noisy).mean()
        for name, switches in VARIANTS.items():
            ratios[name].append(float(shape.distance(rpca_denoise(noisy, 16, **switches).points).mean() / before))
    print(f"mean distance to the sphere after / before, over {args.seeds} seeds (mean, min-max)")
    for name, values in ratios.items():
        print(f"  {name:<62} {statistics.mean(values):.3f}  ({min(values):.3f}-{max(values):.3f})")


if __name__ == "__main__":
    main()
