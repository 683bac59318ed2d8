"""Why k="auto" flattens thin sheets: its noise estimate, against the true noise, on synthetic shapes.

    python benchmarks/thin_sheets.py

The thin shapes of benchmarks/calibrate_tolerance.py (a thin-walled tube, a plate, a thinner
plate; 5K and 10K Poisson-disk points, unit sphere, Gaussian noise of 1, 2, 3 % of the radius).
Per cloud: over the true sigma, sigma^ of rpca_torch.selection.noise_sigma and of sided_noise_sigma
(the one preset('auto') uses on clouds it measures whole), and the two-way P2M (x 1e4) of
preset('auto') as it is and given the true sigma (its ``noise`` option), beside the paper's defaults.
About 3 minutes on 2 cores.
"""

from __future__ import annotations

import torch
from calibrate_tolerance import NOISES, THIN, p2m, shapes

from rpca_torch import rpca_denoise
from rpca_torch.data.mesh import sample_mesh
from rpca_torch.module import PRESETS
from rpca_torch.selection import noise_sigma, sided_noise_sigma


def auto_given(noisy: torch.Tensor, sigma: float | None) -> torch.Tensor:
    """preset('auto')'s output (N, 3), its choice made with the noise estimate, or with sigma given."""
    return rpca_denoise(noisy, **PRESETS["auto"], noise=sigma).points


def main() -> None:
    torch.manual_seed(0)  # the clouds of benchmarks/calibrate_tolerance.py, drawn in its order
    worse = {"estimated": 0, "true": 0}
    print("cloud               sigma^/sigma  sided   paper   auto (sigma^)   auto (true sigma)")
    for name, (mesh, sizes) in shapes().items():
        for n in sizes:
            clean = sample_mesh(mesh, n, seed=1)[0].float()
            for sigma in NOISES:
                noisy = clean + sigma * torch.randn(clean.shape)
                if name not in THIN:
                    continue
                paper = p2m(rpca_denoise(noisy, 16).points, mesh)
                estimated, true = p2m(auto_given(noisy, None), mesh), p2m(auto_given(noisy, sigma), mesh)
                worse["estimated"] += estimated > 1.05 * paper
                worse["true"] += true > 1.05 * paper
                print(
                    f"{name} {n // 1000}K {sigma:.0%}".ljust(20)
                    + f"{float(noise_sigma(noisy)) / sigma:12.2f} {float(sided_noise_sigma(noisy)) / sigma:6.2f}"
                    + f" {paper:7.3f} {estimated:15.3f} {true:19.3f}",
                    flush=True,
                )
    print(f"more than 5 % worse than the paper: {worse['estimated']} with sigma^, {worse['true']} given sigma")


if __name__ == "__main__":
    main()
