import logging

import pytest
import torch
from helpers import noisy_sphere, unit_sphere

from rpca_torch import FilterParams, rpca_denoise, rpca_denoise_tiled
from rpca_torch.selection import CROP_PATCH_POINTS, CROP_PATCHES


@pytest.fixture
def cloud(generator):
    clean = unit_sphere(3000, generator)
    return clean + 0.01 * torch.randn(clean.shape, generator=generator, dtype=clean.dtype)


@pytest.mark.parametrize("tile", [200, 999, 3000])
@pytest.mark.parametrize("switches", [{}, {"recompute_knn": False}, {"bias_correction": False, "shrink": False}])
def test_tiled_equals_untiled(cloud, tile, switches):
    whole = rpca_denoise(cloud, k=16, **switches)
    tiled = rpca_denoise_tiled(cloud, k=16, max_tile_points=tile, **switches)
    torch.testing.assert_close(tiled.points, whole.points, rtol=0, atol=1e-12)
    torch.testing.assert_close(tiled.normals.abs(), whole.normals.abs(), rtol=0, atol=1e-9)


def test_tiles_of_an_uneven_cloud(generator):
    """Dense and sparse parts side by side: the halo estimate of a tile must grow to stay exact."""
    dense = torch.rand(2000, 3, generator=generator, dtype=torch.float64) * torch.tensor(
        [1.0, 1.0, 0.01], dtype=torch.float64
    )
    flat = torch.tensor([1.0, 1.0, 0.01], dtype=torch.float64)
    sparse = torch.rand(100, 3, generator=generator, dtype=torch.float64) * flat + torch.tensor(
        [1.5, 0.0, 0.0], dtype=torch.float64
    )
    x = torch.cat([dense, sparse])
    torch.testing.assert_close(
        rpca_denoise_tiled(x, k=8, max_tile_points=150).points, rpca_denoise(x, k=8).points, rtol=0, atol=1e-12
    )


def test_2d_and_small_clouds(generator):
    x = torch.rand(500, 2, generator=generator, dtype=torch.float64)
    torch.testing.assert_close(
        rpca_denoise_tiled(x, k=6, max_tile_points=64).points, rpca_denoise(x, k=6).points, rtol=0, atol=1e-12
    )
    tiny = torch.rand(5, 3, generator=generator, dtype=torch.float64)
    torch.testing.assert_close(
        rpca_denoise_tiled(tiny, k=16, max_tile_points=2).points, rpca_denoise(tiny, k=16).points, rtol=0, atol=1e-12
    )
    assert torch.equal(rpca_denoise_tiled(tiny[:2], k=4).points, tiny[:2])


def test_float32(cloud):
    x = cloud.float()
    torch.testing.assert_close(
        rpca_denoise_tiled(x, max_tile_points=500).points, rpca_denoise(x).points, rtol=0, atol=1e-6
    )


def test_rejects_batches():
    with pytest.raises(ValueError, match=r"one cloud of shape \(N, D\)"):
        rpca_denoise_tiled(torch.rand(2, 10, 3))


@pytest.mark.parametrize(
    "options",
    [
        {"iterations": 3},
        {"iterations": 3, "recompute_knn": False},
        {
            "iterations": 2,
            "params": FilterParams(weight_exponent=0.5, shift=0.5, shrink=0.8, bias=1.5, steps=[1.0, 0.7]),
        },
        {"weighting": "uniform", "eigen_solver": "eigh", "chunk_size": 100, "knn_backend": "kdtree"},
    ],
)
def test_every_option_it_takes_gives_the_untiled_result(cloud, options):
    whole = rpca_denoise(cloud, k=12, **options)
    tiled = rpca_denoise_tiled(cloud, k=12, max_tile_points=700, **options)
    torch.testing.assert_close(tiled.points, whole.points, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "name, value",
    [("bias_correction", "auto"), ("iterations", "auto"), ("sharpness_angle", 20.0), ("knn_backend", "brute")],
)
def test_options_a_tile_cannot_run_exactly_are_refused_with_the_reason(name, value):
    """A8: e.g. the tiled run cannot apply the noise-aware rule, so it refuses instead of running the correction."""
    with pytest.raises(ValueError, match=f"cannot take {name}="):
        rpca_denoise_tiled(torch.rand(100, 3), **{name: value})


def test_options_are_checked_as_rpca_denoise_checks_them():
    with pytest.raises(TypeError, match="unknown option"):
        rpca_denoise_tiled(torch.rand(100, 3), iteration=2)
    with pytest.raises(ValueError, match="iterations"):
        rpca_denoise_tiled(torch.rand(100, 3), iterations=0)


def test_adaptive_k_is_refused_with_the_reason():
    with pytest.raises(ValueError, match="leave seams"):
        rpca_denoise_tiled(torch.rand(100, 3), k="adaptive")


@pytest.mark.parametrize(
    "options",
    [
        {"iterations": "auto"},
        {"iterations": 2, "k_candidates": (8, 16, 24)},
        {"iterations": "auto", "noise": 0.01, "bias_correction": False},
    ],
)
def test_auto_k_is_chosen_once_for_the_cloud_and_gives_the_untiled_result(cloud, options):
    whole = rpca_denoise(cloud, k="auto", **options)
    tiled = rpca_denoise_tiled(cloud, k="auto", max_tile_points=700, **options)
    torch.testing.assert_close(tiled.points, whole.points, rtol=0, atol=1e-12)


def test_auto_k_on_a_cloud_measured_on_a_crop_gives_the_untiled_result(generator):
    """Past CROP_PATCHES x CROP_PATCH_POINTS points the trials run on a crop: the one choice is the untiled one."""
    noisy = noisy_sphere(CROP_PATCHES * CROP_PATCH_POINTS + 500, generator, dtype=torch.float32)
    whole = rpca_denoise(noisy, k="auto", iterations="auto").points
    tiled = rpca_denoise_tiled(noisy, k="auto", iterations="auto", max_tile_points=9000).points
    # measured: identical bits; the bound allows sums a tile's neighbour order would take in another order
    torch.testing.assert_close(tiled, whole, rtol=0, atol=1e-6)


def test_auto_k_on_clouds_too_small_to_filter():
    for n in (0, 2, 3):
        x = torch.rand(n, 3, generator=torch.Generator().manual_seed(n))
        torch.testing.assert_close(
            rpca_denoise_tiled(x, k="auto", iterations="auto").points,
            rpca_denoise(x, k="auto", iterations="auto").points,
            rtol=0,
            atol=1e-6,
        )


def test_huge_k_and_huge_coordinates():
    """A6 and A2 for the tiled run: k beyond N is N; coordinates near the float32 limit stay finite."""
    x = torch.rand(300, 3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(rpca_denoise_tiled(x, k=10**12).points, rpca_denoise(x, k=300).points, rtol=0, atol=1e-6)
    assert torch.isfinite(rpca_denoise_tiled(x * 1e37).points).all()


@pytest.mark.parametrize("k, options", [("auto", {"iterations": "auto"}), (12, {}), ("auto", {"noise": 0.02})])
def test_the_tiled_run_logs_the_decision_of_the_untiled_one(cloud, caplog, k, options):
    decisions = []
    for run in (rpca_denoise, lambda x, k, **o: rpca_denoise_tiled(x, k, max_tile_points=700, **o)):
        with caplog.at_level(logging.INFO, logger="rpca_torch"):
            caplog.clear()
            run(cloud, k, **options)
        decisions.append([record.decision for record in caplog.records if hasattr(record, "decision")])
    assert decisions[1] == decisions[0] and len(decisions[0]) == 1
