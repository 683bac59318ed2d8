"""Outlier removal: rpca_torch.remove_outliers against Open3D's remove_statistical_outlier.

    python benchmarks/outliers.py [--output docs/outliers.md]

Shapes: 10K Poisson-disk samples of the meshes in ../shared/data/meshes (unit sphere), Gaussian
noise 1 %, then 1 %, 5 % and 20 % (of N) outliers uniform in the bounding box grown by 10 % of its
diagonal. Precision and recall of the removed points; then the inliers' point-to-mesh distance
(point -> face term, x 1e4) after denoising with the paper's defaults: without removal (plain PCA and
rpca_torch), after Open3D's removal, after ours. Open3D: nb_neighbors=20, std_ratio=2.0 (its
documentation's example); ours: k=16, threshold=3.0 (the defaults).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch

from rpca_torch import remove_outliers, rpca_denoise
from rpca_torch.data import uniform_outliers
from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.metrics import point_to_mesh_distance

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("RPCA_TORCH_DATA", ROOT.parent / "shared" / "data"))


def open3d_keep(points: torch.Tensor) -> torch.Tensor:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.double().numpy()))
    _, kept = cloud.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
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

            def p2m(p):
                return 1e4 * float(point_to_mesh_distance(p.double(), mesh.vertices, mesh.faces).point_to_face)

            result = {}
            for name, keep in (("Open3D remove_statistical_outlier", open3d_keep(points)), ("rpca_torch.remove_outliers", remove_outliers(points)[1])):
                removed = ~keep
                tp = int((removed & is_outlier).sum())
                precision = tp / max(int(removed.sum()), 1)
                recall = tp / int(is_outlier.sum())
                denoised = rpca_denoise(points[keep], 16).points
                inliers = denoised[~is_outlier[keep]]
                result[name] = (precision, recall, p2m(inliers))
            no_removal = {
                "plain PCA, no removal": rpca_denoise(points, 16, weighting="uniform", shift=False, bias_correction=False).points,
                "rpca_torch, no removal": rpca_denoise(points, 16).points,
            }
            for name, out in no_removal.items():
                result[name] = (None, None, p2m(out[~is_outlier]))
            rows[(path.name, fraction)] = result
            print(path.name, fraction, {k: tuple(None if v is None else round(v, 3) for v in t) for k, t in result.items()}, flush=True)
    methods = list(next(iter(rows.values())))
    lines = [
        "# Outlier removal (`python benchmarks/outliers.py`)",
        "",
        "Mean over the 5 meshes; precision / recall of the removed points, and the inliers' point-to-mesh distance x 1e4",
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
                cells.append(f"P {np.mean([v[0] for v in vals]):.2f}, R {np.mean([v[1] for v in vals]):.2f}, P2M {p2m:.2f}")
        lines.append(f"| {fraction:.0%} | " + " | ".join(cells) + " |")
    args.output.write_text("\n".join(lines) + "\n")
    print(args.output.read_text())


if __name__ == "__main__":
    main()
