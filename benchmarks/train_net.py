"""Train RPCANet (rpca_torch.net) and write the weights the package ships.

    python benchmarks/train_net.py [--minutes 25] [--output rpca_torch/weights/rpcanet.pt]

Data (../shared/data/meshes only, each normalised to the unit sphere): training meshes
stanford-bunny and cow, validation mesh spot (held back: never trained on). Of each, Poisson-disk
samples of 10K and 50K points (seeds 11 and 12; the quality benchmark samples seed 0) and a dense
reference of 400K area-uniform samples with their face normals. fandisk and Icosahedron (the
Score-Denoise protocol's meshes) and the PU-Net and Pointfilter clouds are not used.

Each step: 3 crops of 3072 points (the nearest to a random sample point of a random training
sample), isotropic Gaussian noise with sigma drawn uniformly in 0.5-3 % of the radius, the net's
passes on the padded batch, and the loss: the mean squared distance of each crop's inner 768 output
points to the tangent plane of their nearest reference point (a point-to-surface distance: the
reference is 8-40x denser than the clouds), divided by the crop's sigma^2 so every noise level
counts alike. No rotations are drawn: the net's inputs are rotation invariant (tested). Adam,
lr 3e-3 with cosine decay over the time budget, gradients clipped at norm 1. Every 100 steps the
net denoises whole validation clouds (spot, 10K and 50K points, sigma 1 % and 3 %, fixed draws);
the weights of the lowest mean relative validation error are kept.

Writes the weights (state_dict and config, a few tens of KB) and, beside them, a .json with the
command, the data, the time and the validation history.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _common import DATA, ROOT
from scipy.spatial import cKDTree

from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.net import RPCANet

TRAIN_MESHES = ("stanford-bunny.obj", "cow.obj")
VALIDATION_MESH = "spot.obj"
SIZES = (10_000, 50_000)
SAMPLE_SEEDS = (11, 12)
REFERENCE_POINTS = 400_000
NOISE_RANGE = (0.005, 0.03)
VALIDATION_NOISES = (0.01, 0.03)
CROPS, CROP_POINTS, CORE_POINTS = 3, 3072, 768
LEARNING_RATE = 3e-3
VALIDATE_EVERY = 100


class Surface:
    """One mesh: its clean samples (each (N, 3) float32) and a plane-distance reference."""

    def __init__(self, name: str, seeds) -> None:
        mesh = normalise_mesh(load_mesh(DATA / "meshes" / name))
        self.name = name
        self.samples = [sample_mesh(mesh, n, "poisson", seed)[0].float() for n in SIZES for seed in seeds]
        reference, normals = sample_mesh(mesh, REFERENCE_POINTS, "uniform", seed=7)
        self.reference, self.normals = reference.float(), normals.float()
        self.tree = cKDTree(reference.numpy())
        self.sample_trees = [cKDTree(s.numpy()) for s in self.samples]

    def distance(self, points: torch.Tensor) -> torch.Tensor:
        """Squared distance (..., ) of points (..., 3) to the tangent plane of their nearest reference point."""
        _, nearest = self.tree.query(points.detach().reshape(-1, 3).numpy(), workers=-1)
        nearest = torch.as_tensor(nearest).view(points.shape[:-1])
        return ((points - self.reference[nearest]) * self.normals[nearest]).sum(-1).square()


def training_batch(surfaces, rng: np.random.Generator):
    """Noisy crops (CROPS, CROP_POINTS, 3), their surfaces and their sigmas (CROPS,)."""
    crops, owners, sigmas = [], [], []
    for _ in range(CROPS):
        surface = surfaces[rng.integers(len(surfaces))]
        which = rng.integers(len(surface.samples))
        sample = surface.samples[which]
        _, index = surface.sample_trees[which].query(sample[rng.integers(len(sample))].numpy(), k=CROP_POINTS)
        sigma = rng.uniform(*NOISE_RANGE)
        noise = torch.as_tensor(rng.standard_normal((CROP_POINTS, 3)), dtype=torch.float32)
        crops.append(sample[index] + sigma * noise)  # rows sorted by distance to the crop's centre
        owners.append(surface)
        sigmas.append(sigma)
    return torch.stack(crops), owners, torch.tensor(sigmas)


def validation_clouds(surface: Surface):
    """(sample, sigma, noisy) for the validation mesh's first sample of each size, fixed draws."""
    out = []
    for n in SIZES:
        sample = next(s for s in surface.samples if len(s) == n)
        for sigma in VALIDATION_NOISES:
            noise = torch.as_tensor(np.random.default_rng(n + int(sigma * 1e4)).standard_normal((n, 3)))
            out.append((f"{n // 1000}K {sigma:.0%}", sigma, sample + sigma * noise.float()))
    return out


