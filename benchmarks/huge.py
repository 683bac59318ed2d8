"""Peak memory and time for one huge cloud, tiled against untiled (each in its own process).

    python benchmarks/huge.py [--points 10000000] [--tile 1000000] [--k 16 | --k auto]

A study: prints its figures, writes no doc (docs/benchmarks.md quotes them). ``--k auto`` runs
preset("auto") (k="auto", iterations="auto"), whose size is chosen once for the whole cloud, untiled
and tiled alike.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

from _common import PEAK_MB_SOURCE

RUN = (
    """
import sys, time, torch
from rpca_torch import rpca_denoise
from rpca_torch.data import gaussian_noise, sphere
from rpca_torch.tiling import rpca_denoise_tiled
n, tile = int(sys.argv[1]), int(sys.argv[2])
k = sys.argv[4] if sys.argv[4] == "auto" else int(sys.argv[4])
options = dict(iterations="auto") if k == "auto" else {}
g = torch.Generator().manual_seed(0)
x = gaussian_noise(sphere(n, generator=g).points, 0.01, g)
"""
    + PEAK_MB_SOURCE
    + """
def peak_gb():
    return peak_mb() / 1024
before = peak_gb()
start = time.perf_counter()
out = rpca_denoise_tiled(x, k, max_tile_points=tile, **options) if tile else rpca_denoise(x, k, **options)
seconds = time.perf_counter() - start
torch.save(out.points, sys.argv[3])
print(f"{before:.2f} {peak_gb():.2f} {seconds:.1f}")
"""
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=10_000_000)
    parser.add_argument("--tile", type=int, default=1_000_000)
    parser.add_argument("--k", default="16", help="an integer, or auto")
    args = parser.parse_args()
    import tempfile

    import torch

    with tempfile.TemporaryDirectory() as tmp:
        results = {}
        for name, tile in (("tiled", args.tile), ("untiled", 0)):
            out = subprocess.run(
                [sys.executable, "-c", RUN, str(args.points), str(tile), f"{tmp}/{name}.pt", args.k],
                capture_output=True,
                text=True,
                check=True,
            )
            before, peak, seconds = map(float, out.stdout.split())
            results[name] = (before, peak, seconds)
            print(f"{name:>8}: {seconds:.1f} s, peak RSS {before:.2f} GB before the call -> {peak:.2f} GB", flush=True)
        diff = (torch.load(f"{tmp}/tiled.pt") - torch.load(f"{tmp}/untiled.pt")).abs().max().item()
        print(
            f"{args.points:,} points, k {args.k}, tiles of {args.tile:,}: largest difference tiled - untiled {diff:.3g}"
        )


if __name__ == "__main__":
    main()
