"""How k="auto"'s tolerances (AUTO_TOLERANCE, SHARP_TOLERANCE) were chosen: synthetic meshes only.

    python benchmarks/calibrate_tolerance.py [--output docs/auto_tolerance.json]

k="auto" tries sizes and pass counts and scores each by a recorrupted estimate of its error
(rpca_torch.selection). The estimate leans towards smoothing (docs/auto_k.md: it cannot see how
well the output still covers the surface), so among the trials whose estimate is within
tau x (the estimate of leaving the cloud as it is) of the least, the one that smooths least wins:
fewer passes, then the smaller size. This study runs the trials once per cloud, and the filter at
every setting tried, so that every tau is scored on the same trials: for preset('auto') on every
cloud, for preset('sharp') (which chooses its k the same way) on the closed shapes at 10K.

Shapes (trimesh.creation, normalised to the unit sphere; none is a benchmark shape): closed ones
(sphere, box, torus, capsule) at 10K and 50K Poisson-disk points, thin ones (a thin-walled tube, a
thin plate, a thinner plate) at 5K and 10K, Gaussian noise of 1, 2, 3 % of the radius. Error: the
two-way P2M of the quality benchmark (x 1e4). Prints, per tau, the geometric mean and the largest
ratio of the chosen trial's error to the best trial's, and the clouds more than 5 % worse than the
paper's defaults; each preset takes the tau of least geometric mean (docs/auto_k.md).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
import trimesh

from rpca_torch import rpca_denoise
from rpca_torch.auto import _least_within, _pass_counts, _trials
from rpca_torch.data.mesh import Mesh, normalise_mesh, sample_mesh
from rpca_torch.metrics import point_to_mesh_distance
from rpca_torch.module import PRESETS
from rpca_torch.options import DenoisePlan

ROOT = Path(__file__).resolve().parents[1]
TOLERANCES = (0.0, 0.0025, 0.005, 0.01, 0.015, 0.02, 0.03)
NOISES = (0.01, 0.02, 0.03)
PRESETS_STUDIED = ("auto", "sharp")
THIN = ("tube", "plate", "thin plate")


def shapes() -> dict:
    """name -> (Mesh, point counts)."""
    closed, thin = (10_000, 50_000), (5_000, 10_000)
    made = {
        "sphere": (trimesh.creation.icosphere(subdivisions=5), closed),
        "box": (trimesh.creation.box(extents=(1.0, 0.8, 0.6)), closed),
        "torus": (
            trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=96, minor_sections=48),
            closed,
        ),
        "capsule": (trimesh.creation.capsule(height=1.2, radius=0.4, count=(48, 48)), closed),
        "tube": (trimesh.creation.annulus(r_min=0.45, r_max=0.5, height=1.2, sections=128), thin),
        "plate": (trimesh.creation.box(extents=(1.6, 1.0, 0.06)), thin),
        "thin plate": (trimesh.creation.box(extents=(1.6, 1.0, 0.03)), thin),
    }
    return {
        name: (normalise_mesh(Mesh(torch.as_tensor(m.vertices, dtype=torch.float64), torch.as_tensor(m.faces))), sizes)
        for name, (m, sizes) in made.items()
    }


def p2m(points: torch.Tensor, mesh: Mesh) -> float:
    return 1e4 * float(point_to_mesh_distance(points.double(), mesh.vertices, mesh.faces).total)


def cloud_trials(noisy: torch.Tensor, mesh: Mesh, preset: str) -> dict:
    """The trials of the preset on one cloud: their estimates and true errors, and the paper's error."""
    options = {name: value for name, value in PRESETS[preset].items() if name != "k"}
    plan = DenoisePlan.validated(k="auto", **options)
    counts = _pass_counts(plan)
    sigma, tried = _trials(noisy[None], torch.tensor([len(noisy)]), plan, counts)
    trials = [
        {
            "count": count,
            "k": k,
            "estimate": float(error[0]),
            "error": p2m(rpca_denoise(noisy, k, **{**options, "iterations": count}).points, mesh),
        }
        for count, k, error, choosing in tried
        if bool(choosing[0])
    ]
    return {
        "sigma": float(sigma[0]),
        "counts": counts,
        "trials": trials,
        "paper": p2m(rpca_denoise(noisy, 16).points, mesh),
    }


