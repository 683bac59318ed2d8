import math

import numpy as np
import pytest
import torch
from helpers import noisy_sphere, noisy_unit_sphere, reference_denoise, unit_sphere

from rpca_torch import FilterParams, RPCADenoiser, rpca_denoise
from rpca_torch.batching import packed_to_padded
from rpca_torch.passes import AUTO_MAX_ITERATIONS, rpca_pass


def random_cloud(n, dim, generator, dtype=torch.float64):
    return torch.rand(n, dim, generator=generator, dtype=dtype)


class TestSmoke:
    def test_single_cloud(self, generator, device):
        res = rpca_denoise(noisy_sphere(200, generator, dtype=torch.float32).to(device), k=8)
        assert (
            res.points.shape == (200, 3) and res.points.dtype == torch.float32 and res.points.device.type == device.type
        )
        assert torch.isfinite(res.points).all()
        assert torch.allclose(res.normals.norm(dim=-1), torch.ones(200, device=device), atol=1e-5)

    def test_2d_curve(self, generator, device):
        t = torch.rand(300, generator=generator, dtype=torch.float64) * 2 * math.pi
        circle = torch.stack([t.cos(), t.sin()], -1)
        noisy = (circle + 0.01 * torch.randn(circle.shape, generator=generator, dtype=torch.float64)).to(device)
        out = rpca_denoise(noisy, k=10).points
        before = (noisy.norm(dim=-1) - 1).abs().mean()
        after = (out.norm(dim=-1) - 1).abs().mean()
        assert after < 0.6 * before


class TestReference:
    """Equal, to float rounding, to the plain per-point loop of tests/helpers.py."""

    @pytest.mark.parametrize("dim", [2, 3])
    @pytest.mark.parametrize(
        "switches",
        [
            {},
            {"bias_correction": False},
            {"shrink": False},
            {"shift": False},
            {"weighting": "uniform"},
            {"weighting": "uniform", "shift": False, "shrink": False, "bias_correction": False},
            {"recompute_knn": False},
        ],
        ids=["defaults", "no-bias", "no-shrink", "no-shift", "uniform", "plain-pca", "reuse-knn"],
    )
    def test_matches_reference_loop(self, generator, dim, switches, device):
        x = random_cloud(60, dim, generator)
        x[:, -1] *= 0.1  # a noisy sheet/strip: well-defined normals
        expected, expected_normals = reference_denoise(x.numpy(), 7, **switches)
        res = rpca_denoise(x.to(device), k=7, knn_backend="brute", **switches)
        assert res.points.device == x.to(device).device
        np.testing.assert_allclose(res.points.cpu().numpy(), expected, rtol=0, atol=1e-12)
        cos = (res.normals.cpu().numpy() * expected_normals).sum(-1)
        np.testing.assert_allclose(np.abs(cos), 1.0, atol=1e-9)

    def test_matches_reference_with_duplicates(self, generator):
        x = random_cloud(30, 3, generator)
        x = torch.cat([x, x[:10], x[:3]])  # exact duplicates, some three times
        expected, _ = reference_denoise(x.numpy(), 6)
        out = rpca_denoise(x, k=6, knn_backend="brute").points
        np.testing.assert_allclose(out.numpy(), expected, rtol=0, atol=1e-12)

    def test_stage_switches_change_the_result(self, generator):
        x = noisy_sphere(300, generator)
        base = rpca_denoise(x, k=10).points
        for switch in ({"shift": False}, {"shrink": False}, {"bias_correction": False}, {"weighting": "uniform"}):
            assert not torch.allclose(rpca_denoise(x, k=10, **switch).points, base), switch

    def test_uniform_weighting_makes_the_shift_vanish(self, generator):
        x = noisy_sphere(300, generator)
        a = rpca_denoise(x, k=10, weighting="uniform").points
        b = rpca_denoise(x, k=10, weighting="uniform", shift=False).points
        torch.testing.assert_close(a, b)


