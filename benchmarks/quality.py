"""Denoising quality of rpca_torch and its peers on real shapes: the tables of the README and docs/benchmarks.md.

    python benchmarks/quality.py [--quick] [--reuse | --plots-only] [--output docs/quality.md]

Inputs (../shared/data, or RPCA_TORCH_DATA):
- meshes/: 5 meshes, normalised to the unit sphere (bounding-box centre, farthest vertex at 1),
  10K and 50K Poisson-disk samples (the Score-Denoise protocol, Luo & Hu 2021);
- punet_mc5k/: the 10 clean 5000-point PU-Net test clouds, normalised the same way;
- noise: isotropic Gaussian with sigma = 1 %, 2 %, 3 % (the PU-Net protocol), fixed seeds;
- pointfilter/: the 2 clean 100K clouds with their given noisy versions (0.5 % of the diagonal),
  normalised by the clean cloud's frame.

Metrics, all x 1e4 in the unit-sphere frame: Chamfer distance to the clean cloud (PyTorch3D's
chamfer_distance: mean squared nearest-neighbour distance each way, summed) and, where a mesh
exists, the point-to-mesh distance (PyTorch3D's point_mesh_face_distance: point -> face plus
face -> point, squared); where none exists, P2S: the mean squared distance to the tangent plane of
the nearest clean point (the given normals for PU-Net, plain PCA normals of the clean cloud for
Pointfilter).

Two settings of every method:
- "what a user gets" (the headline): no parameter chosen against the truth. Ours at the paper's
  defaults (k = 16), at preset("auto") (k chosen from the data) and at preset("sharp"); CGAL jet_smooth_point_set at
  k = 24 (its example: "default is 24 for real-life point sets"); CGAL bilateral_smooth_point_set
  at k = 120, sharpness 25 degrees, 3 runs (its example's settings); PCL MovingLeastSquares at the
  resampling tutorial's radius (0.03 m on the 0.25 m bunny scan, i.e. 12 % of the bounding-box
  diagonal, scaled to each cloud).
- "with an oracle k": every method that takes a neighbourhood size gets the same search,
  k in {8, 16, 32, 64}: for each input and method, the k with the lowest Chamfer distance on a
  second, independent noise draw of the same input (a validation draw; for Pointfilter, whose
  noise is given, the clean cloud with our own noise of the same sigma). The table reports the
  other draw.

Writes a doc: docs/quality.md, .json, .png (ours against the peers) and _stages.png (the paper's
stages switched off one at a time) (`make docs`).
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
from _common import DATA, ROOT, method_style
from baselines import PCLWorker, bilateral_filter, cgal_available, cgal_bilateral_smooth, cgal_jet_smooth
from scipy.spatial import cKDTree

from rpca_torch import RPCADenoiser, rpca_denoise
from rpca_torch.data import load_points
from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.metrics import chamfer_distance, point_to_mesh_distance

MESHES = ["fandisk.obj", "stanford-bunny.obj", "cow.obj", "spot.obj", "Icosahedron.off"]
K_GRID = (8, 16, 32, 64)
# CGAL's examples: jet_smoothing_example.cpp ("default is 24 for real-life point sets") and
# bilateral_smooth_point_set_example.cpp (k = 120, sharpness 25, 3 runs); PCL's resampling
# tutorial: radius 0.03 on bun0.pcd, the Stanford bunny, whose bounding-box diagonal is 0.2502.
CGAL_JET_K = 24
CGAL_BILATERAL_K = 120
PCL_TUTORIAL_RADIUS_SHARE = 0.03 / 0.2502
DEFAULTS, ORACLE = "what a user gets", "oracle k"
# The last full run's 95 min (76 for the oracle rows, 17 for the rest), plus the 8 more that the two
# presets' rows took with k="auto"'s trials (11 min against about 3), plus preset('learned')'s row
# (about 9 min with its own choice of k, in an 11 min run beside preset('auto')'s): an estimate.
FROM_SCRATCH_MINUTES = 112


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
    """name -> f(points, k), each run at the k of the oracle search (some search nothing)."""
    table = {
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
        "preset('auto'), k searched": rpca_module(RPCADenoiser.preset("auto")),
        SHARP_ORACLE: rpca_module(RPCADenoiser.preset("sharp")),
        "bilateral filter": bilateral_filter,
    }
    if cgal_available():
        table["CGAL jet_smooth_point_set"] = cgal_jet_smooth
        table["CGAL bilateral_smooth_point_set"] = cgal_bilateral_smooth
    if pcl.available:
        table["PCL MovingLeastSquares"] = pcl
    return table


def fixed(fn, k: int):
    """fn(points, k) with the k fixed in advance: nothing is searched."""

    def run(points: np.ndarray, _k) -> np.ndarray:
        return fn(points, k)

    run.searches_k = False
    run.fixed_k = k
    return run


def pcl_tutorial(pcl: PCLWorker):
    """PCL MovingLeastSquares at the tutorial's radius, as a share of the cloud's bounding-box diagonal."""

    def run(points: np.ndarray, _k) -> np.ndarray:
        diagonal = float(np.linalg.norm(points.max(0) - points.min(0)))
        return pcl.with_radius(points, PCL_TUTORIAL_RADIUS_SHARE * diagonal)

    run.searches_k, run.worker = False, pcl
    return run


def default_methods(pcl: PCLWorker) -> dict:
    """name -> f(points, k): what a user gets, every setting fixed before the data is seen."""
    table = {
        "noisy input": None,
        "rpca_torch, paper defaults (k = 16)": fixed(rpca(), 16),
        "rpca_torch, preset('auto')": rpca_module(RPCADenoiser.preset("auto"), search_k=False),
        SPREAD: rpca_module(RPCADenoiser.preset("auto", spread=SPREAD_ROUNDS), search_k=False),
        SHARP: rpca_module(RPCADenoiser.preset("sharp"), search_k=False),
        LEARNED: rpca_module(RPCADenoiser.preset("learned"), search_k=False),
    }
    if cgal_available():
        table[f"CGAL jet_smooth_point_set (k = {CGAL_JET_K})"] = fixed(cgal_jet_smooth, CGAL_JET_K)
        table[f"CGAL bilateral_smooth_point_set (k = {CGAL_BILATERAL_K})"] = fixed(
            cgal_bilateral_smooth, CGAL_BILATERAL_K
        )
    if pcl.available:
        table["PCL MovingLeastSquares (tutorial radius)"] = pcl_tutorial(pcl)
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
                yield dict(
                    group=f"meshes, {n // 1000}K Poisson-disk",
                    name=mesh_name,
                    noise=sigma,
                    clean=clean,
                    noisy=draws[0],
                    validation=draws[1],
                    second=("P2M", p2m),
                )
    if quick:
        return
    for path in sorted((DATA / "punet_mc5k").glob("*.xyz")):
        points, normals = load_points(path)
        centre, scale = unit_frame(points.numpy())
        clean, normals = (
            (points.numpy() - centre) / scale,
            normals.numpy() / np.linalg.norm(normals.numpy(), axis=1, keepdims=True),
        )
        for sigma in noises:
            draws = [clean + sigma * np.random.default_rng(seed).standard_normal(clean.shape) for seed in (1, 2)]
            p2s = lambda p, c=clean, nn=normals: tangent_plane_distance(c, nn, p)  # noqa: E731
            yield dict(
                group="PU-Net clouds, 5K",
                name=path.stem,
                noise=sigma,
                clean=clean,
                noisy=draws[0],
                validation=draws[1],
                second=("P2S", p2s),
            )
    for name, clean, noisy, sigma in pointfilter_clouds():
        validation = clean + sigma * np.random.default_rng(2).standard_normal(clean.shape)
        normals = pca_normals(clean)
        p2s = lambda p, c=clean, nn=normals: tangent_plane_distance(c, nn, p)  # noqa: E731
        yield dict(
            group="Pointfilter clouds, 100K (given noise)",
            name=name,
            noise=0.005,
            clean=clean,
            noisy=noisy,
            validation=validation,
            second=("P2S", p2s),
        )


def pointfilter_clouds():
    """Yield each Pointfilter cloud's name, clean and given noisy points (N, 3) in the clean cloud's
    unit frame, and the noise's standard deviation there."""
    for path in sorted((DATA / "pointfilter").glob("*_100K.npy")):
        raw_clean = np.load(path).astype(np.float64)
        raw_noisy = np.load(path.with_name(path.stem + "_0.005.npy")).astype(np.float64)
        centre, scale = unit_frame(raw_clean)
        clean, noisy = (raw_clean - centre) / scale, (raw_noisy - centre) / scale
        yield path.stem, clean, noisy, float(np.std(noisy - clean))


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return float(chamfer_distance(torch.as_tensor(a), torch.as_tensor(b)))


