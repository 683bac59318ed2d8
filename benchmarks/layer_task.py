"""The denoiser as a layer: normals of noisy scans, with and without it, trained end to end; 3 seeds.

    python benchmarks/layer_task.py [--steps 40] [--output docs/layer_task.md]

Task: per-point unit normals of noisy clouds, scored by the mean angle (degrees, sign-free) to the
true normal of each point's clean position (its mesh face). The normals are the plain PCA normals
of 16 neighbours (rpca_torch.estimate_normals, robust=False), computed on the output of a layer:

- (a) none: the noisy points;
- (b) the paper's filter, frozen (k = 16);
- (c) RPCADenoiser(k=16, learnable=True, iterations=2), its strengths trained end to end through the
  PCA normals on the angle loss (1 - |cos|);
- (d) RPCANet with the shipped weights, frozen;
- (e) the same RPCANet fine-tuned end to end on the angle loss (all its parameters).

Data (../shared/data/meshes, unit sphere): training on stanford-bunny and cow, testing on spot,
fandisk and Icosahedron; 10K Poisson-disk points (training seeds 21.., testing seed 31), noise sigma
drawn in 1-3 % of the radius for training and 1 / 2 / 3 % for testing, each cloud randomly rotated.
Each seed (0, 1, 2) draws its own training sequence and test noise; Adam, lr 0.02 for (c) and 1e-3
for (e), ``--steps`` steps of one cloud each. The table reports the mean and the spread (min-max) over
the seeds of the mean test error.
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import numpy as np
import torch
from _common import DATA, ROOT

from rpca_torch import RPCADenoiser, RPCANet, estimate_normals, rpca_denoise
from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.net import NET_K

TRAIN, TEST = ("stanford-bunny.obj", "cow.obj"), ("spot.obj", "fandisk.obj", "Icosahedron.off")
POINTS, K = 10_000, 16
TEST_NOISES = (0.01, 0.02, 0.03)
SEEDS = (0, 1, 2)


def clouds(names, seed: int):
    """(clean points, true normals), each (N, 3) float32, of each mesh."""
    out = []
    for name in names:
        mesh = normalise_mesh(load_mesh(DATA / "meshes" / name))
        points, normals = sample_mesh(mesh, POINTS, method="poisson", seed=seed)
        out.append((points.float(), normals.float()))
    return out


def rotated(points, normals, generator):
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=generator))
    q = q * torch.sign(torch.diagonal(r))
    return points @ q.T, normals @ q.T


def angle_loss(layer_out: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    normals = estimate_normals(layer_out, K, robust=False)
    return (1 - (normals * truth).sum(-1).abs()).mean()


def angle_degrees(layer_out: torch.Tensor, truth: torch.Tensor) -> float:
    normals = estimate_normals(layer_out, K, robust=False)
    return float(torch.rad2deg(torch.arccos((normals * truth).sum(-1).abs().clamp(max=1))).mean())


def fit(layer: torch.nn.Module, lr: float, train, steps: int, seed: int) -> torch.nn.Module:
    generator = torch.Generator().manual_seed(100 + seed)
    optimiser = torch.optim.Adam(layer.parameters(), lr=lr)
    layer.train()
    for step in range(steps):
        points, normals = rotated(*train[step % len(train)], generator)
        sigma = 0.01 + 0.02 * float(torch.rand((), generator=generator))
        noisy = points + sigma * torch.randn(points.shape, generator=generator)
        loss = angle_loss(layer(noisy), normals)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return layer.eval()


def layers(train, steps: int, seed: int) -> dict:
    torch.manual_seed(seed)
    pretrained = RPCANet.pretrained(k=NET_K)  # a layer in a training loop: the trained size, no choice per step
    return {
        "(a) no denoiser": lambda x: x,
        "(b) paper filter, frozen": lambda x: rpca_denoise(x, K).points,
        "(c) RPCADenoiser(learnable=True), trained end to end": fit(
            RPCADenoiser(k=K, learnable=True, iterations=2), 0.02, train, steps, seed
        ),
        "(d) RPCANet, shipped weights, frozen": pretrained,
        "(e) RPCANet, fine-tuned end to end": fit(copy.deepcopy(pretrained), 1e-3, train, steps, seed),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "layer_task.md")
    args = parser.parse_args()
    start = time.perf_counter()
    train = clouds(TRAIN, seed=21)
    test = clouds(TEST, seed=31)
    results: dict[str, list[float]] = {}
    for seed in SEEDS:
        generator = torch.Generator().manual_seed(1000 + seed)
        cases = []
        for points, normals in test:
            for sigma in TEST_NOISES:
                p, n = rotated(points, normals, generator)
                cases.append((p + sigma * torch.randn(p.shape, generator=generator), n))
        for name, layer in layers(train, args.steps, seed).items():
            with torch.no_grad():
                results.setdefault(name, []).append(np.mean([angle_degrees(layer(x), n) for x, n in cases]))
        print(
            seed, {k: round(v[-1], 2) for k, v in results.items()}, f"{time.perf_counter() - start:.0f} s", flush=True
        )
    lines = [
        f"# The denoiser as a layer: normal estimation (`python benchmarks/layer_task.py --steps {args.steps}`, "
        f"{(time.perf_counter() - start) / 60:.0f} min)",
        "",
        "Mean angle error (degrees) of plain PCA normals (k = 16) on the layer's output, over "
        f"{', '.join(t.split('.')[0] for t in TEST)} at 1 / 2 / 3 % noise (10K points, random rotations), trained on "
        f"{', '.join(t.split('.')[0] for t in TRAIN)}; mean over seeds {', '.join(map(str, SEEDS))} and the spread "
        "(min-max). The docstring of benchmarks/layer_task.py gives the protocol.",
        "",
        "| layer | mean angle error (deg) | spread over 3 seeds |",
        "|---|---:|---:|",
    ]
    for name, values in results.items():
        lines.append(f"| {name} | {np.mean(values):.2f} | {min(values):.2f}-{max(values):.2f} |")
    args.output.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
