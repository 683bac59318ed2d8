"""Adaptive neighbourhood sizes: the three criteria against a fixed k, and a picture of the chosen k.

    python benchmarks/adaptive_k.py [--output docs/adaptive_k.md]

10K Poisson-disk samples of the 5 meshes (unit sphere), isotropic noise 1 %, 2 %, 3 %; the paper's
passes with k = 16 against k="adaptive" (candidates 8-48) with each criterion; point-to-mesh x 1e4,
mean over the meshes. The picture: the sizes chosen on fandisk at 1 % noise.

Writes a doc: docs/adaptive_k.md and docs/adaptive_k.png (`make docs`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from _common import DATA, ROOT

from rpca_torch import knn, rpca_denoise
from rpca_torch.adaptive import candidate_scores, choose_sizes, prefix_eigenvalues
from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.metrics import point_to_mesh_distance
from rpca_torch.options import DEFAULT_K_CANDIDATES

CRITERIA = ("residual", "eigenentropy", "surface_variation")


def chosen_sizes(points: torch.Tensor, criterion: str) -> torch.Tensor:
    idx = knn(points, max(DEFAULT_K_CANDIDATES))
    scores = candidate_scores(prefix_eigenvalues(points, idx, DEFAULT_K_CANDIDATES), criterion)
    return choose_sizes(
        scores, DEFAULT_K_CANDIDATES, criterion, (idx >= 0).sum(1), torch.zeros(len(points), dtype=torch.long)
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "adaptive_k.md")
    args = parser.parse_args()
    methods = {"k = 16": dict(k=16)} | {f"adaptive, {c}": dict(k="adaptive", k_criterion=c) for c in CRITERIA}
    results = {(m, s): [] for m in methods for s in (0.01, 0.02, 0.03)}
    mean_k = {(c, s): [] for c in CRITERIA for s in (0.01, 0.02, 0.03)}
    for path in sorted((DATA / "meshes").iterdir()):
        mesh = normalise_mesh(load_mesh(path))
        clean, _ = sample_mesh(mesh, 10_000, method="poisson", seed=0)
        for sigma in (0.01, 0.02, 0.03):
            noisy = (
                clean + sigma * torch.randn(clean.shape, generator=torch.Generator().manual_seed(1), dtype=clean.dtype)
            ).float()
            for name, kwargs in methods.items():
                out = rpca_denoise(noisy, **kwargs).points
                results[(name, sigma)].append(
                    1e4 * float(point_to_mesh_distance(out.double(), mesh.vertices, mesh.faces).total)
                )
            for c in CRITERIA:
                mean_k[(c, sigma)].append(chosen_sizes(noisy, c).float().mean().item())
        print(path.name, flush=True)
    lines = [
        "# Adaptive neighbourhood sizes (`python benchmarks/adaptive_k.py`)",
        "",
        "Point-to-mesh distance x 1e4 (mean over the 5 meshes, 10K points), the paper's two passes; in brackets the "
        "mean chosen k.",
        "",
        "| method | 1 % | 2 % | 3 % |",
        "|---|---:|---:|---:|",
    ]
    for name in methods:
        cells = []
        for s in (0.01, 0.02, 0.03):
            extra = f" (k {np.mean(mean_k[(name.split(', ')[1], s)]):.0f})" if name.startswith("adaptive") else ""
            cells.append(f"{np.mean(results[(name, s)]):.2f}{extra}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    picture = args.output.with_suffix(".png")
    plot(picture)
    lines += ["", f"![chosen k on fandisk]({picture.name})"]
    args.output.write_text("\n".join(lines) + "\n")
    print(args.output.read_text())


def plot(path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mesh = normalise_mesh(load_mesh(DATA / "meshes" / "fandisk.obj"))
    clean, _ = sample_mesh(mesh, 30_000, method="poisson", seed=0)
    noisy = (
        clean + 0.01 * torch.randn(clean.shape, generator=torch.Generator().manual_seed(1), dtype=clean.dtype)
    ).float()
    sizes = chosen_sizes(noisy, "residual").numpy()
    fig = plt.figure(figsize=(12, 6))
    p = noisy.numpy()
    for i, (elev, azim) in enumerate(((25, 40), (25, 220))):
        ax = fig.add_axes([0.45 * i, 0.0, 0.5, 0.92], projection="3d")
        sc = ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=sizes, s=1.5, cmap="viridis", vmin=8, vmax=48)
        ax.view_init(elev=elev, azim=azim)
        ax.set_box_aspect(np.ptp(p, 0))
        ax.set_axis_off()
        ax.set_zoom(1.5) if hasattr(ax, "set_zoom") else None
    fig.colorbar(sc, cax=fig.add_axes([0.93, 0.2, 0.015, 0.5]), label="chosen k (residual criterion)")
    fig.suptitle("fandisk, 30K points, 1 % noise: small k at edges and corners, large k on flat faces")
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