def run_method(case: dict, fn, k_grid) -> dict:
    """One method on one case: its output's metrics, the k it ran at and its time."""
    if fn is None:
        out, seconds, k = case["noisy"], 0.0, None
    else:
        searches = getattr(fn, "searches_k", True)
        k = (
            min(k_grid, key=lambda kk: chamfer(fn(case["validation"], kk), case["clean"]))
            if searches
            else getattr(fn, "fixed_k", None)
        )
        start = time.perf_counter()
        out = fn(case["noisy"], k)
        worker = fn if isinstance(fn, PCLWorker) else getattr(fn, "worker", None)
        seconds = worker.seconds if worker is not None else time.perf_counter() - start  # PCL: its own process's time
    second_name, second = case["second"]
    return dict(
        group=case["group"],
        shape=case["name"],
        noise=case["noise"],
        k=k,
        seconds=seconds,
        chamfer=chamfer(out, case["clean"]) * 1e4,
        second_name=second_name,
        second=second(out) * 1e4,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 meshes, 10K points, 2 %% noise, k in {8, 16, 32}")
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "quality.md")
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="take the rows of methods already in OUTPUT's .json (same inputs: the seeds are fixed) "
        "instead of running them again",
    )
    parser.add_argument(
        "--plots-only", action="store_true", help="redraw the pictures from OUTPUT's .json and stop (seconds)"
    )
    args = parser.parse_args()
    if args.plots_only:
        plots(json.loads(args.output.with_suffix(".json").read_text()), args.output)
        return
    previous = {}
    if args.reuse and args.output.with_suffix(".json").exists():
        previous = {
            (r["group"], r["shape"], r["noise"], r["method"]): r
            for r in json.loads(args.output.with_suffix(".json").read_text())
        }
    k_grid = K_GRID[:3] if args.quick else K_GRID
    start_all = time.perf_counter()
    pcl = PCLWorker()
    tables = {DEFAULTS: default_methods(pcl), ORACLE: methods(pcl)}
    rows = []
    for case in cases(args.quick):
        for setting, table in tables.items():
            for name, fn in table.items():
                key = (case["group"], case["name"], case["noise"], name)
                row = previous[key] if key in previous else run_method(case, fn, k_grid)
                rows.append({**row, "method": name, "setting": setting})
        print(
            f"{case['group']:<40} {case['name']:<22} {case['noise']:.3f}  done at "
            f"{time.perf_counter() - start_all:7.1f} s",
            flush=True,
        )
    pcl.close()
    total = time.perf_counter() - start_all
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.with_suffix(".json").write_text(json.dumps(rows, indent=0))
    reused = sum((r["group"], r["shape"], r["noise"], r["method"]) in previous for r in rows)
    names = {setting: list(table) for setting, table in tables.items()}
    args.output.write_text(render(rows, names, args, total, reused))
    plots(rows, args.output)
    print(args.output.read_text())