def validate(net: RPCANet, surface: Surface, clouds) -> dict:
    """Mean squared plane distance x 1e4 of each validation cloud's output, and their mean over sigma^2."""
    net.eval()
    with torch.no_grad():
        errors = {name: float(surface.distance(net(noisy)).mean()) for name, _, noisy in clouds}
    net.train()
    relative = float(np.mean([errors[name] / sigma**2 for name, sigma, _ in clouds]))
    return {"relative": relative, **{name: value * 1e4 for name, value in errors.items()}}


def train(minutes: float, seed: int):
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    started = time.perf_counter()
    surfaces = [Surface(name, SAMPLE_SEEDS) for name in TRAIN_MESHES]
    held_back = Surface(VALIDATION_MESH, SAMPLE_SEEDS[:1])
    clouds = validation_clouds(held_back)
    prepared = time.perf_counter() - started
    net = RPCANet()
    optimiser = torch.optim.Adam(net.parameters(), lr=LEARNING_RATE)
    budget = minutes * 60
    history = [{"step": 0, "seconds": 0.0, **validate(net, held_back, clouds)}]
    best = (history[0]["relative"], {k: v.clone() for k, v in net.state_dict().items()}, 0)
    print(history[-1], flush=True)
    step, start = 0, time.perf_counter()
    while time.perf_counter() - start < budget:
        progress = (time.perf_counter() - start) / budget
        for group in optimiser.param_groups:
            group["lr"] = LEARNING_RATE * 0.5 * (1 + math.cos(math.pi * progress))
        noisy, owners, sigmas = training_batch(surfaces, rng)
        out = net(noisy)
        losses = [s.distance(o[:CORE_POINTS]).mean() / sg**2 for s, o, sg in zip(owners, out, sigmas, strict=True)]
        loss = torch.stack(losses).mean()
        optimiser.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        optimiser.step()
        step += 1
        if step % VALIDATE_EVERY == 0:
            history.append(
                {
                    "step": step,
                    "seconds": time.perf_counter() - start,
                    "loss": float(loss.detach()),
                    **validate(net, held_back, clouds),
                }
            )
            print(history[-1], flush=True)
            if history[-1]["relative"] < best[0]:
                best = (history[-1]["relative"], {k: v.clone() for k, v in net.state_dict().items()}, step)
    trained = time.perf_counter() - start
    return net, best, history, prepared, trained, step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=25.0, help="training time budget (default 25)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=ROOT / "rpca_torch" / "weights" / "rpcanet.pt")
    args = parser.parse_args()
    net, (relative, state, best_step), history, prepared, trained, steps = train(args.minutes, args.seed)
    config = {"k": net.k, "iterations": net.iterations, "hidden": net.hidden, "max_dilation": net.max_dilation}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": config, "state_dict": state}, args.output)
    record = {
        "command": "python benchmarks/train_net.py " + " ".join(sys.argv[1:]),
        "training meshes": list(TRAIN_MESHES),
        "validation mesh": VALIDATION_MESH,
        "sizes": list(SIZES),
        "noise range": list(NOISE_RANGE),
        "parameters": sum(p.numel() for p in net.parameters()),
        "config": config,
        "data preparation seconds": round(prepared, 1),
        "training seconds": round(trained, 1),
        "steps": steps,
        "kept step": best_step,
        "kept validation relative error": relative,
        "machine": f"{platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}",
        "history": history,
    }
    args.output.with_suffix(".json").write_text(json.dumps(record, indent=1))
    print(json.dumps({k: v for k, v in record.items() if k != "history"}, indent=1))


if __name__ == "__main__":
    main()
