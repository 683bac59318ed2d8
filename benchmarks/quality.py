"""Denoising quality of rpca_torch and its peers on real shapes: the README's benchmark table.

    python benchmarks/quality.py [--quick] [--output docs/quality.md]

Inputs (../shared/data, or RPCA_TORCH_DATA):
- meshes/: 5 meshes, normalised to the unit sphere (bounding-box centre, farthest vertex at 1),
  10K and 50K Poisson-disk samples;
- punet_mc5k/: the 10 clean 5000-point PU-Net test clouds, normalised the same way;
- noise: isotropic Gaussian with sigma = 1 %, 2 %, 3 % (the PU-Net protocol), fixed seeds;
- pointfilter/: the 2 clean 100K clouds with their given noisy versions (0.5 % of the diagonal),
  normalised by the clean cloud's frame.

Metrics, all x 1e4 in the unit-sphere frame: Chamfer distance to the clean cloud (PyTorch3D's
definition) and, where a mesh exists, the point-to-mesh distance (PyTorch3D's
point_mesh_face_distance: point -> face plus face -> point, squared); where none exists, P2S: the
mean squared distance to the tangent plane of the nearest clean point (the given normals for PU-Net,
plain PCA normals of the clean cloud for Pointfilter).

k: every method that takes a neighbourhood size gets the same search, k in {8, 16, 32, 64}: for each
input and method, the k with the lowest Chamfer distance on a second, independent noise draw of the
same input (a validation draw; for Pointfilter, whose noise is given, the clean cloud with our own
noise of the same sigma). The table reports the other draw.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from baselines import PCLWorker, bilateral_filter, cgal_available, cgal_bilateral_smooth, cgal_jet_smooth
from scipy.spatial import cKDTree

from rpca_torch import RPCADenoiser, rpca_denoise
from rpca_torch.data import load_points
from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.metrics import chamfer_distance, point_to_mesh_distance

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("RPCA_TORCH_DATA", ROOT.parent / "shared" / "data"))
MESHES = ["fandisk.obj", "stanford-bunny.obj", "cow.obj", "spot.obj", "Icosahedron.off"]
K_GRID = (8, 16, 32, 64)


def rpca(**switches):
    def run(points: np.ndarray, k: int) -> np.ndarray:
        return rpca_denoise(torch.as_tensor(points, dtype=torch.float32), k, **switches).points.double().numpy()

    return run


def rpca_module(module: RPCADenoiser, search_k: bool = True):
    def run(points: np.ndarray, k: int) -> np.ndarray:
        if search_k:
            module.k = k
        with torch.no_grad():
            return module(torch.as_tensor(points, dtype=torch.float32)).double().numpy()

    run.searches_k = search_k
    return run


def learned_module() -> RPCADenoiser:
    """The strengths fitted by benchmarks/train.py (docs/learned.json)."""
    values = json.loads((ROOT / "docs" / "learned.json").read_text())
    module = RPCADenoiser(learnable=True, iterations=len(values["step_sizes"]))
    with torch.no_grad():
        for name, value in values.items():
            getattr(module, name).copy_(torch.as_tensor(value))
    return module


def methods(pcl: PCLWorker) -> dict:
    """name -> f(points, k); None as f means the noisy input itself."""
    table = {
        "noisy input": None,
        "plain PCA projection": rpca(weighting="uniform", shift=False, bias_correction=False),
        "rpca_torch (paper defaults)": rpca(),
        "  weighting='uniform'": rpca(weighting="uniform"),
        "  shift=False": rpca(shift=False),
        "  shrink=False": rpca(shrink=False),
        "  bias_correction=False": rpca(bias_correction=False),
        "k='adaptive' (residual criterion)": rpca_module(RPCADenoiser(k="adaptive"), search_k=False),
        "iterations='auto'": rpca(iterations="auto"),
        "bias_correction='auto'": rpca(bias_correction="auto"),
        "learned strengths (benchmarks/train.py)": rpca_module(learned_module()),
        "preset('auto')": rpca_module(RPCADenoiser.preset("auto")),
        "bilateral filter": bilateral_filter,
    }
    if cgal_available():
        table["CGAL jet_smooth_point_set"] = cgal_jet_smooth
        table["CGAL bilateral_smooth_point_set"] = cgal_bilateral_smooth
    if pcl.available:
        table["PCL MovingLeastSquares"] = pcl
    return table


def tangent_plane_distance(clean: np.ndarray, normals: np.ndarray, points: np.ndarray) -> float:
    _, nearest = cKDTree(clean).query(points, workers=-1)
    return float(np.mean(((points - clean[nearest]) * normals[nearest]).sum(1) ** 2))


def pca_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    _, idx = cKDTree(points).query(points, k=k, workers=-1)
    nb = points[idx] - points[idx].mean(1, keepdims=True)
    return np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))[1][:, :, 0]


def unit_frame(points: np.ndarray):
    centre = (points.max(0) + points.min(0)) / 2
    return centre, np.linalg.norm(points - centre, axis=1).max()


def cases(quick: bool):
    """Yield dicts: group, name, noise, clean, noisy (reported draw), validation (k-search draw), scorer."""
    sizes = (10_000,) if quick else (10_000, 50_000)
    noises = (0.02,) if quick else (0.01, 0.02, 0.03)
    meshes = MESHES[:2] if quick else MESHES
    for mesh_name in meshes:
        mesh = normalise_mesh(load_mesh(DATA / "meshes" / mesh_name))
        vertices, faces = mesh.vertices, mesh.faces
        for n in sizes:
            clean, _ = sample_mesh(mesh, n, method="poisson", seed=0)
            clean = clean.numpy()
            for sigma in noises:
                draws = [clean + sigma * np.random.default_rng(seed).standard_normal(clean.shape) for seed in (1, 2)]
                p2m = lambda p, v=vertices, f=faces: float(point_to_mesh_distance(torch.as_tensor(p), v, f).total)  # noqa: E731
                yield dict(group=f"meshes, {n // 1000}K Poisson-disk", name=mesh_name, noise=sigma, clean=clean, noisy=draws[0], validation=draws[1], second=("P2M", p2m))
    if quick:
        return
    for path in sorted((DATA / "punet_mc5k").glob("*.xyz")):
        points, normals = load_points(path)
        centre, scale = unit_frame(points.numpy())
        clean, normals = (points.numpy() - centre) / scale, normals.numpy() / np.linalg.norm(normals.numpy(), axis=1, keepdims=True)
        for sigma in noises:
            draws = [clean + sigma * np.random.default_rng(seed).standard_normal(clean.shape) for seed in (1, 2)]
            p2s = lambda p, c=clean, nn=normals: tangent_plane_distance(c, nn, p)  # noqa: E731
            yield dict(group="PU-Net clouds, 5K", name=path.stem, noise=sigma, clean=clean, noisy=draws[0], validation=draws[1], second=("P2S", p2s))
    for path in sorted((DATA / "pointfilter").glob("*_100K.npy")):
        raw_clean = np.load(path).astype(np.float64)
        raw_noisy = np.load(path.with_name(path.stem + "_0.005.npy")).astype(np.float64)
        centre, scale = unit_frame(raw_clean)
        clean, noisy = (raw_clean - centre) / scale, (raw_noisy - centre) / scale
        sigma = float(np.std(noisy - clean))
        validation = clean + sigma * np.random.default_rng(2).standard_normal(clean.shape)
        normals = pca_normals(clean)
        p2s = lambda p, c=clean, nn=normals: tangent_plane_distance(c, nn, p)  # noqa: E731
        yield dict(group="Pointfilter clouds, 100K (given noise)", name=path.stem, noise=0.005, clean=clean, noisy=noisy, validation=validation, second=("P2S", p2s))


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return float(chamfer_distance(torch.as_tensor(a), torch.as_tensor(b)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 meshes, 10K points, 2 %% noise, k in {8, 16, 32}")
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "quality.md")
    parser.add_argument("--reuse", action="store_true", help="take the rows of methods already in OUTPUT's .json (same inputs: the seeds are fixed) instead of running them again")
    args = parser.parse_args()
    previous = {}
    if args.reuse and args.output.with_suffix(".json").exists():
        previous = {(r["group"], r["shape"], r["noise"], r["method"]): r for r in json.loads(args.output.with_suffix(".json").read_text())}
    k_grid = K_GRID[:3] if args.quick else K_GRID
    start_all = time.perf_counter()
    pcl = PCLWorker()
    table = methods(pcl)
    rows = []
    for case in cases(args.quick):
        second_name, second = case["second"]
        for name, fn in table.items():
            key = (case["group"], case["name"], case["noise"], name)
            if key in previous:
                rows.append(previous[key])
                continue
            if fn is None:
                out, seconds, k = case["noisy"], 0.0, None
            else:
                searches = getattr(fn, "searches_k", True)
                k = min(k_grid, key=lambda kk: chamfer(fn(case["validation"], kk), case["clean"])) if searches else None
                start = time.perf_counter()
                out = fn(case["noisy"], k)
                seconds = getattr(fn, "seconds", None) if isinstance(fn, PCLWorker) else time.perf_counter() - start
            rows.append(dict(group=case["group"], shape=case["name"], noise=case["noise"], method=name, k=k, seconds=seconds,
                             chamfer=chamfer(out, case["clean"]) * 1e4, second_name=second_name, second=second(out) * 1e4))
        print(f"{case['group']:<40} {case['name']:<22} {case['noise']:.3f}  done at {time.perf_counter() - start_all:7.1f} s", flush=True)
    pcl.close()
    total = time.perf_counter() - start_all
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.with_suffix(".json").write_text(json.dumps(rows, indent=0))
    args.output.write_text(render(rows, list(table), args, total, reused=sum(row in previous.values() for row in rows)))
    plot(rows, list(table), args.output.with_suffix(".png"))
    print(args.output.read_text())


def render(rows, method_names, args, total, reused) -> str:
    cmd = "python benchmarks/quality.py" + (" --quick" if args.quick else "")
    lines = [
        f"# Denoising quality (`{cmd}`, {total / 60:.0f} min on {platform.machine()}, {os.cpu_count()} cores)",
        "",
        *([f"This run reused {reused} of the {len(rows)} rows from an earlier run (`--reuse`); its time counts only the others.", ""] if reused else []),
        "Mean over the shapes of each group; Chamfer and P2M/P2S x 1e4 in the unit-sphere frame (lower is better);",
        "k: the most frequent choice of the validation search over k in {8, 16, 32, 64}; time: mean seconds per cloud at that k.",
        "See the docstring of benchmarks/quality.py for the protocol.",
    ]
    by_group = defaultdict(list)
    for row in rows:
        by_group[row["group"]].append(row)
    lines += ["", "## Summary: P2M (meshes) or P2S (clouds) x 1e4", "", *summary(by_group, method_names)]
    for group, group_rows in by_group.items():
        noises = sorted({r["noise"] for r in group_rows})
        second = group_rows[0]["second_name"]
        header = " | ".join(f"CD {n:.1%} | {second} {n:.1%}" for n in noises)
        lines += ["", f"## {group}", "", f"| method | {header} | k | time (s) |", "|---|" + "---:|" * (2 * len(noises) + 2)]
        for method in method_names:
            cells = []
            mrows = [r for r in group_rows if r["method"] == method]
            for n in noises:
                nrows = [r for r in mrows if r["noise"] == n]
                cells += [f"{np.mean([r['chamfer'] for r in nrows]):.2f}", f"{np.mean([r['second'] for r in nrows]):.2f}"]
            ks = [r["k"] for r in mrows if r["k"] is not None]
            k = max(set(ks), key=ks.count) if ks else ("adaptive" if "adaptive" in method else "-")
            seconds = np.mean([r["seconds"] for r in mrows if r["seconds"] is not None]) if mrows else 0
            lines.append(f"| {method.strip() if not method.startswith('  ') else '&nbsp;&nbsp;' + method.strip()} | " + " | ".join(cells) + f" | {k} | {seconds:.2f} |")
    return "\n".join(lines) + "\n"


def summary(by_group, method_names) -> list:
    """One row per method, one column per group and noise level: the second metric."""
    columns = [(group, n) for group, group_rows in by_group.items() for n in sorted({r["noise"] for r in group_rows})]
    short = {group: group.split(",")[0].replace("meshes", "mesh").replace(" clouds", "") + " " + group.split(",")[1].split()[0] for group in by_group}
    lines = ["| method | " + " | ".join(f"{short[g]} {n:.1%}" for g, n in columns) + " |", "|---|" + "---:|" * len(columns)]
    for method in method_names:
        values = [np.mean([r["second"] for r in by_group[g] if r["method"] == method and r["noise"] == n]) for g, n in columns]
        lines.append(f"| {method.strip()} | " + " | ".join(f"{v:.2f}" for v in values) + " |")
    return lines


def plot(rows, method_names, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(dict.fromkeys(r["group"] for r in rows))
    fig, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 5), squeeze=False)
    for ax, group in zip(axes[0], groups):
        noises = sorted({r["noise"] for r in rows if r["group"] == group})
        width = 0.8 / len(method_names)
        for i, method in enumerate(method_names):
            values = [np.mean([r["second"] for r in rows if r["group"] == group and r["method"] == method and r["noise"] == n]) for n in noises]
            ax.bar(np.arange(len(noises)) + i * width, values, width, label=method.strip())
        ax.set_xticks(np.arange(len(noises)) + 0.4, [f"{n:.1%}" for n in noises])
        ax.set_title(group)
        ax.set_ylabel(f"{rows[0]['second_name'] if group.startswith('meshes') else 'P2S'} x 1e4")
        ax.set_yscale("log")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