def render(rows, names: dict, args, total, reused) -> str:
    """docs/quality.md: the no-ground-truth table, targets, the Score-Denoise table, the oracle table, the groups."""
    cmd = "python benchmarks/quality.py" + (" --quick" if args.quick else "")
    if reused == len(rows):  # a re-rendering: its minute says nothing of the benchmark's cost
        when = [
            f"# Denoising quality (`{cmd}`, on {platform.machine()}, {os.cpu_count()} cores)",
            "",
            f"This page was rewritten from the rows of earlier runs (`--reuse`, all {len(rows)} reused); "
            f"from scratch the benchmark takes about {FROM_SCRATCH_MINUTES} min on this machine (estimated: "
            "FROM_SCRATCH_MINUTES in benchmarks/quality.py says how).",
            "",
        ]
    else:
        when = [
            f"# Denoising quality (`{cmd}`, {total / 60:.0f} min on {platform.machine()}, {os.cpu_count()} cores)",
            "",
            *(
                [
                    f"This run reused {reused} of the {len(rows)} rows from an earlier run (`--reuse`); its time "
                    "counts only the others.",
                    "",
                ]
                if reused
                else []
            ),
        ]
    lines = [
        *when,
        "Mean over the shapes of each group; Chamfer and P2M/P2S x 1e4 in the unit-sphere frame (lower is better).",
        "See the docstring of benchmarks/quality.py for the protocol and each peer's settings.",
    ]
    by_group = defaultdict(list)
    for row in rows:
        by_group[row["group"]].append(row)
    lines += [
        "",
        "## What a user gets: no parameter chosen against the truth",
        "",
        "P2M (meshes) or P2S (clouds) x 1e4.",
        "",
        *summary(by_group, names[DEFAULTS]),
    ]
    lines += [
        "",
        "![P2M and P2S against the noise level: ours and the peers at their documented settings](quality.png)",
        "",
        "PCL's tutorial radius (P2M about 40) is off this picture's scale; Pointfilter's clouds have one noise level "
        "(table above).",
    ]
    lines += ["", "## Targets (issues 11, 12 and 16)", "", *targets(rows)]
    mesh_groups = [g for g in by_group if g.startswith("meshes")]
    if mesh_groups:
        lines += ["", *score_denoise(rows, mesh_groups, names)]
    lines += [
        "",
        f"## With an oracle k (k in {{{', '.join(map(str, K_GRID))}}} chosen against the truth on a validation draw)",
        "",
        *summary(by_group, ["noisy input", *names[ORACLE]]),
    ]
    lines += [
        "",
        "![each stage of the paper switched off in turn, its error over the paper's defaults](quality_stages.png)",
    ]
    for group, group_rows in by_group.items():
        noises = sorted({r["noise"] for r in group_rows})
        second = group_rows[0]["second_name"]
        header = " | ".join(f"CD {n:.1%} | {second} {n:.1%}" for n in noises)
        lines += [
            "",
            f"## {group}",
            "",
            "k: the fixed k, or the most frequent choice of the oracle search; time: mean seconds per cloud.",
            "",
            f"| method | {header} | k | time (s) |",
            "|---|" + "---:|" * (2 * len(noises) + 2),
        ]
        for method in dict.fromkeys(names[DEFAULTS] + names[ORACLE]):
            lines.append(group_line(method, [r for r in group_rows if r["method"] == method], noises))
    return "\n".join(lines) + "\n"