class TestChunksAndSolvers:
    def test_chunking_never_changes_the_result(self, generator):
        x = noisy_sphere(500, generator, dtype=torch.float32)
        whole = rpca_denoise(x, k=12, chunk_size=10_000)
        for chunk in (1, 7, 128):
            res = rpca_denoise(x, k=12, chunk_size=chunk)
            assert torch.equal(res.points, whole.points) and torch.equal(res.normals, whole.normals)

    def test_solvers_agree(self, generator):
        x = noisy_sphere(1000, generator, dtype=torch.float32)
        eigh = rpca_denoise(x, k=12, eigen_solver="eigh").points
        closed = rpca_denoise(x, k=12, eigen_solver="closed_form").points
        torch.testing.assert_close(closed, eigh, rtol=0, atol=1e-6)

    def test_reusing_neighbourhoods_changes_only_the_second_pass(self, generator):
        x = noisy_sphere(400, generator)
        reuse = rpca_denoise(x, k=10, recompute_knn=False).points
        assert not torch.allclose(reuse, rpca_denoise(x, k=10).points)
        single = dict(bias_correction=False)
        assert torch.equal(
            rpca_denoise(x, k=10, recompute_knn=False, **single).points, rpca_denoise(x, k=10, **single).points
        )


class TestShapes:
    @pytest.mark.parametrize("shape", [(0, 3), (0, 5, 3), (2, 0, 3), (0, 2), (3, 0, 2)])
    def test_empty(self, shape):
        x = torch.zeros(shape)
        res = rpca_denoise(x, k=8)
        assert res.points.shape == shape and res.normals.shape == shape

    def test_batched_shape_dtype(self, generator, device):
        x = torch.rand(4, 50, 3, generator=generator).to(device)
        res = rpca_denoise(x, k=8)
        assert res.points.shape == x.shape and res.points.dtype == x.dtype and res.points.device == x.device

    def test_cloud_smaller_than_k_uses_all_points(self, generator):
        x = random_cloud(5, 3, generator)
        expected, _ = reference_denoise(x.numpy(), 5)
        out = rpca_denoise(x, k=16).points
        np.testing.assert_allclose(out.numpy(), expected, atol=1e-12)

    @pytest.mark.parametrize("dim", [2, 3])
    def test_cloud_smaller_than_dim_passes_through(self, generator, dim):
        x = random_cloud(dim - 1, dim, generator)
        res = rpca_denoise(x, k=8)
        assert torch.equal(res.points, x)
        assert torch.equal(res.normals, torch.zeros_like(x))

    def test_identical_points_are_fixed_points(self):
        x = torch.ones(10, 3) * 0.25
        res = rpca_denoise(x, k=4)
        assert torch.equal(res.points, x)
        assert torch.equal(res.normals, torch.zeros_like(x))


class TestBatches:
    def _clouds(self, generator, sizes=(40, 25, 0, 2, 60)):
        return [noisy_sphere(n, generator) for n in sizes]

    def test_padded_equals_each_cloud_alone(self, generator, device):
        clouds = [cloud.to(device) for cloud in self._clouds(generator)]
        lengths = torch.tensor([len(c) for c in clouds], device=device)
        padded = torch.full((len(clouds), int(lengths.max()), 3), 7.0, dtype=torch.float64, device=device)
        for b, cloud in enumerate(clouds):
            padded[b, : len(cloud)] = cloud
        res = rpca_denoise(padded, k=8, lengths=lengths)
        for b, cloud in enumerate(clouds):
            alone = rpca_denoise(cloud, k=8)
            torch.testing.assert_close(res.points[b, : len(cloud)], alone.points, rtol=0, atol=1e-12)
            torch.testing.assert_close(res.normals[b, : len(cloud)].abs(), alone.normals.abs(), atol=1e-9, rtol=0)
            assert torch.equal(res.points[b, len(cloud) :], padded[b, len(cloud) :])  # padding untouched
            assert not res.normals[b, len(cloud) :].any()

    def test_padding_values_never_matter(self, generator):
        x = noisy_sphere(50, generator).expand(2, -1, -1).clone()
        lengths = torch.tensor([30, 30])
        x[1, 30:] = float("nan")
        res = rpca_denoise(x, k=8, lengths=lengths)
        torch.testing.assert_close(res.points[0, :30], res.points[1, :30], rtol=0, atol=0)
        assert torch.isnan(res.points[1, 30:]).all()

    def test_packed_equals_padded(self, generator, device):
        clouds = [cloud.to(device) for cloud in self._clouds(generator)]
        packed = torch.cat(clouds)
        batch = torch.repeat_interleave(torch.arange(len(clouds)), torch.tensor([len(c) for c in clouds])).to(device)
        res = rpca_denoise(packed, k=8, batch=batch)
        padded, lengths = packed_to_padded(packed, batch)
        padded_res = rpca_denoise(padded, k=8, lengths=lengths)
        start = 0
        for b, cloud in enumerate(clouds):
            torch.testing.assert_close(res.points[start : start + len(cloud)], padded_res.points[b, : len(cloud)])
            start += len(cloud)

    def test_many_clouds_in_one_batch(self, generator):
        x = torch.rand(64, 30, 3, generator=generator, dtype=torch.float64)
        res = rpca_denoise(x, k=6).points
        for b in (0, 17, 63):
            torch.testing.assert_close(res[b], rpca_denoise(x[b], k=6).points, rtol=0, atol=1e-12)


