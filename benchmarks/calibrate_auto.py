"""How the thresholds of iterations="auto" and bias_correction="auto" were chosen.

    python benchmarks/calibrate_auto.py

Synthetic shapes only (sphere, cube, torus in the unit sphere; 10K and 50K points; isotropic noise
0.25 % to 3 %), so that the real shapes of the quality benchmark stay unseen. For each cloud: the
noise ratio rho_t (1.4826 median plane residual over median 16-NN radius) after t passes, and the
distance to the true surface after T = 1..5 passes with bias strength 0, 0.5 or 1. Prints each
case's best (T, beta), the paper's default, and what rpca_denoise(iterations="auto",
bias_correction="auto") achieves.

A study: prints its tables, writes no doc (docs/beyond.md quotes it).
"""

from __future__ import annotations

import numpy as np
import torch

from rpca_torch import knn, rpca_denoise
from rpca_torch.adaptive import MAD_TO_SIGMA, noise_scale
from rpca_torch.data import cube, sphere, torus
from rpca_torch.passes import AUTO_MAX_ITERATIONS


def noise_ratio(x: torch.Tensor) -> float:
    residual, radius = noise_scale(x, knn(x, 16))
    return float(MAD_TO_SIGMA * residual.median() / radius.median())


def main() -> None:
    g = torch.Generator().manual_seed(1)
    regrets = {"paper": [], "no correction": [], "auto": []}
    for n in (10_000, 50_000):
        shapes = {
            "sphere": (sphere(n, generator=g).points, lambda p: (p.norm(dim=-1) - 1).abs()),
            "cube": ((c := cube(n, generator=g)).points / 3**0.5, lambda p, c=c: c.distance(p * 3**0.5) / 3**0.5),
            "torus": ((t := torus(n, generator=g)).points / 1.3, lambda p, t=t: t.distance(p * 1.3) / 1.3),
        }
        for name, (clean, distance) in shapes.items():
            for sigma in (0.0025, 0.005, 0.01, 0.02, 0.03):
                noisy = clean + sigma * torch.randn(clean.shape, generator=g)
                passes, rhos = [noisy], [noise_ratio(noisy)]
                for _ in range(AUTO_MAX_ITERATIONS + 1):
                    passes.append(rpca_denoise(passes[-1], 16, bias_correction=False).points)
                    rhos.append(noise_ratio(passes[-1]))
                base = distance(noisy).mean().item()
                error = {
                    (T, b): distance(passes[T] + b * (passes[T] - passes[T + 1])).mean().item() / base
                    for T in range(1, AUTO_MAX_ITERATIONS + 1)
                    for b in (0.0, 0.5, 1.0)
                }
                best = min(error, key=error.get)
                auto = (
                    distance(rpca_denoise(noisy, 16, iterations="auto", bias_correction="auto").points).mean().item()
                    / base
                )
                for key, value in (("paper", error[(1, 1.0)]), ("no correction", error[(1, 0.0)]), ("auto", auto)):
                    regrets[key].append(value / error[best] - 1)
                print(
                    f"{name:<6} {n:>6} sigma {sigma:.4f}  rho {[round(r, 3) for r in rhos]}  best {best} "
                    f"{error[best]:.3f}  "
                    f"paper {error[(1, 1.0)]:.3f}  auto {auto:.3f}",
                    flush=True,
                )
    print("mean excess error over the best choice: " + ", ".join(f"{k} {np.mean(v):.0%}" for k, v in regrets.items()))


if __name__ == "__main__":
    main()