def group_line(method: str, mrows: list, noises) -> str:
    cells = []
    for n in noises:
        nrows = [r for r in mrows if r["noise"] == n]
        cells += [f"{np.mean([r['chamfer'] for r in nrows]):.2f}", f"{np.mean([r['second'] for r in nrows]):.2f}"]
    ks = [r["k"] for r in mrows if r["k"] is not None]
    k = max(set(ks), key=ks.count) if ks else ("auto" if "auto" in method and "searched" not in method else "-")
    seconds = np.mean([r["seconds"] for r in mrows if r["seconds"] is not None]) if mrows else 0
    label = method.strip() if not method.startswith("  ") else "&nbsp;&nbsp;" + method.strip()
    return f"| {label} | " + " | ".join(cells) + f" | {k} | {seconds:.2f} |"


PRESET, PAPER, JET_ORACLE = (
    "rpca_torch, preset('auto')",
    "rpca_torch, paper defaults (k = 16)",
    "CGAL jet_smooth_point_set",
)
PRESET_ORACLE = "preset('auto'), k searched"
SHARP, SHARP_ORACLE = "rpca_torch, preset('sharp')", "preset('sharp'), k searched"
# benchmarks/train.py fits the learned strengths to other samples of these (in-sample shapes).
TRAINING_MESHES = ("stanford-bunny.obj", "cow.obj", "spot.obj")
# preset('learned'): RPCANet, trained by benchmarks/train_net.py on other samples of bunny and cow and
# validated on spot; every other case of this benchmark is a shape it never saw.
LEARNED = "rpca_torch, preset('learned')"
# spread: preset('auto') with its output's spacing evened out (rpca_torch.stages.spread_step; docs/beyond_the_paper.md).
SPREAD_ROUNDS = 6
SPREAD = f"rpca_torch, preset('auto', spread={SPREAD_ROUNDS})"


