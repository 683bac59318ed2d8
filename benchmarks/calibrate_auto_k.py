"""How the constants of k="auto" (rpca_torch/adaptive.py) were chosen.

    python benchmarks/calibrate_auto_k.py [--quick]

Calibration data, and only this: synthetic shapes (sphere, cube, torus, thin torus of minor radius
0.08; 5K, 10K, 50K uniform samples; noise 0.5, 1, 2, 3 %) and the training meshes of
benchmarks/train.py (bunny, cow, spot; 10K and 50K Poisson-disk samples with seed 5 and noise
seed 11, unlike the quality benchmark's draws; noise 1, 2, 3 %). fandisk, Icosahedron, the
PU-Net and Pointfilter clouds stay unseen.

For every case and every rule (slack of the ordinary regime x isotropy threshold of the
noise-bound regime, whose slack is 8 and which alone gets a second pass where the size chosen
after the first is >= 2/3 of the first's), the error (point-to-surface for the synthetic shapes,
two-way point-to-mesh for the meshes, x 1e4) of the paper's method at the chosen size(s), divided
by the best of the paper's method over fixed k in {8, 16, 32, 64, 96} with one pass and
k in {16, 32, 64} with two. Prints the rules by geometric-mean regret on each data set, with the
worst ratio to the paper's defaults (k = 16); then the cost of k="auto" against the paper's k = 16,
side by side.

A study: prints its tables, writes no doc (its printout is docs/auto_k_calibration.txt).
"""

from __future__ import annotations

import argparse
import functools
import itertools
import os
import time

import numpy as np
import torch
from _common import DATA

from rpca_torch import knn, rpca_denoise
from rpca_torch.adaptive import (
    AUTO_K_CANDIDATES,
    AUTO_K_ISOTROPY_SIZE,
    AUTO_K_KEEP_GOING,
    AUTO_K_QUANTILE,
    AUTO_K_REFERENCE,
    AUTO_K_SAMPLE,
    AUTO_K_SLACK_NOISY,
    prefix_eigenvalues,
)
from rpca_torch.data import cube, sphere, torus
from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.metrics import point_to_mesh_distance

SIZES = sorted({*AUTO_K_CANDIDATES, AUTO_K_REFERENCE, AUTO_K_ISOTROPY_SIZE})
SLACKS, ISOTROPY = (4.0, 6.0, 8.0), (0.3, 0.4, 0.5, 0.6, float("inf"))  # inf: one regime


def synthetic(quick: bool):
    g = torch.Generator().manual_seed(1)
    for n in (5000,) if quick else (5000, 10000, 50000):
        c, t, thin = cube(n, generator=g), torus(n, generator=g), torus(n, minor=0.08, generator=g)
        shapes = {
            "sphere": (sphere(n, generator=g).points, lambda p: (p.norm(dim=-1) - 1).abs()),
            "cube": (c.points / 3**0.5, lambda p, c=c: c.distance(p * 3**0.5) / 3**0.5),
            "torus": (t.points / 1.3, lambda p, t=t: t.distance(p * 1.3) / 1.3),
            "thin torus": (thin.points / 1.08, lambda p, t=thin: t.distance(p * 1.08) / 1.08),
        }
        for name, (clean, distance) in shapes.items():
            for sigma in (0.005, 0.01, 0.02, 0.03):
                noisy = clean + sigma * torch.randn(clean.shape, generator=g)
                yield f"{name} {n // 1000}K {sigma:.1%}", noisy, lambda p, d=distance: float((d(p) ** 2).mean()) * 1e4


def training_meshes(quick: bool):
    for name in ("stanford-bunny.obj",) if quick else ("stanford-bunny.obj", "cow.obj", "spot.obj"):
        mesh = normalise_mesh(load_mesh(DATA / "meshes" / name))
        for n in (10000,) if quick else (10000, 50000):
            clean, _ = sample_mesh(mesh, n, method="poisson", seed=5)
            for sigma in (0.01, 0.02, 0.03):
                noisy = (
                    clean + sigma * torch.as_tensor(np.random.default_rng(11).standard_normal(clean.shape))
                ).float()
                yield (
                    f"{name} {n // 1000}K {sigma:.0%}",
                    noisy,
                    lambda p, m=mesh: float(point_to_mesh_distance(p.double(), m.vertices, m.faces).total) * 1e4,
                )


