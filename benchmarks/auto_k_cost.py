"""What the presets cost: preset("auto") and preset("learned") against the paper's defaults, side by side.

    python benchmarks/auto_k_cost.py [--sizes 10000 100000 1000000] [--sigma 0.01]

A study for docs/auto_k.md and docs/rpcanet.md (prints a Markdown table). Noisy unit spheres
(benchmarks/_common.py), float32, each size and method in a fresh child process so that its peak
memory (VmHWM) is its own: the paper's defaults, preset("learned") (RPCANet) and preset("auto"),
each of the last two with, apart, its choice alone (``auto_k``; RPCANet's ``_chosen_sizes``), which is
the trials on the cloud (or its crop) and the noise estimate; the chosen k is printed.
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
run = dict(paper=rpca_denoise, learned=RPCADenoiser.preset("learned"), auto=RPCADenoiser.preset("auto"))[{method!r}]
run(x[:2000])  # warm-up
out = dict()
with torch.no_grad():
    start = time.perf_counter(); run(x); out["seconds"] = time.perf_counter() - start
    out["peak_mb"] = peak_mb()
    start = time.perf_counter()
    if {method!r} == "auto":
        out["k"] = int(auto_k(x))
    elif {method!r} == "learned":
        out["k"] = int(run._chosen_sizes(x[None], torch.tensor([len(x)]))[0])
    out["choice"] = time.perf_counter() - start
print(json.dumps(out))
"""
)


def measure(method: str, n: int, args) -> dict:
    """One method on one size, in its own process."""
    code = CHILD.format(benchmarks=str(ROOT / "benchmarks"), threads=args.threads, n=n, sigma=args.sigma, method=method)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--sigma", type=float, default=0.01)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    print(
        "| points | paper (s) | preset('learned') (s) | preset('auto') (s) | learned / paper | auto / paper "
        "| learned / auto | choice alone, learned / auto (s) | k chosen, learned / auto "
        "| peak MB paper / learned / auto |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in args.sizes:
        paper, learned, auto = (measure(method, n, args) for method in ("paper", "learned", "auto"))
        print(
            f"| {n:,} | {paper['seconds']:.2f} | {learned['seconds']:.2f} | {auto['seconds']:.2f} | "
            f"{learned['seconds'] / paper['seconds']:.1f}x | {auto['seconds'] / paper['seconds']:.1f}x | "
            f"{learned['seconds'] / auto['seconds']:.2f}x | {learned['choice']:.2f} / {auto['choice']:.2f} | "
            f"{learned['k']} / {auto['k']} | "
            f"{paper['peak_mb']:.0f} / {learned['peak_mb']:.0f} / {auto['peak_mb']:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