def targets(rows) -> list:
    """Issue 11's targets, measured on the mesh cases (P2M) and every cloud (the 5 % rule)."""
    value = {(r["group"], r["shape"], r["noise"], r["method"]): r for r in rows}
    cases = sorted({k[:3] for k in value})
    mesh = [c for c in cases if c[0].startswith("meshes") and (*c, JET_ORACLE) in value and (*c, PRESET) in value]
    lines = []
    if mesh:
        wins = [value[(*c, PRESET)]["second"] <= value[(*c, JET_ORACLE)]["second"] for c in mesh]
        unseen = [w for c, w in zip(mesh, wins, strict=True) if c[1] not in TRAINING_MESHES]
        ratio = [
            value[(*c, PRESET)]["second"] / value[(*c, PRESET_ORACLE)]["second"]
            for c in mesh
            if (*c, PRESET_ORACLE) in value
        ]
        lines += [
            f"- preset('auto'), no k given, at or below CGAL jet's oracle-k P2M: {sum(wins)} of {len(mesh)} mesh cases "
            f"(target: 2/3, {-(-2 * len(mesh) // 3)}); on the meshes other than the training meshes of "
            f"benchmarks/train.py ({', '.join(TRAINING_MESHES)}): "
            f"{sum(unseen)} of {len(unseen)}.",
            "- preset('auto') over our own oracle-k preset, P2M, mean ratio over the mesh cases: "
            f"{np.mean(ratio):.3f} (target <= 1.10).",
        ]
    every = [c for c in cases if (*c, PRESET) in value and (*c, PAPER) in value]
    worse = sorted(((value[(*c, PRESET)]["second"] / value[(*c, PAPER)]["second"], c) for c in every), reverse=True)
    over = [f"{c[1]} ({c[0].split(',')[0]}, {c[2]:.1%}) {w:.2f}" for w, c in worse if w > 1.05]
    lines.append(
        f"- preset('auto') over the paper's defaults, worst cloud: {worse[0][0]:.2f}; clouds more than 5 % worse: "
        f"{len(over)} of {len(every)}" + (f" ({'; '.join(over)})" if over else "") + "."
    )
    cost = [value[(*c, PRESET)]["seconds"] / max(value[(*c, PAPER)]["seconds"], 1e-9) for c in every]
    lines.append(
        f"- Time, preset('auto') over the paper's defaults per cloud: median {np.median(cost):.1f}x, largest "
        f"{max(cost):.1f}x (target <= 2x)."
    )
    return (
        lines
        + spread_against_auto(value, cases)
        + sharp_against_auto(value, cases)
        + learned_against_auto(value, cases)
    )


def _with_auto(value, cases, method) -> list:
    """The cases that have a row of ``method`` and one of preset('auto')."""
    return [c for c in cases if (*c, method) in value and (*c, PRESET) in value]


def _over_auto(value, subset, method, metric: str = "second") -> np.ndarray:
    """Per case of ``subset``, ``method``'s ``metric`` over preset('auto')'s."""
    return np.array([value[(*c, method)][metric] / value[(*c, PRESET)][metric] for c in subset])