class TestInvariance:
    """Translation, rotation, uniform scaling and permutation commute with the filter."""

    def test_translation_rotation_scaling(self, generator, device):
        x = noisy_sphere(400, generator).to(device)
        rotation, _ = torch.linalg.qr(torch.randn(3, 3, generator=generator, dtype=torch.float64))
        rotation, shift = rotation.to(device), torch.tensor([3.0, -2.0, 10.0], dtype=torch.float64, device=device)
        transformed = 2.5 * x @ rotation.T + shift
        expected = 2.5 * rpca_denoise(x, k=12).points @ rotation.T + shift
        torch.testing.assert_close(rpca_denoise(transformed, k=12).points, expected, rtol=0, atol=1e-10)

    def test_permutation(self, generator, device):
        x = noisy_sphere(300, generator).to(device)
        perm = torch.randperm(300, generator=generator).to(device)
        torch.testing.assert_close(rpca_denoise(x[perm], k=12).points, rpca_denoise(x, k=12).points[perm])

    @pytest.mark.parametrize("scale", [1e-30, 1e-6, 1e6, 1e30])
    def test_tiny_and_huge_coordinates(self, generator, scale):
        x = noisy_sphere(300, generator, dtype=torch.float32)
        out = rpca_denoise(x * scale, k=12).points / scale
        torch.testing.assert_close(out, rpca_denoise(x, k=12).points, rtol=0, atol=1e-5)

    def test_far_from_origin_in_float32(self, generator):
        x = noisy_sphere(2000, generator, dtype=torch.float64)
        offset = torch.tensor([1e5, -1e5, 1e5], dtype=torch.float64)
        far = (x + offset).float()  # the input itself is quantised at ulp(1e5) ~ 0.008
        near = (far.double() - offset).float()  # the same quantised cloud near the origin
        out = rpca_denoise(far, k=16).points.double() - offset
        ref = rpca_denoise(near, k=16).points.double()
        ulp = torch.finfo(torch.float32).eps * 1e5
        assert (out - ref).abs().max() < 2 * ulp


class TestDtypes:
    @pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
    def test_half_precision_is_computed_in_float32(self, generator, dtype):
        x = noisy_sphere(300, generator, dtype=torch.float32).to(dtype)
        out = rpca_denoise(x, k=10).points
        assert out.dtype == dtype
        expected = rpca_denoise(x.float(), k=10).points.to(dtype)
        torch.testing.assert_close(out, expected, rtol=0, atol=0)

    def test_float32_close_to_float64(self, generator, device):
        x = noisy_sphere(500, generator).to(device)
        out32 = rpca_denoise(x.float(), k=12).points.double()
        torch.testing.assert_close(out32, rpca_denoise(x, k=12).points, rtol=0, atol=1e-5)

    def test_input_not_modified(self, generator):
        x = noisy_sphere(100, generator)
        copy = x.clone()
        rpca_denoise(x, k=8)
        assert torch.equal(x, copy)


class TestQuality:
    def test_sphere_error_halved(self):
        """10,000 points on the unit sphere, Gaussian noise 0.01, k = 16: the issue's acceptance figure."""
        g = torch.Generator().manual_seed(1)
        clean = unit_sphere(10_000, g, torch.float32)
        noisy = clean + 0.01 * torch.randn(clean.shape, generator=g)
        out = rpca_denoise(noisy, k=16).points
        before = (noisy.norm(dim=-1) - 1).abs().mean()
        after = (out.norm(dim=-1) - 1).abs().mean()
        assert after / before < 0.5


