"""Helpers shared by the tests: optional-dependency policy, data paths, reference implementations.

Under CI (CI=true) everything `make test` installs, torch-cluster included,
and ../shared/data must be present: a test that would be skipped for their
absence fails instead.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from rpca_torch.data import gaussian_noise, plane, sphere

IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def _default_data_dir() -> Path:
    """../shared/data beside this checkout or, for a clone of a local checkout (say in /tmp),
    beside the checkout it was cloned from."""
    repo = Path(__file__).resolve().parents[1]
    candidates = [repo.parent / "shared" / "data"]
    origin = subprocess.run(
        ["git", "-C", str(repo), "config", "--get", "remote.origin.url"], capture_output=True, text=True
    ).stdout.strip()
    if origin and Path(origin).is_dir():
        candidates.append(Path(origin).resolve().parent / "shared" / "data")
    return next((path for path in candidates if path.is_dir()), candidates[0])


# RPCA_TORCH_DATA points elsewhere.
DATA_DIR = Path(os.environ["RPCA_TORCH_DATA"]) if "RPCA_TORCH_DATA" in os.environ else _default_data_dir()


def skip_or_fail(reason: str) -> None:
    if IN_CI:
        pytest.fail(f"{reason}; CI must have it", pytrace=False)
    pytest.skip(reason)


def require_module(name: str) -> None:
    if importlib.util.find_spec(name) is None:
        skip_or_fail(f"optional dependency {name!r} is not installed")


def import_module(name: str, why: str = ""):
    """The module, or a skip (a failure under CI) where it is missing or does not import.

    Open3D's wheel needs the system's libusb: installed but unimportable reads as missing (``why``
    says what to do).
    """
    require_module(name)
    try:
        return importlib.import_module(name)
    except (ImportError, OSError) as error:
        skip_or_fail(f"optional dependency {name!r} does not import ({error}){why}")


def data_path(*parts: str) -> Path:
    path = DATA_DIR.joinpath(*parts)
    if not path.exists():
        skip_or_fail(f"shared test data {path} is missing")
    return path


def unit_sphere(n: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """(n, 3) points uniform on the unit sphere (rpca_torch.data.sphere)."""
    return sphere(n, generator=generator, dtype=dtype).points


def noisy_sphere(n: int, generator: torch.Generator, sigma: float = 0.01, dtype=torch.float64) -> torch.Tensor:
    """(n, 3) points on the unit sphere with Gaussian noise of ``sigma`` (rpca_torch.data)."""
    return gaussian_noise(unit_sphere(n, generator, dtype), sigma, generator)


def noisy_unit_sphere(n: int, sigma: float, seed: int = 0, dtype=torch.float32):
    """(clean, noisy) (n, 3) points on the unit sphere and with Gaussian noise of ``sigma``."""
    g = torch.Generator().manual_seed(seed)
    clean = unit_sphere(n, g, dtype)
    return clean, gaussian_noise(clean, sigma, g)


def thin_plate(seed: int = 0, thickness: float = 0.03, sigma: float = 0.01):
    """(noisy (5000, 3), error): two square sheets of 2500 points, half-width 0.7, ``thickness`` apart, with
    Gaussian noise of ``sigma``; error(points) is the mean squared distance to the nearer sheet."""
    g = torch.Generator().manual_seed(seed)
    top, bottom = plane(2500, 0.7, g).points, plane(2500, 0.7, g).points
    top[:, 2] += thickness / 2
    bottom[:, 2] -= thickness / 2
    x = torch.cat([top, bottom])
    x = x + sigma * torch.randn(x.shape, generator=g)

    def error(points: torch.Tensor) -> float:
        outside = (points[:, :2].abs() - 0.7).clamp_min(0)
        return float(((points[:, 2].abs() - thickness / 2).square() + outside.square().sum(-1)).mean())

    return x, error


def slab(count: int, thickness: float, generator, sigma: float = 0.005):
    """count noisy points on the box [-1, 1]^2 x [-thickness / 2, thickness / 2], and their true normals."""
    half = torch.tensor([1.0, 1.0, thickness / 2], dtype=torch.float64)
    face = torch.multinomial(
        torch.stack([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat_interleave(2),
        count,
        replacement=True,
        generator=generator,
    )
    axis, side = face // 2, ((face % 2) * 2 - 1).double()
    points = (torch.rand(count, 3, generator=generator, dtype=torch.float64) * 2 - 1) * half
    points[torch.arange(count), axis] = side * half[axis]
    normals = torch.zeros(count, 3, dtype=torch.float64)
    normals[torch.arange(count), axis] = side
    return (points + sigma * torch.randn(count, 3, generator=generator, dtype=torch.float64)).float(), normals


def noisy_sphere_array(n: int, seed: int = 0, sigma: float = 0.01) -> np.ndarray:
    """(n, 3) float64 NumPy points on the unit sphere with noise of ``sigma``, for files."""
    return noisy_unit_sphere(n, sigma, seed, torch.float64)[1].numpy()


def reference_knn(points: np.ndarray, k: int) -> list:
    """Per point, the indices of its min(k, L) nearest points, itself first (plain loop)."""
    out = []
    for i, p in enumerate(points):
        d2 = ((points - p) ** 2).sum(1)
        d2[i] = -1.0
        out.append(np.argsort(d2, kind="stable")[: min(k, len(points))])
    return out


def reference_pass(
    points: np.ndarray, k: int, weighting="inverse", shift=True, shrink=True, floor=1e-3, neighbours=None
):
    """Steps 1-5 of the method, one point at a time, in float64 numpy (neighbours: given, or searched)."""
    out = np.empty_like(points)
    normals = np.empty_like(points)
    for i, nb in enumerate(reference_knn(points, k) if neighbours is None else neighbours):
        p, q = points[i], points[nb]
        m = q.mean(0)
        d = np.linalg.norm(q - m, axis=1)
        if weighting == "uniform" or d.mean() == 0:
            w = np.full(len(q), 1.0 / len(q))
        else:
            w = 1.0 / np.maximum(d, floor * d.mean())
            w = w / w.sum()
        pw = (w[:, None] * q).sum(0)
        cov = np.zeros((q.shape[1], q.shape[1]))
        for wi, qi in zip(w, q, strict=True):
            cov += wi * np.outer(qi - pw, qi - pw)
        _, vecs = np.linalg.eigh(cov)
        n = vecs[:, 0]
        t = np.mean([n @ (qi - pw) for qi in q]) if shift else 0.0
        fitted = pw + t * n
        if shrink:
            fitted = fitted + ((p - fitted) - ((p - fitted) @ n) * n)
        out[i], normals[i] = fitted, n
    return out, normals


def reference_denoise(points: np.ndarray, k: int, bias_correction=True, recompute_knn=True, **switches):
    """The whole method on one cloud: F, and with bias correction 2 F(P) - F(F(P))."""
    first, normals = reference_pass(points, k, **switches)
    if not bias_correction:
        return first, normals
    reused = None if recompute_knn else reference_knn(points, k)
    second, normals = reference_pass(first, k, neighbours=reused, **switches)
    return 2 * first - second, normals
