"""Fit the learnable filter's strengths on noisy/clean pairs of some shapes; evaluate on the others.

    python benchmarks/train.py [--steps 150] [--output docs/learned.md]

Training shapes: stanford-bunny, cow, spot (../shared/data/meshes, unit sphere, 10K Poisson-disk
samples), isotropic noise drawn afresh each step with sigma in {1 %, 2 %, 3 %}. Loss: the Chamfer
distance (PyTorch3D's) between the output and a clean 50K sample of the same mesh. Model:
RPCADenoiser(k=16, learnable=True, iterations=3): the weights' exponent, shift, shrink and
bias-correction strengths and three step sizes, starting from the paper's values, Adam (lr 0.02).
Test shapes: fandisk and Icosahedron (never seen in training), point-to-mesh distance x 1e4 at each
noise level, against the paper's defaults, the "auto" preset and CGAL's jet smoothing (k = 16).

Writes a doc: docs/learned.md and docs/learned.json, which quality.py reads (`make docs`).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from rpca_torch import RPCADenoiser
from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.metrics import chamfer_distance, point_to_mesh_distance

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("RPCA_TORCH_DATA", ROOT.parent / "shared" / "data"))
TRAIN, TEST = ("stanford-bunny.obj", "cow.obj", "spot.obj"), ("fandisk.obj", "Icosahedron.off")
NOISES = (0.01, 0.02, 0.03)


def shapes(names, n=10_000):
    out = {}
    for name in names:
        mesh = normalise_mesh(load_mesh(DATA / "meshes" / name))
        points, _ = sample_mesh(mesh, n, method="poisson", seed=0)
        dense, _ = sample_mesh(mesh, 50_000, method="uniform", seed=1)
        out[name] = (mesh, points.float(), dense.float())
    return out


def train(model: RPCADenoiser, data: dict, steps: int, seed: int = 0, log=print):
    g = torch.Generator().manual_seed(seed)
    optimiser = torch.optim.Adam(model.parameters(), lr=0.02)
    names = list(data)
    for step in range(steps):
        name = names[int(torch.randint(len(names), (1,), generator=g))]
        sigma = NOISES[int(torch.randint(len(NOISES), (1,), generator=g))]
        _, clean, dense = data[name]
        noisy = clean + sigma * torch.randn(clean.shape, generator=g)
        loss = chamfer_distance(model(noisy), dense)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if step % 25 == 0 or step == steps - 1:
            log(f"step {step:4d}  {name:<20} sigma {sigma:.2f}  Chamfer x 1e4 {loss.item() * 1e4:.3f}")
    return model


def evaluate(methods: dict, data: dict) -> dict:
    g = torch.Generator().manual_seed(123)
    table = {}
    for name, (mesh, clean, _) in data.items():
        for sigma in NOISES:
            noisy = clean + sigma * torch.randn(clean.shape, generator=g)
            for method, fn in methods.items():
                with torch.no_grad():
                    out = fn(noisy)
                table[(method, name, sigma)] = 1e4 * float(
                    point_to_mesh_distance(out.double(), mesh.vertices, mesh.faces).total
                )
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "learned.md")
    args = parser.parse_args()
    start = time.perf_counter()
    model = train(RPCADenoiser(k=16, learnable=True, iterations=3), shapes(TRAIN), args.steps)
    learned = {n: p.detach().tolist() for n, p in model.named_parameters()}
    print("learned:", learned)
    methods = {
        "noisy input": lambda x: x,
        "paper defaults": RPCADenoiser(k=16),
        "preset auto": RPCADenoiser.preset("auto"),
        "learned (3 iterations)": model,
    }
    try:
        from baselines import cgal_jet_smooth

        methods["CGAL jet_smooth_point_set (k=16)"] = lambda x: torch.as_tensor(
            cgal_jet_smooth(x.double().numpy(), 16)
        ).float()
    except ImportError:
        pass
    table = evaluate(methods, shapes(TEST))
    lines = [
        f"# The learned filter (`python benchmarks/train.py --steps {args.steps}`, "
        f"{(time.perf_counter() - start) / 60:.0f} min)",
        "",
        "Trained on "
        + ", ".join(TRAIN)
        + "; tested on "
        + ", ".join(TEST)
        + " (unseen). Point-to-mesh distance x 1e4, lower is better.",
        "",
        "Learned values (paper: all 1): "
        + ", ".join(
            f"{n} = {json.dumps([round(x, 3) for x in v] if isinstance(v, list) else round(v, 3))}"
            for n, v in learned.items()
        ),
        "",
        "| method | " + " | ".join(f"{n.split('.')[0]} {s:.0%}" for n in TEST for s in NOISES) + " |",
        "|---|" + "---:|" * (len(TEST) * len(NOISES)),
    ]
    for method in methods:
        lines.append(f"| {method} | " + " | ".join(f"{table[(method, n, s)]:.2f}" for n in TEST for s in NOISES) + " |")
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines) + "\n")
    args.output.with_suffix(".json").write_text(json.dumps(learned, indent=1))
    print(args.output.read_text())


if __name__ == "__main__":
    main()
