"""torch.compile with the filter as a layer: graph breaks, and compiled against eager time.

    python benchmarks/compile.py [--repeats 5]

A model with the filter in front of a small PointNet (per-point MLP 3-64-128, max-pool, 128-1),
trained on batches of 8 noisy unit spheres of 2048 points: forward, loss and backward per step,
eager against ``torch.compile(model)`` (default mode), the same weights and inputs. The filter
is one opaque call for Dynamo (``rpca_denoise`` is ``torch.compiler.disable``d: its validation,
neighbour search and data-dependent decisions run eagerly, with autograd), so the model around it
compiles; ``torch._dynamo.explain`` counts the graphs and breaks.

A study: prints its figures, writes no doc (docs/api.md quotes them).
"""

from __future__ import annotations

import argparse
import itertools
import platform

import torch
from _common import noisy_sphere, timed
from torch import nn

from rpca_torch import RPCADenoiser, module, rpca_denoise


class PointNet(nn.Module):
    """The filter, a per-point MLP, a max-pool and a linear head: (B, N, 3) -> (B, 1)."""

    def __init__(self, denoiser: nn.Module) -> None:
        super().__init__()
        self.denoise = denoiser
        self.points = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, 128), nn.ReLU())
        self.head = nn.Linear(128, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.points(self.denoise(x)).amax(1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.manual_seed(0)
    x = torch.stack([noisy_sphere(2048, seed=s) for s in range(8)])
    print(f"{platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}; batch 8 x 2048 points")
    layers = (("paper (k = 16)", RPCADenoiser()), ("learnable strengths", RPCADenoiser(learnable=True)))
    for (name, denoiser), traced in itertools.product(layers, (False, True)):
        # traced: Dynamo traces into the filter, as it did before the boundary (its undecorated function)
        module.rpca_denoise = rpca_denoise.__wrapped__ if traced else rpca_denoise
        name = f"{name}, {'traced into the filter' if traced else 'the filter opaque'}"
        eager = PointNet(denoiser)
        compiled = torch.compile(eager)
        explained = torch._dynamo.explain(eager)(x)

        def step(model):
            model.zero_grad()
            model(x).square().mean().backward()

        same = torch.allclose(compiled(x), eager(x), rtol=1e-5, atol=1e-6)
        eager_s = timed(lambda m=eager: step(m), args.repeats)
        compiled_s = timed(lambda m=compiled: step(m), args.repeats)
        print(
            f"{name}: {explained.graph_count} graph(s), {explained.graph_break_count} break(s); "
            f"step eager {eager_s * 1e3:.0f} ms, compiled {compiled_s * 1e3:.0f} ms, ratio {compiled_s / eager_s:.2f}; "
            f"outputs equal to 1e-5: {same}"
        )
        torch._dynamo.reset()
    module.rpca_denoise = rpca_denoise


if __name__ == "__main__":
    main()