def chosen_error(case: dict, tolerance: float) -> float:
    """The true error of the trial _least_within picks at this tolerance."""
    tried = [(t["count"], t["k"], torch.tensor([t["estimate"]]), torch.tensor([True])) for t in case["trials"]]
    counts = tuple(case["counts"])
    sizes, passes = _least_within(tried, counts, torch.tensor([case["sigma"]]), tolerance, tried[0][1])
    return next(t["error"] for t in case["trials"] if t["k"] == int(sizes[0]) and t["count"] == int(passes[0]))


def summary(cases: list) -> list:
    lines = []
    for preset in PRESETS_STUDIED:
        chosen = [c for c in cases if c["preset"] == preset]
        best = min(TOLERANCES, key=lambda tolerance: geomean(over_best(chosen, tolerance)))  # a tie: the smaller
        lines += [f"preset('{preset}'), least geometric mean at tau {best}:"] + tolerance_lines(chosen)
    return lines


def over_best(cases: list, tolerance: float) -> list:
    """Per cloud, the chosen trial's true error over the best trial's."""
    return [chosen_error(c, tolerance) / min(t["error"] for t in c["trials"]) for c in cases]


def tolerance_lines(cases: list) -> list:
    lines = []
    for tolerance in TOLERANCES:
        ratios = over_best(cases, tolerance)
        over_paper = [c["name"] for c in cases if chosen_error(c, tolerance) > 1.05 * c["paper"]]
        closed = [r for r, c in zip(ratios, cases, strict=True) if not c["thin"]]
        thin = [r for r, c in zip(ratios, cases, strict=True) if c["thin"]] or [math.nan]
        lines.append(
            f"tau {tolerance:<6} over the best trial: geometric mean {geomean(ratios):.3f} "
            f"(closed {geomean(closed):.3f}, thin {geomean(thin):.3f}), largest {max(ratios):.2f}; "
            f"more than 5 % worse than the paper: {len(over_paper)} {over_paper}"
        )
    return lines


def progress(case: dict, sigma: float) -> str:
    best = min(case["trials"], key=lambda t: t["error"])
    return (
        f"{case['preset']} {case['name']}: sigma^ {case['sigma'] / sigma:.2f} sigma, best k {best['k']} "
        f"x{best['count']} {best['error']:.3f}, paper {case['paper']:.3f}, tau 0 {chosen_error(case, 0.0):.3f}"
    )


def geomean(values: list) -> float:
    return math.exp(np.mean(np.log(values)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "auto_tolerance.json")
    parser.add_argument("--reuse", action="store_true", help="score the tolerances on --output's trials")
    args = parser.parse_args()
    if args.reuse:
        cases = json.loads(args.output.read_text())
    else:
        torch.manual_seed(0)
        cases = []
        for name, (mesh, sizes) in shapes().items():
            for n in sizes:
                clean = sample_mesh(mesh, n, seed=1)[0].float()
                for sigma in NOISES:
                    noisy = clean + sigma * torch.randn(clean.shape)
                    for preset in PRESETS_STUDIED:
                        if preset == "sharp" and (n > 10_000 or name in THIN):
                            continue  # the sharp variant: the closed shapes at 10K (its time)
                        case = {"name": f"{name} {n // 1000}K {sigma:.0%}", "preset": preset, "thin": name in THIN}
                        case.update(cloud_trials(noisy, mesh, preset))
                        cases.append(case)
                        args.output.write_text(json.dumps(cases))  # as it goes: the run takes about 20 minutes
                        print(progress(case, sigma), flush=True)
    print("\n".join(summary(cases)))


if __name__ == "__main__":
    main()