def spread_against_auto(value, cases) -> list:
    """What ``spread`` does to preset('auto'): per cloud, the second metric and the Chamfer distance."""
    both = _with_auto(value, cases, SPREAD)
    if not both:
        return []
    lines = []
    for label, chosen in (
        ("P2M, meshes", [c for c in both if c[0].startswith("meshes")]),
        ("P2S, clouds", [c for c in both if not c[0].startswith("meshes")]),
    ):
        ratio, chamfer = _over_auto(value, chosen, SPREAD), _over_auto(value, chosen, SPREAD, "chamfer")
        worst = sorted(zip(ratio, chosen, strict=True), reverse=True)[:2]
        lines.append(
            f"- {SPREAD.split(', ', 1)[1]} over preset('auto'), {label}: geometric mean "
            f"{np.exp(np.log(ratio).mean()):.3f}, "
            f"better on {int((ratio < 1).sum())} of {len(chosen)}, more than 5 % worse on {int((ratio > 1.05).sum())} "
            "(worst: " + "; ".join(f"{c[1]} {c[2]:.1%} {r:.2f}" for r, c in worst) + "); Chamfer: geometric mean "
            f"{np.exp(np.log(chamfer).mean()):.3f}."
        )
    return lines


def learned_against_auto(value, cases) -> list:
    """Issue 16's targets: preset('learned') against preset('auto'), on every cloud and on the unseen ones."""
    both = _with_auto(value, cases, LEARNED)
    if not both:
        return []
    lines = []
    for label, subset in (
        ("every cloud", both),
        ("shapes RPCANet never saw", [c for c in both if c[1] not in TRAINING_MESHES]),
    ):
        ratio = _over_auto(value, subset, LEARNED)
        worst = sorted(zip(ratio, subset, strict=True), reverse=True)[:3]
        lines.append(
            f"- preset('learned') over preset('auto') (P2M on meshes, P2S on clouds), {label}: geometric mean "
            f"{np.exp(np.log(ratio).mean()):.2f}, below on {int((ratio < 1).sum())} of {len(subset)} "
            f"({(ratio < 1).mean():.0%}; target 80 %), more than 10 % worse on {int((ratio > 1.1).sum())} "
            "(target 0); worst: "
            + "; ".join(f"{c[1]} ({c[0].split(',')[0]}, {c[2]:.1%}) {r:.2f}" for r, c in worst)
            + "."
        )
    cost = [value[(*c, LEARNED)]["seconds"] / max(value[(*c, PRESET)]["seconds"], 1e-9) for c in both]
    lines.append(
        f"- Time, preset('learned') over preset('auto') per cloud: median {np.median(cost):.1f}x, largest "
        f"{max(cost):.1f}x (target <= 3x)."
    )
    return lines


def sharp_against_auto(value, cases) -> list:
    """Issue 12's question for smooth shapes: does preset('sharp') cost anything against preset('auto')?"""
    both = _with_auto(value, cases, SHARP)
    if not both:
        return []
    ratio = _over_auto(value, both, SHARP)
    worst = sorted(zip(ratio, both, strict=True), reverse=True)[:3]
    cost = [value[(*c, SHARP)]["seconds"] / max(value[(*c, PRESET)]["seconds"], 1e-9) for c in both]
    mesh = [c for c in both if c[0].startswith("meshes") and (*c, JET_ORACLE) in value]
    wins = [c for c in mesh if value[(*c, SHARP)]["second"] <= value[(*c, JET_ORACLE)]["second"]]
    unseen = [c for c in mesh if c[1] not in TRAINING_MESHES]
    return [
        f"- preset('sharp'), no k given, at or below CGAL jet's oracle-k P2M: {len(wins)} of {len(mesh)} mesh cases; "
        "on the "
        f"meshes other than the training meshes: {len([c for c in wins if c in unseen])} of {len(unseen)}.",
        "- preset('sharp') over preset('auto') (P2M on meshes, P2S on clouds), per cloud: geometric mean "
        f"{np.exp(np.log(ratio).mean()):.2f}, "
        f"better on {int((ratio < 1).sum())} of {len(both)}, more than 5 % worse on {int((ratio > 1.05).sum())}; "
        "worst: "
        + "; ".join(f"{c[1]} ({c[0].split(',')[0]}, {c[2]:.1%}) {r:.2f}" for r, c in worst)
        + f". Time: median {np.median(cost):.1f}x preset('auto')'s.",
    ]


