"""The filter on real clouds nobody here wrote (../shared/data; required under CI).

Distances to the true surface are measured point-to-plane: from each point to
the tangent plane of its nearest clean point (given normals for the PU-Net
clouds, independent numpy PCA normals of the clean cloud for Pointfilter's).
A plain nearest-clean-point distance would mostly measure the sampling gaps.
"""

import numpy as np
import pytest
import torch
from helpers import data_path
from scipy.spatial import cKDTree

from rpca_torch import rpca_denoise

PUNET = ["Icosahedron", "camel", "casting", "chair", "cow", "duck", "eight", "elephant", "fandisk", "moai"]


def point_to_plane(clean, normals, query):
    _, nearest = cKDTree(clean).query(query)
    return np.abs(((query - clean[nearest]) * normals[nearest]).sum(1)).mean()


def pca_normals(points, k=16):
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(1, keepdims=True)
    return np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))[1][:, :, 0]


def load_punet(name):
    data = np.loadtxt(data_path("punet_mc5k", f"{name}.xyz"))
    points, normals = data[:, :3], data[:, 3:] / np.linalg.norm(data[:, 3:], axis=1, keepdims=True)
    points = points - (points.max(0) + points.min(0)) / 2  # PU-Net protocol: unit sphere by bounding-box centre
    return points / np.linalg.norm(points, axis=1).max(), normals


@pytest.fixture(scope="module")
def punet_ratios():
    ratios, angles = {}, {}
    for name in PUNET:
        clean, normals = load_punet(name)
        noisy = clean + 0.01 * np.random.default_rng(0).standard_normal(clean.shape)
        out = rpca_denoise(torch.from_numpy(noisy), k=16).points.numpy()
        ratios[name] = point_to_plane(clean, normals, out) / point_to_plane(clean, normals, noisy)
        est = rpca_denoise(torch.from_numpy(clean), k=16, bias_correction=False).normals.numpy()
        angles[name] = np.median(np.degrees(np.arccos(np.clip(np.abs((est * normals).sum(1)), 0, 1))))
    return ratios, angles


def test_punet_noise_is_reduced(punet_ratios):
    """1 % noise on the 5000-point PU-Net clouds: the error falls to about half on the smooth shapes;
    the thin parts of casting and chair are as wide as a few noise sigmas, and there k = 16 gains little."""
    ratios, _ = punet_ratios
    assert np.median(list(ratios.values())) < 0.65, ratios
    assert max(ratios.values()) < 1.15, ratios


def test_punet_normals_match_the_given_ones(punet_ratios):
    """Median angle to the given normals, one pass on the clean cloud (the second pass would
    measure normals of the first pass's output, which rounds sharp edges a little)."""
    _, angles = punet_ratios
    assert np.median(list(angles.values())) < 10.0, angles
    assert angles["Icosahedron"] < 0.1 and angles["fandisk"] < 5.0, angles


@pytest.mark.parametrize("name", ["fandisk_100K", "cube_uniform_100K"])
def test_pointfilter_noise_is_reduced(name):
    """100K points with noise of 0.5 % of the diagonal: the noise is as wide as the point spacing,
    so k = 16 neighbourhoods are noise balls (ratio 0.96 measured); k = 64 spans the noise."""
    clean = np.load(data_path("pointfilter", f"{name}.npy")).astype(np.float64)
    noisy = np.load(data_path("pointfilter", f"{name}_0.005.npy"))
    out = rpca_denoise(torch.from_numpy(noisy), k=64).points.double().numpy()
    normals = pca_normals(clean)
    before, after = point_to_plane(clean, normals, noisy), point_to_plane(clean, normals, out)
    assert after < 0.7 * before, (before, after)
