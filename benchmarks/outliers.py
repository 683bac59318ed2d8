"""Outlier removal: rpca_torch.remove_outliers against Open3D's remove_statistical_outlier.

    python benchmarks/outliers.py [--output docs/outliers.md]

Shapes: 10K Poisson-disk samples of the meshes in ../shared/data/meshes (unit sphere), Gaussian
noise 1 %, then 1 %, 5 % and 20 % (of N) outliers uniform in the bounding box grown by 10 % of its
diagonal. Precision and recall of the removed points; then the inliers' point-to-mesh distance
(point -> face term, x 1e4) after denoising with the paper's defaults: without removal (plain PCA and
rpca_torch), after Open3D's removal, after ours. Open3D: nb_neighbors=20, std_ratio=2.0 (its
documentation's example); ours: k=16, threshold=3.0 (the defaults).

Then hostile inputs (the A5 cases of ../shared/cases/reliability.md): a clean unit sphere (1000
points) beside 900 or 1100 points at the origin (invalid depth pixels), a clean 30 x 30 planar grid,
and 200 sphere points plus one far point scaled by 1e20 and 1e150 (float64), with Open3D's
statistical filter as above and its radius filter (16 points within 0.2 for the sphere, 0.1 for
the grid of spacing 0.034).

Writes a doc: docs/outliers.md (`make docs`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from _common import DATA, ROOT

from rpca_torch import data, remove_outliers, rpca_denoise
from rpca_torch.data import uniform_outliers
from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.metrics import point_to_mesh_distance


def open3d_keep(points: torch.Tensor, radius: float = None) -> torch.Tensor:
    """Open3D's statistical filter (20, 2.0), or with ``radius`` its radius filter (16 points)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.double().numpy()))
    if radius is None:
        _, kept = cloud.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    else:
        _, kept = cloud.remove_radius_outlier(nb_points=16, radius=radius)
    keep = torch.zeros(len(points), dtype=torch.bool)
    keep[torch.as_tensor(kept, dtype=torch.long)] = True
    return keep


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "outliers.md")
    args = parser.parse_args()
    rows = {}
    for path in sorted((DATA / "meshes").iterdir()):
        mesh = normalise_mesh(load_mesh(path))
        clean, _ = sample_mesh(mesh, 10_000, method="poisson", seed=0)
        g = torch.Generator().manual_seed(0)
        noisy = (clean + 0.01 * torch.randn(clean.shape, generator=g, dtype=clean.dtype)).float()
        for fraction in (0.01, 0.05, 0.2):
            points, is_outlier = uniform_outliers(noisy, fraction, generator=g)

            def p2m(p, mesh=mesh):
                return 1e4 * float(point_to_mesh_distance(p.double(), mesh.vertices, mesh.faces).point_to_face)

            result = {}
            for name, keep in (
                ("Open3D remove_statistical_outlier", open3d_keep(points)),
                ("rpca_torch.remove_outliers", remove_outliers(points)[1]),
            ):
                removed = ~keep
                tp = int((removed & is_outlier).sum())
                precision = tp / max(int(removed.sum()), 1)
                recall = tp / int(is_outlier.sum())
                denoised = rpca_denoise(points[keep], 16).points
                inliers = denoised[~is_outlier[keep]]
                result[name] = (precision, recall, p2m(inliers))
            no_removal = {
                "plain PCA, no removal": rpca_denoise(
                    points, 16, weighting="uniform", shift=False, bias_correction=False
                ).points,
                "rpca_torch, no removal": rpca_denoise(points, 16).points,
            }
            for name, out in no_removal.items():
                result[name] = (None, None, p2m(out[~is_outlier]))
            rows[(path.name, fraction)] = result
            print(
                path.name,
                fraction,
                {k: tuple(None if v is None else round(v, 3) for v in t) for k, t in result.items()},
                flush=True,
            )
    methods = list(next(iter(rows.values())))
    lines = [
        "# Outlier removal (`python benchmarks/outliers.py`)",
        "",
        "Mean over the 5 meshes; precision / recall of the removed points, and the inliers' point-to-mesh distance x "
        "1e4",
        "after denoising (paper defaults). See the docstring of benchmarks/outliers.py for the protocol.",
        "",
        "| outliers | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for fraction in (0.01, 0.05, 0.2):
        cells = []
        for m in methods:
            vals = [rows[(name, f)][m] for (name, f) in rows if f == fraction]
            p2m = np.mean([v[2] for v in vals])
            if vals[0][0] is None:
                cells.append(f"P2M {p2m:.2f}")
            else:
                cells.append(
                    f"P {np.mean([v[0] for v in vals]):.2f}, R {np.mean([v[1] for v in vals]):.2f}, P2M {p2m:.2f}"
                )
        lines.append(f"| {fraction:.0%} | " + " | ".join(cells) + " |")
    args.output.write_text("\n".join(lines + [""] + hostile_cases()) + "\n")
    print(args.output.read_text())


def hostile_cases() -> list:
    """The table of the hostile inputs (see the module docstring): what each filter keeps."""
    sphere = data.sphere(1000, generator=torch.Generator().manual_seed(0), dtype=torch.float64).points
    grid = torch.stack(torch.meshgrid(torch.linspace(0, 1, 30), torch.linspace(0, 1, 30), indexing="ij"), -1).reshape(
        -1, 2
    )
    grid = torch.cat([grid, torch.zeros(900, 1)], 1).double()
    far = torch.cat([sphere[:200], torch.tensor([[3.0, 3.0, 3.0]], dtype=torch.float64)])
    filters = {
        "rpca_torch.remove_outliers": lambda p, r: remove_outliers(p)[1],
        "Open3D statistical (20, 2.0)": lambda p, r: open3d_keep(p),
        "Open3D radius (16 points)": lambda p, r: open3d_keep(p, r),
    }
    lines = [
        "## Hostile inputs: what each filter keeps",
        "",
        "| input | " + " | ".join(filters) + " |",
        "|---|" + "---|" * len(filters),
    ]
    for zeros in (900, 1100):
        x = torch.cat([sphere, torch.zeros(zeros, 3, dtype=torch.float64)])
        kept = [f(x, 0.2) for f in filters.values()]
        cells = (f"{int(k[:1000].sum())}/1000 sphere, {int(k[1000:].sum())}/{zeros} origin" for k in kept)
        lines.append(f"| sphere + {zeros} points at the origin | " + " | ".join(cells) + " |")
    kept = [f(grid, 0.1) for f in filters.values()]
    lines.append("| clean 30 x 30 grid | " + " | ".join(f"{int(k.sum())}/900" for k in kept) + " |")
    for scale in (1e20, 1e150):
        kept = [f(far * scale, 0.2 * scale) for f in filters.values()]
        cells = (f"{int(k[:200].sum())}/200 sphere, far {'kept' if k[-1] else 'removed'}" for k in kept)
        lines.append(f"| 200 sphere points + 1 far, x {scale:g} | " + " | ".join(cells) + " |")
    return lines


if __name__ == "__main__":
    main()