# P2M x 1e4 from the P2P-Bridge paper's table (Vogel et al., ECCV 2024), PU-Net's 20 test meshes:
# 10K points at 1, 2, 3 %, then 50K points at 1, 2, 3 %.
PUBLISHED_P2M = {
    "ScoreDenoise (Luo & Hu 2021)": (0.46, 1.07, 1.94, 0.15, 0.57, 1.04),
    "IterativePFN (de Silva Edirimuni et al. 2023)": (0.37, 0.90, 2.50, 0.12, 0.43, 1.65),
    "P2P-Bridge (Vogel et al. 2024)": (0.39, 0.81, 1.42, 0.09, 0.32, 0.84),
    "GLR (Zeng et al. 2019)": (1.05, 1.31, 2.11, 0.16, 0.83, 2.71),
    "bilateral (as published there)": (1.34, 2.02, 3.56, 0.23, 1.39, 4.73),
}
SCORE_DENOISE_MESHES = ("Icosahedron.off", "fandisk.obj")  # in PU-Net's test set too


def score_denoise(rows, mesh_groups, names) -> list:
    """P2M on the Score-Denoise protocol beside the published numbers (a different set of 20 meshes)."""
    columns = [(g, n) for g in mesh_groups for n in sorted({r["noise"] for r in rows if r["group"] == g})]
    head = " | ".join(f"{g.split(',')[1].split()[0]} {n:.0%}" for g, n in columns)
    lines = [
        "## The Score-Denoise protocol (P2M x 1e4)",
        "",
        "Poisson-disk samples of 10K and 50K points, unit sphere, Gaussian noise of 1, 2, 3 % of the radius, "
        "P2M as PyTorch3D's point_mesh_face_distance. The published rows are PU-Net's 20 test meshes, not ours: "
        f"ours are {', '.join(SCORE_DENOISE_MESHES)} (both in that test set) and, below them, all 5 meshes here. "
        "The learned methods were trained on PU-Net's training meshes; nothing of ours was trained or tuned on "
        "Icosahedron or fandisk alone: RPCANet, preset('learned'), was trained on bunny and cow and validated on "
        "spot; k='auto''s tolerance was calibrated on synthetic shapes, and the one constant of its noise estimate "
        "picked after looking at data, the 4-sigma radius, on sigma^/sigma over all of this benchmark's clouds "
        "(docs/auto_k.md).",
        "",
        f"| method | meshes | {head} |",
        "|---|---|" + "---:|" * len(columns),
    ]
    chosen = [
        PRESET,
        SPREAD,
        SHARP,
        LEARNED,
        PAPER,
        f"CGAL jet_smooth_point_set (k = {CGAL_JET_K})",
        PRESET_ORACLE,
        SHARP_ORACLE,
        JET_ORACLE,
    ]
    for subset, label in ((SCORE_DENOISE_MESHES, "Icosahedron, fandisk"), (None, "all 5")):
        for method in chosen:
            values = [
                [
                    r["second"]
                    for r in rows
                    if r["group"] == g
                    and r["noise"] == n
                    and r["method"] == method
                    and (subset is None or r["shape"] in subset)
                ]
                for g, n in columns
            ]
            if all(values):
                lines.append(f"| {method} | {label} | " + " | ".join(f"{np.mean(v):.2f}" for v in values) + " |")
    if len(columns) == len(next(iter(PUBLISHED_P2M.values()))):
        for method, values in PUBLISHED_P2M.items():
            lines.append(f"| {method} | PU-Net's 20 | " + " | ".join(f"{v:.2f}" for v in values) + " |")
    return lines


