"""The measurements behind two defaults: eigen_solver="auto" and recompute_knn=True.

    python benchmarks/choices.py [--output docs/choices.md]

1. Eigen solvers on D = 3 (float32): the solve alone on the weighted covariances of a noisy
   10^6-point sphere, the whole filter at 10^5 and 10^6 points with each solver (median of 3
   runs after a warm-up, side by side), and the angles of both float32 solvers' normals to
   float64 eigh's on the first pass's weighted covariances of real samples (the 5 meshes, 50K
   points, 2 % noise): largest over the neighbourhoods whose normal is well defined (relative
   gap (l1 - l0) / l2 > 1e-2), and the 99.9th percentile over all.
2. Reusing the first pass's neighbourhoods in later passes (recompute_knn=False) against
   searching anew (the paper's F(F(P))), for the paper's defaults and for preset("auto"):
   point-to-mesh distance x 1e4 on the 5 meshes, 10K and 50K Poisson-disk samples, noise 1 %,
   2 %, 3 %, k = 16.

Writes a doc: docs/choices.md (`make docs`).
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch
from _common import DATA, ROOT, timed
from _common import noisy_sphere as sphere

from rpca_torch import RPCADenoiser, knn, rpca_denoise
from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.linalg import smallest_eigenpair, weighted_mean_cov
from rpca_torch.metrics import point_to_mesh_distance
from rpca_torch.stages import robust_weights

MESHES = ["fandisk.obj", "stanford-bunny.obj", "cow.obj", "spot.obj", "Icosahedron.off"]


def covariances(x: torch.Tensor, k: int = 16) -> torch.Tensor:
    neighbourhoods = x[knn(x, k)]
    neighbourhoods = neighbourhoods - neighbourhoods[:, :1]
    weights = robust_weights(neighbourhoods - neighbourhoods.mean(1, keepdim=True), None, "inverse")
    return weighted_mean_cov(neighbourhoods, weights)[1]


def angles(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Unoriented angles (radians) between unit vectors (M, 3)."""
    return torch.acos((a.double() * b.double()).sum(-1).abs().clamp(max=1.0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "choices.md")
    args = parser.parse_args()
    lines = ["# Measurements behind two defaults (`python benchmarks/choices.py`)", ""]

    cov = covariances(sphere(1_000_000))
    solve = {s: timed(lambda s=s: smallest_eigenpair(cov, s), 3) for s in ("eigh", "closed_form")}
    lines += [
        "## Eigen solver (float32, k = 16)",
        "",
        "| what | eigh | closed_form | eigh / closed_form |",
        "|---|---:|---:|---:|",
    ]
    lines.append(
        f"| solve alone, 10^6 covariances | {solve['eigh']:.3f} s | {solve['closed_form']:.3f} s | "
        f"{solve['eigh'] / solve['closed_form']:.1f} |"
    )
    for n in (100_000, 1_000_000):
        x = sphere(n)
        full = {s: timed(lambda s=s, x=x: rpca_denoise(x, 16, eigen_solver=s), 3) for s in ("eigh", "closed_form")}
        lines.append(
            f"| whole filter, {n:,} points | {full['eigh']:.3f} s | {full['closed_form']:.3f} s | "
            f"{full['eigh'] / full['closed_form']:.2f} |"
        )
        print(lines[-1], flush=True)
    errors = {"eigh": ([], []), "closed_form": ([], [])}  # (well defined, all)
    reuse_rows = []
    for name in MESHES:
        mesh = normalise_mesh(load_mesh(DATA / "meshes" / name))
        for n in (10_000, 50_000):
            clean, _ = sample_mesh(mesh, n, method="poisson", seed=0)
            clean = clean.float()
            for sigma in (0.01, 0.02, 0.03):
                noisy = clean + sigma * torch.randn(clean.shape, generator=torch.Generator().manual_seed(1))
                if n == 50_000 and sigma == 0.02:
                    cov = covariances(noisy)
                    values, vectors = torch.linalg.eigh(cov.double())
                    defined = (values[:, 1] - values[:, 0]) / values[:, 2] > 1e-2
                    for solver, (well, every) in errors.items():
                        error = angles(smallest_eigenpair(cov, solver)[1], vectors[..., 0])
                        well.append(error[defined])
                        every.append(error)

                def p2m(p, mesh=mesh):
                    return 1e4 * float(point_to_mesh_distance(p.double(), mesh.vertices, mesh.faces).total)

                with torch.no_grad():
                    outputs = [
                        rpca_denoise(noisy, 16).points,
                        rpca_denoise(noisy, 16, recompute_knn=False).points,
                        RPCADenoiser.preset("auto")(noisy),
                        RPCADenoiser.preset("auto", recompute_knn=False)(noisy),
                    ]
                reuse_rows.append((name, n, sigma, *map(p2m, outputs)))
                print(reuse_rows[-1], flush=True)
    lines += [
        "",
        "Normals against float64 eigh (5 meshes, 50K points, 2 % noise, first pass), radians:",
        "",
        "| float32 solver | largest, well-defined normals | 99.9th percentile, all |",
        "|---|---:|---:|",
    ]
    for solver, (well, every) in errors.items():
        lines.append(
            f"| {solver} | {torch.cat(well).max():.1e} | {torch.quantile(torch.cat(every)[:1_000_000], 0.999):.1e} |"
        )
    lines.append("")
    lines += [
        "## recompute_knn (k = 16): point-to-mesh x 1e4, mean over the 5 meshes",
        "",
        "| points | noise | paper defaults | recompute_knn=False | preset('auto') | preset('auto', "
        "recompute_knn=False) |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for n in (10_000, 50_000):
        for sigma in (0.01, 0.02, 0.03):
            here = [r for r in reuse_rows if r[1] == n and r[2] == sigma]
            lines.append(
                f"| {n:,} | {sigma:.0%} | "
                + " | ".join(f"{statistics.mean(r[c] for r in here):.2f}" for c in range(3, 7))
                + " |"
            )
    args.output.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
