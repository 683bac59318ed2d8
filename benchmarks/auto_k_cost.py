"""What k="auto" costs: preset("auto") against the paper's defaults, side by side, and where its time goes.

    python benchmarks/auto_k_cost.py [--sizes 10000 100000 1000000] [--sigma 0.01]

A study for docs/auto_k.md (prints a Markdown table). Noisy unit spheres (benchmarks/_common.py),
float32, each size in a fresh child process so that peak memory (VmHWM) is its own: the paper's
defaults, then preset("auto") and, apart, its choice alone (``auto_k``), which is the trials on the
cloud (or its crop) and the noise estimate; the chosen k and passes are printed.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from _common import PEAK_MB_SOURCE, ROOT

CHILD = (
    PEAK_MB_SOURCE
    + """
import json, sys, time, torch
sys.path.insert(0, {benchmarks!r})
from _common import noisy_sphere
from rpca_torch import RPCADenoiser, auto_k, rpca_denoise
torch.set_num_threads({threads})
x = noisy_sphere({n}, sigma={sigma})
rpca_denoise(x[:2000])  # warm-up
with torch.no_grad():
    start = time.perf_counter(); rpca_denoise(x); paper = time.perf_counter() - start
    paper_mb = peak_mb()
    start = time.perf_counter(); k = int(auto_k(x)); choice = time.perf_counter() - start
    preset = RPCADenoiser.preset("auto")
    start = time.perf_counter(); preset(x); full = time.perf_counter() - start
print(json.dumps(dict(paper=paper, choice=choice, preset=full, k=k, peak_mb=peak_mb(), paper_mb=paper_mb)))
"""
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--sigma", type=float, default=0.01)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    print(
        "| points | paper (s) | preset('auto') (s) | ratio | its choice alone (s) | k chosen | peak MB paper / preset |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n in args.sizes:
        code = CHILD.format(benchmarks=str(ROOT / "benchmarks"), threads=args.threads, n=n, sigma=args.sigma)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(
            f"| {n:,} | {r['paper']:.2f} | {r['preset']:.2f} | {r['preset'] / r['paper']:.1f}x | {r['choice']:.2f} | "
            f"{r['k']} | {r['paper_mb']:.0f} / {r['peak_mb']:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