def summary(by_group, method_names) -> list:
    """One row per method, one column per group and noise level: the second metric."""
    columns = [(group, n) for group, group_rows in by_group.items() for n in sorted({r["noise"] for r in group_rows})]
    short = {
        group: group.split(",")[0].replace("meshes", "mesh").replace(" clouds", "")
        + " "
        + group.split(",")[1].split()[0]
        for group in by_group
    }
    lines = [
        "| method | " + " | ".join(f"{short[g]} {n:.1%}" for g, n in columns) + " |",
        "|---|" + "---:|" * len(columns),
    ]
    for method in method_names:
        values = [
            np.mean([r["second"] for r in by_group[g] if r["method"] == method and r["noise"] == n]) for g, n in columns
        ]
        lines.append(f"| {method.strip()} | " + " | ".join(f"{v:.2f}" for v in values) + " |")
    return lines


# The plots' panels: (title, group) and their series, at most 6 a panel.
PLOT_GROUPS = (
    ("meshes, 10K points", "meshes, 10K Poisson-disk"),
    ("meshes, 50K points", "meshes, 50K Poisson-disk"),
    ("PU-Net clouds, 5K points", "PU-Net clouds, 5K"),
)
PEER_SERIES = (
    "noisy input",
    "rpca_torch, paper defaults (k = 16)",
    "rpca_torch, preset('auto')",
    SHARP,
    f"CGAL jet_smooth_point_set (k = {CGAL_JET_K})",
    f"CGAL bilateral_smooth_point_set (k = {CGAL_BILATERAL_K})",
)
STAGE_SERIES = (
    "rpca_torch (paper defaults)",
    "  weighting='uniform'",
    "  shift=False",
    "  shrink=False",
    "  bias_correction=False",
    "plain PCA projection",
)


def plot(rows, setting: str, series, title: str, path: Path, relative_to: str | None = None) -> None:
    """Error against noise level, one panel per group of PLOT_GROUPS, one line per method of
    ``series`` (its rows of ``setting``), styled by _common.method_style; with ``relative_to``,
    each line divided by that method's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FormatStrFormatter, LogLocator

    fig, axes = plt.subplots(1, len(PLOT_GROUPS), figsize=(4.4 * len(PLOT_GROUPS), 4.6), layout="constrained")
    for ax, (panel, group) in zip(axes, PLOT_GROUPS, strict=True):
        mine = [r for r in rows if r["group"] == group and r["setting"] == setting]
        noises = sorted({r["noise"] for r in mine})

        def mean(method, mine=mine, noises=noises):
            return np.array(
                [
                    np.mean([r["second"] for r in mine if r["method"] == method and r["noise"] == n] or [np.nan])
                    for n in noises
                ]
            )

        base = mean(relative_to) if relative_to else 1.0
        for method in series:
            ax.plot([100 * n for n in noises], mean(method) / base, label=method.strip(), **method_style(method))
        if not relative_to:  # absolute errors span decades; ratios stay near 1
            ax.set_yscale("log")
            ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
            ax.yaxis.set_minor_formatter(FormatStrFormatter(""))
        ax.set_xticks([100 * n for n in noises])
        ax.set_xlabel("noise sigma (% of the unit-sphere radius)")
        metric = f"{mine[0]['second_name'] if mine else ''} x 1e4"
        ax.set_ylabel(f"{metric} / that of {relative_to.strip()}" if relative_to else f"{metric} (mean over shapes)")
        ax.set_title(panel, fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(series), fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=11)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plots(rows, output: Path) -> None:
    """The page's two pictures: does ours beat the peers (what a user gets), and what each stage
    of the paper does (the ablations, each at its oracle k, against all stages on)."""
    plot(
        rows,
        DEFAULTS,
        PEER_SERIES,
        "What a user gets: no parameter chosen against the truth (lower is better)",
        output.with_suffix(".png"),
    )
    plot(
        rows,
        ORACLE,
        STAGE_SERIES,
        "What each stage does: error with one switched off, over the paper's (above 1: the stage helps)",
        output.with_name(output.stem + "_stages.png"),
        relative_to=STAGE_SERIES[0],
    )


if __name__ == "__main__":
    main()