class TestPass:
    def test_rpca_pass_on_a_plane_recovers_it(self, generator):
        xy = torch.rand(200, 2, generator=generator, dtype=torch.float64)
        plane = torch.cat([xy, torch.zeros(200, 1, dtype=torch.float64)], -1)
        from rpca_torch import knn

        out, normals = rpca_pass(plane, knn(plane, 8))
        torch.testing.assert_close(out, plane)
        torch.testing.assert_close(normals.abs()[:, 2], torch.ones(200, dtype=torch.float64))


class TestExtremeMagnitudes:
    """A2: finite coordinates near the dtype's largest value are filtered in a frame that cannot overflow."""

    @pytest.mark.parametrize("knn_backend", ["brute", "kdtree"])
    def test_float32_near_1e37_matches_the_unscaled_cloud(self, generator, knn_backend):
        x = torch.rand(1000, 3, generator=generator) * 1e37
        scaled = rpca_denoise(x.double() / 1e37, knn_backend=knn_backend).points * 1e37
        out = rpca_denoise(x, knn_backend=knn_backend).points
        assert torch.isfinite(out).all()
        assert ((out.double() - scaled).abs().max() / 1e37) < 1e-5

    def test_float64_points_at_the_largest_finite_value(self):
        x = torch.tensor(
            [[1.7e308, 0, 0], [-1.7e308, 0, 0], [0, 1.7e308, 0], [0, 0, 1.7e308], [1e308, 1e308, 0]],
            dtype=torch.float64,
        )
        assert torch.isfinite(rpca_denoise(x).points).all()

    def test_an_output_beyond_float16_raises(self, generator):
        """A3: float16 input near 65504 whose denoised points leave the range: an error, never inf."""
        x = (torch.rand(1000, 3, generator=generator) * 65000).half()
        with pytest.raises(OverflowError, match="exceed the range of torch.float16"):
            rpca_denoise(x)


class TestPaperPathUnchanged:
    def test_default_params_are_the_paper(self, generator):
        x = torch.rand(60, 3, generator=generator, dtype=torch.float64)
        x[:, 2] *= 0.1
        expected, _ = reference_denoise(x.numpy(), 7)
        out = rpca_denoise(x, 7, params=FilterParams(), iterations=1).points
        torch.testing.assert_close(out, torch.as_tensor(expected), rtol=0, atol=1e-12)

    def test_tensor_params_equal_to_one_match_the_floats(self, generator):
        _, x = noisy_unit_sphere(300, 0.01, dtype=torch.float64)
        one = torch.tensor(1.0, dtype=torch.float64)
        tensors = FilterParams(one, one, one, one, [one])
        torch.testing.assert_close(
            rpca_denoise(x, 10, params=tensors).points, rpca_denoise(x, 10).points, rtol=0, atol=1e-12
        )


class TestIterations:
    def test_two_iterations_are_two_passes(self, generator, device):
        x = noisy_unit_sphere(300, 0.01, dtype=torch.float64)[1].to(device)
        once = rpca_denoise(x, 10, bias_correction=False).points
        twice = rpca_denoise(once, 10, bias_correction=False).points
        torch.testing.assert_close(
            rpca_denoise(x, 10, iterations=2, bias_correction=False).points, twice, rtol=0, atol=1e-12
        )

    def test_step_sizes(self, generator, device):
        x = noisy_unit_sphere(200, 0.01, dtype=torch.float64)[1].to(device)
        f = rpca_denoise(x, 10, bias_correction=False).points
        half = rpca_denoise(x, 10, bias_correction=False, params=FilterParams(steps=[0.5])).points
        torch.testing.assert_close(half, x + 0.5 * (f - x))
        with pytest.raises(ValueError, match="one step per iteration"):
            rpca_denoise(x, 10, iterations=2, params=FilterParams(steps=[1.0]))

    def test_auto_iterates_more_on_noisier_clouds(self):
        """A clean-ish and a very noisy sphere in one padded batch: auto adapts per cloud."""
        clean, low = noisy_unit_sphere(5000, 0.002, seed=1)
        _, high = noisy_unit_sphere(5000, 0.03, seed=2)
        batch = torch.stack([low, high])
        auto = rpca_denoise(batch, 16, iterations="auto", bias_correction=False).points
        for b, x in enumerate((low, high)):
            errors = [
                ((rpca_denoise(x, 16, iterations=t, bias_correction=False).points.norm(dim=-1) - 1).abs().mean(), t)
                for t in range(1, AUTO_MAX_ITERATIONS + 1)
            ]
            chosen = min(errors, key=lambda e: abs(e[0] - (auto[b].norm(dim=-1) - 1).abs().mean()))[1]
            if b == 0:
                low_t = chosen
            else:
                assert chosen > low_t

    def test_auto_beats_the_paper_on_noisy_spheres(self):
        """At sigma = 2-3 % of the radius the paper's one pass and correction leave most of the
        noise (the calibration, docs/beyond.md); auto does better than both correction choices."""
        clean, x = noisy_unit_sphere(20_000, 0.02, seed=3)
        err = lambda p: (p.norm(dim=-1) - 1).abs().mean()  # noqa: E731
        auto = err(rpca_denoise(x, 16, iterations="auto", bias_correction="auto").points)
        assert auto < 0.7 * err(rpca_denoise(x, 16).points)
        assert auto < 0.8 * err(rpca_denoise(x, 16, bias_correction=False).points)

    def test_auto_bias_correction_at_low_noise_keeps_it(self):
        _, x = noisy_unit_sphere(5000, 0.002, seed=4)
        torch.testing.assert_close(
            rpca_denoise(x, 16, bias_correction="auto").points, rpca_denoise(x, 16).points, rtol=0, atol=1e-6
        )

    def test_bad_values(self):
        x = torch.rand(50, 3)
        with pytest.raises(ValueError, match="iterations"):
            rpca_denoise(x, 8, iterations="many")
        with pytest.raises(ValueError, match="integer >= 1"):
            rpca_denoise(x, 8, iterations=0)
        with pytest.raises(ValueError, match="bias_correction"):
            rpca_denoise(x, 8, bias_correction="sometimes")


