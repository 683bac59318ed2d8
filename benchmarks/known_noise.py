"""preset('auto') given the noise sigma, against the same preset estimating it, on PU-Net's clouds.

    python benchmarks/known_noise.py

The quality benchmark's PU-Net clouds (../shared/data/punet_mc5k: 10 clean 5000-point clouds in
the unit sphere, Gaussian noise of 1, 2, 3 % of the radius, the first draw of benchmarks/quality.py)
and its score (P2S: mean squared distance to the clean point's tangent plane, x 1e4). Per cloud:
the paper's defaults, preset('auto') as a user gets it (sigma estimated: rpca_torch.selection.sided_noise_sigma
on these whole clouds; both it and noise_sigma are printed over the true sigma),
and the same preset with ``noise`` given as the true sigma and as 0.8 and 1.25 times it (a sensor's
figure is rarely exact); then preset('learned') (RPCANet, whose size choice takes the same option)
estimating sigma and given it. About 14 minutes on 2 cores.
"""

from __future__ import annotations

import numpy as np
import torch
from quality import DATA, tangent_plane_distance, unit_frame

from rpca_torch import RPCADenoiser, rpca_denoise
from rpca_torch.selection import noise_sigma, sided_noise_sigma

NOISES = (0.01, 0.02, 0.03)
GIVEN = (1.0, 0.8, 1.25)  # the noise given, in true sigmas


def main() -> None:
    columns = ["estimated"] + [f"given {g:g} sigma" for g in GIVEN] + ["learned, estimated", "learned, given sigma"]
    print("cloud            noise_sigma  sided   paper " + " ".join(f"{c:>16}" for c in columns))
    ratios = {c: [] for c in columns}
    for path in sorted((DATA / "punet_mc5k").glob("*.xyz")):
        table = np.loadtxt(path)
        centre, scale = unit_frame(table[:, :3])
        clean, normals = (table[:, :3] - centre) / scale, table[:, 3:]
        normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
        for sigma in NOISES:
            noisy = torch.from_numpy(clean + sigma * np.random.default_rng(1).standard_normal(clean.shape)).float()
            score = lambda points, c=clean, n=normals: 1e4 * tangent_plane_distance(c, n, points.double().numpy())  # noqa: E731
            paper = score(rpca_denoise(noisy, 16).points)
            noise = [None] + [g * sigma for g in GIVEN]
            errors = [score(RPCADenoiser.preset("auto", noise=n)(noisy)) for n in noise]
            with torch.no_grad():
                errors += [score(RPCADenoiser.preset("learned", noise=n)(noisy)) for n in (None, sigma)]
            for column, error in zip(columns, errors, strict=True):
                ratios[column].append(error / paper)
            print(
                f"{path.stem} {sigma:.0%}".ljust(16)
                + f"{float(noise_sigma(noisy)) / sigma:12.2f} {float(sided_noise_sigma(noisy)) / sigma:6.2f}"
                + f" {paper:7.3f} "
                + " ".join(f"{e:9.3f} ({e / paper:4.2f})" for e in errors),
                flush=True,
            )
    for column, values in ratios.items():
        values = np.array(values)
        print(
            f"{column}: over the paper's defaults, geometric mean {np.exp(np.log(values).mean()):.3f}, "
            f"worst {values.max():.2f}, more than 5 % worse on {int((values > 1.05).sum())} of {len(values)}"
        )


if __name__ == "__main__":
    main()
