"""The per-cloud overhead of rpca_denoise on a small cloud: what is not search or arithmetic.

    python benchmarks/overhead.py [--points 2048] [--repeats 200]

A study: prints its figures (docs/benchmarks.md quotes them).

For one noisy sphere of --points points (k 16, float32, the paper's defaults: two passes with
fresh neighbourhoods), the median wall time of rpca_denoise against the median of its compute
done by hand on the same Z-ordered unit-frame table: knn_padded twice (the first and the second
pass's search) and rpca_pass twice. The difference is the overhead of one call: validation,
the unit frame and the Z-order, the layouts, the bias correction and the dispatch. Repeats
alternate between the two so that the machine's drift touches both alike.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from _common import noisy_sphere

from rpca_torch import rpca_denoise
from rpca_torch.neighbors import knn_padded, spatial_order
from rpca_torch.passes import bias_corrected, rpca_pass


def by_hand(table: torch.Tensor, k: int) -> torch.Tensor:
    """The two searches and two passes of the paper's defaults on a Z-ordered table (N, 3)."""
    lengths = torch.tensor([len(table)])
    current = table
    passes = []
    for _ in range(2):
        neighbours = knn_padded(current[None], lengths, k, "auto", z_ordered=True)[0]
        current = rpca_pass(current, neighbours)[0]  # knn_padded puts each point first
        passes.append(current)
    return bias_corrected(passes[0], passes[1], 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2048)
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    x = noisy_sphere(args.points)
    centre = (x.amax(0) + x.amin(0)) / 2
    table = (x - centre) / (x.amax(0) - x.amin(0)).amax() * 2
    table = table[spatial_order(table[None], torch.tensor([len(table)]))[0]].contiguous()
    whole, compute = [], []
    for _ in range(10):  # warm-up
        rpca_denoise(x, 16)
        by_hand(table, 16)
    for _ in range(args.repeats):
        start = time.perf_counter()
        rpca_denoise(x, 16)
        whole.append(time.perf_counter() - start)
        start = time.perf_counter()
        by_hand(table, 16)
        compute.append(time.perf_counter() - start)
    w, c = statistics.median(whole) * 1e3, statistics.median(compute) * 1e3
    print(f"{args.points} points, k 16, {torch.get_num_threads()} threads, median of {args.repeats}:")
    print(f"  rpca_denoise {w:.2f} ms; its searches and passes by hand {c:.2f} ms; overhead {w - c:.2f} ms per cloud")


if __name__ == "__main__":
    main()