def test_auto_decisions_are_logged_per_cloud(caplog):
    """At INFO, one line per filtered cloud says what preset('auto') did; nothing below that level."""
    import logging

    g = torch.Generator().manual_seed(0)
    x = unit_sphere(1500, g, torch.float32).expand(3, -1, -1).clone()
    x[1] += 0.05 * torch.randn(1500, 3, generator=g)
    lengths = torch.tensor([1500, 1500, 2])  # the last cloud is too small to filter: no line
    with caplog.at_level(logging.WARNING, logger="rpca_torch"):
        RPCADenoiser.preset("auto")(x, lengths=lengths)
    assert not caplog.records
    with caplog.at_level(logging.INFO, logger="rpca_torch"):
        quiet = RPCADenoiser.preset("auto")(x, lengths=lengths)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and lines[0].startswith("cloud 0 of 3: ") and lines[1].startswith("cloud 1 of 3: ")
    assert all("(chosen), " in line and "pass(es)" in line and "bias correction applied" in line for line in lines)
    with caplog.at_level(logging.INFO, logger="rpca_torch"):
        caplog.clear()
        RPCADenoiser.preset("auto", k=16, bias_correction="auto")(x, lengths=lengths)
    assert all("pass(es), noise ratio 0." in r.getMessage() for r in caplog.records)
    assert torch.equal(quiet, RPCADenoiser.preset("auto")(x, lengths=lengths))  # logging changes nothing


def test_each_log_record_carries_the_clouds_decision_and_noise_in_input_units(caplog):
    """record.decision is a CloudDecision; its noise is sigma in the input's units, whatever the frame."""
    import logging

    from rpca_torch import CloudDecision

    g = torch.Generator().manual_seed(1)
    clean = unit_sphere(5000, g, torch.float64)
    x = torch.stack([clean + 0.01 * torch.randn(clean.shape, generator=g, dtype=torch.float64) for _ in range(2)])
    x[1] = x[1] * 7.0 + 1e3  # same noise ratio, 7x the noise in these units
    with caplog.at_level(logging.INFO, logger="rpca_torch"):
        rpca_denoise(x, 16)
    decisions = [r.decision for r in caplog.records]
    assert all(isinstance(d, CloudDecision) for d in decisions) and [d.cloud for d in decisions] == [0, 1]
    assert decisions[0].k is None and decisions[0].passes == 1 and decisions[0].bias_correction
    assert decisions[0].noise == pytest.approx(0.01, rel=0.1)
    assert decisions[1].noise == pytest.approx(7 * decisions[0].noise, rel=0.1)
    assert caplog.records[0].getMessage() == decisions[0].describe()
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="rpca_torch"):  # nothing to filter: no record, no failure
        assert torch.equal(rpca_denoise(x[:, :2], 16).points, x[:, :2])
    assert not caplog.records