def residual_table(x: torch.Tensor):
    """The cloud's noise floor (median residual at AUTO_K_REFERENCE), its isotropy (median l0 / l1 at
    AUTO_K_ISOTROPY_SIZE) and the AUTO_K_QUANTILE residual at each size."""
    sample = knn(x, max(SIZES))[:: max(1, len(x) // AUTO_K_SAMPLE)]
    lam = prefix_eigenvalues(x, sample, SIZES).clamp(min=0)
    wide = lam[:, SIZES.index(AUTO_K_ISOTROPY_SIZE)]
    isotropy = float((wide[:, 0] / wide[:, 1].clamp(min=1e-30)).median())
    return (
        float(lam[:, SIZES.index(AUTO_K_REFERENCE), 0].median()),
        isotropy,
        torch.quantile(lam[..., 0], AUTO_K_QUANTILE, dim=0).tolist(),
    )


def pick(table, slack: float) -> int:
    floor, _, high = table
    fits = [s for s, v in zip(SIZES, high, strict=True) if v <= slack * floor and s in AUTO_K_CANDIDATES]
    return max(fits) if fits else AUTO_K_CANDIDATES[0]


def errors(noisy: torch.Tensor, score) -> dict:
    """Every rule's error on one case, and the oracle's and the paper's."""
    once = functools.lru_cache(None)(lambda k: rpca_denoise(noisy, k, bias_correction=False).points)
    table_after = functools.lru_cache(None)(lambda k: residual_table(once(k)))
    one_pass = functools.lru_cache(None)(lambda k: score(rpca_denoise(noisy, k).points))
    two_passes = functools.lru_cache(None)(lambda k1, k2: score(rpca_denoise(once(k1), k2).points))
    table = residual_table(noisy)
    out = {"paper": one_pass(16)}
    for slack, isotropy in itertools.product(SLACKS, ISOTROPY):
        if table[1] >= isotropy:  # noise-bound: the wide slack, and a second pass where the noise asks
            k1 = pick(table, AUTO_K_SLACK_NOISY)
            k2 = pick(table_after(k1), AUTO_K_SLACK_NOISY)
            second = k2 >= AUTO_K_KEEP_GOING * k1 and k1 > AUTO_K_CANDIDATES[0]
            out[(slack, isotropy)] = two_passes(k1, k2) if second else one_pass(k1)
        else:
            out[(slack, isotropy)] = one_pass(pick(table, slack))
    out["oracle"] = min(min(one_pass(k) for k in (8, 16, 32, 64, 96)), min(two_passes(k, k) for k in (16, 32, 64)))
    return out


def cost(quick: bool) -> None:
    """Seconds of k="auto" (with iterations="auto") and of the paper's k = 16, side by side."""
    g = torch.Generator().manual_seed(0)
    print("\ncost, noisy spheres (1 % noise): points, paper k = 16 (s), preset('auto') (s), ratio")
    for n in (10_000,) if quick else (10_000, 100_000, 1_000_000):
        x = sphere(n, generator=g).points
        x = x + 0.01 * torch.randn(x.shape, generator=g)
        seconds = []
        for run in (lambda x=x: rpca_denoise(x, 16), lambda x=x: rpca_denoise(x, "auto", iterations="auto")):
            run()  # warm
            start = time.perf_counter()
            run()
            seconds.append(time.perf_counter() - start)
        print(f"  {n:>9}  {seconds[0]:8.2f}  {seconds[1]:8.2f}  {seconds[1] / seconds[0]:5.1f}x", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="5K synthetic shapes and the 10K bunny only")
    args = parser.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    results = {"training meshes": [], "synthetic shapes": []}
    for label, source in (("training meshes", training_meshes), ("synthetic shapes", synthetic)):
        for name, noisy, score in source(args.quick):
            results[label].append(errors(noisy, score))
            print(
                f"{name:<28} oracle {results[label][-1]['oracle']:8.4f}  paper {results[label][-1]['paper']:8.4f}",
                flush=True,
            )
    for label, rows in results.items():
        print(
            f"\n{label}, {len(rows)} cases; rule (ordinary slack, isotropy threshold): geometric-mean error over the "
            "oracle, "
            "worst over the paper's defaults, cases > 1.05 x the paper"
        )
        ranked = []
        for rule in [key for key in rows[0] if isinstance(key, tuple)]:
            regret = np.array([r[rule] / r["oracle"] for r in rows])
            versus_paper = np.array([r[rule] / r["paper"] for r in rows])
            ranked.append(
                (
                    float(np.exp(np.log(regret).mean())),
                    float(versus_paper.max()),
                    int((versus_paper > 1.05).sum()),
                    rule,
                )
            )
        for regret, worst, over, rule in sorted(ranked):
            print(f"  {str(rule):<14} {regret:6.3f}  {worst:6.2f}  {over}")
    cost(args.quick)


if __name__ == "__main__":
    main()
