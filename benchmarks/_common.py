"""What the benchmark scripts share: where the repository and the test data are, how a child
process reports its peak memory, one timer, the noisy sphere most of them run on, and the method
colours of every plot."""

import os
import statistics
import time
from pathlib import Path

import torch

from rpca_torch.data import gaussian_noise, sphere

ROOT = Path(__file__).resolve().parents[1]
# ../shared/data beside the checkout, or RPCA_TORCH_DATA.
DATA = Path(os.environ.get("RPCA_TORCH_DATA", ROOT.parent / "shared" / "data"))

# Source of a peak_mb() for the code strings that benchmarks run in child processes. VmHWM, not
# ru_maxrss: Linux carries a parent's ru_maxrss into its children.
PEAK_MB_SOURCE = """
def peak_mb():
    return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM")) / 1024
"""


def synchronize() -> None:
    """Wait for the GPU's queued work, where there is a GPU."""
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def timed(fn, repeats: int = 1, warm_up: bool = True) -> float:
    """Median seconds of ``repeats`` calls of fn() after one warm-up call (if warm_up), the GPU synchronised."""
    if warm_up:
        fn()
        synchronize()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def noisy_sphere(n: int, seed: int = 0, sigma: float = 0.01) -> torch.Tensor:
    """(n, 3) float32 points uniform on the unit sphere plus Gaussian noise of ``sigma`` (rpca_torch.data);
    child processes draw the same points with ``gaussian_noise(sphere(n, generator=g).points, sigma, g)``."""
    g = torch.Generator().manual_seed(seed)
    return gaussian_noise(sphere(n, generator=g).points, sigma, g)


# One colour per method in every plot of the docs (quality.py, edges.py, gallery.py): ours in
# saturated colours, the peers in muted greys. A method is matched by a word of its row name.
OURS_PAPER, OURS_AUTO, OURS_SHARP = "#e69f00", "#0072b2", "#d55e00"
METHOD_STYLES = (  # (words in the name, matplotlib style), first match wins
    (("preset('sharp')",), dict(color=OURS_SHARP, linewidth=2.6, marker="o")),
    (("preset('auto')",), dict(color=OURS_AUTO, linewidth=2.6, marker="o")),
    (("paper defaults", "rpca_denoise"), dict(color=OURS_PAPER, linewidth=2.0, marker="o")),
    (("recompute_knn=False",), dict(color=OURS_PAPER, linewidth=2.0, linestyle="--", marker="s")),
    (("knn grid",), dict(color=OURS_AUTO, linewidth=2.0, marker="o")),
    (("noisy input",), dict(color="#c8c8c8", linewidth=1.2, linestyle=":", marker=".")),
    (("plain PCA",), dict(color="#8c6d31", linewidth=1.2, linestyle="--", marker="v")),
    (("Open3D",), dict(color="#5a5a5a", linewidth=1.4, linestyle=":", marker="D")),
    (("cKDTree",), dict(color="#5a5a5a", linewidth=1.4, linestyle="-.", marker="P")),
    (("pykdtree",), dict(color="#7a7a7a", linewidth=1.4, linestyle="--", marker="X")),
    (("jet_smooth",), dict(color="#444444", linewidth=1.4, linestyle="--", marker="s")),
    (("torch_cluster",), dict(color="#a0a0a0", linewidth=1.4, linestyle=":", marker="v")),
    (("bilateral_smooth",), dict(color="#8a8a8a", linewidth=1.4, linestyle="-.", marker="^")),
    (("MovingLeastSquares",), dict(color="#b0b0b0", linewidth=1.2, linestyle="--", marker="x")),
    (("weighting='uniform'",), dict(color="#56b4e9", linewidth=1.4, marker="d")),
    (("shift=False",), dict(color="#009e73", linewidth=1.4, marker="d")),
    (("shrink=False",), dict(color="#cc79a7", linewidth=1.4, marker="d")),
    (("bias_correction=False",), dict(color="#000000", linewidth=1.4, marker="d")),
)


def method_style(name: str) -> dict:
    """The plot style of the method whose row is called ``name`` (grey for one not listed)."""
    return next((dict(style) for words, style in METHOD_STYLES if any(w in name for w in words)), dict(color="#777777"))
