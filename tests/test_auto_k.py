"""k="auto": the neighbourhood size chosen per cloud from the data, and preset("auto") built on it."""

import logging

import pytest
import torch
from helpers import noisy_unit_sphere

from rpca_torch import RPCADenoiser, auto_k, rpca_denoise
from rpca_torch.adaptive import (
    AUTO_K_CANDIDATES,
    AUTO_K_ISOTROPY,
    AUTO_K_ISOTROPY_SIZE,
    AUTO_K_REFERENCE,
    AUTO_K_SLACK,
    AUTO_K_SLACK_NOISY,
    choose_cloud_sizes,
)
from rpca_torch.data import torus


class TestChoice:
    def test_grows_with_noise(self):
        ks = [int(auto_k(noisy_unit_sphere(3000, sigma)[1])) for sigma in (0.0, 0.003, 0.01, 0.03)]
        assert ks == sorted(ks) and ks[-1] > ks[0], ks

    def test_grows_with_density(self):
        """At one noise level, a denser cloud needs more neighbours to reach the same radius."""
        ks = [int(auto_k(noisy_unit_sphere(n, 0.003)[1])) for n in (1000, 3000, 10000)]
        assert ks == sorted(ks) and ks[-1] > ks[0], ks

    def test_curvature_limits_it(self):
        """A thin tube (minor radius 0.08) of little noise gets smaller neighbourhoods than a sphere."""
        g = torch.Generator().manual_seed(1)
        tube = torus(5000, minor=0.08, generator=g).points
        tube = tube + 0.002 * torch.randn(tube.shape, generator=g)
        assert int(auto_k(tube)) < int(auto_k(noisy_unit_sphere(5000, 0.002)[1]))

    def test_is_one_of_the_candidates(self):
        _, x = noisy_unit_sphere(2000, 0.01)
        assert int(auto_k(x)) in AUTO_K_CANDIDATES
        assert int(auto_k(x, k_candidates=(10, 20))) in (10, 20)

    def test_reference_rule_by_hand(self):
        """choose_cloud_sizes against its definition on made-up eigenvalues."""
        sizes = [8, AUTO_K_REFERENCE, AUTO_K_ISOTROPY_SIZE, 48]
        ones = torch.ones(100)
        residuals = torch.stack(
            [ones * 0.5, ones, ones * (AUTO_K_SLACK - 1), ones * (AUTO_K_SLACK_NOISY - 1)], 1
        )  # (M, C)
        flat = torch.stack([residuals, 100 * ones[:, None].expand(-1, 4), 200 * ones[:, None].expand(-1, 4)], -1)
        cloud, available = torch.zeros(100, dtype=torch.long), torch.full((100,), 48)
        picked, noisy = choose_cloud_sizes(flat, sizes, available, cloud, 1)
        assert picked.tolist() == [AUTO_K_ISOTROPY_SIZE] and noisy.tolist() == [False]
        assert choose_cloud_sizes(flat, sizes, torch.full((100,), 20), cloud, 1)[0].tolist() == [
            12
        ]  # too few neighbours
        # Nearly isotropic neighbourhoods at AUTO_K_ISOTROPY_SIZE: noise-bound, the wider slack.
        thick = flat.clone()
        thick[:, 2, 1] = thick[:, 2, 0] / AUTO_K_ISOTROPY
        picked, noisy = choose_cloud_sizes(thick, sizes, available, cloud, 1)
        assert picked.tolist() == [48] and noisy.tolist() == [True]
        # A regime passed in is kept.
        assert choose_cloud_sizes(thick, sizes, available, cloud, 1, torch.tensor([False]))[0].tolist() == [
            AUTO_K_ISOTROPY_SIZE
        ]

    def test_bad_candidates(self):
        x = torch.rand(50, 3)
        with pytest.raises(ValueError, match="k_candidates entries"):
            auto_k(x, k_candidates=(2, 8))
        with pytest.raises(ValueError, match="at least one size"):
            rpca_denoise(x, "auto", k_candidates=())
        with pytest.raises(TypeError, match="k_candidates must be a sequence"):
            rpca_denoise(x, "auto", k_candidates=16)


class TestLayouts:
    def test_each_cloud_chooses_alone(self):
        """A batch's clouds decide independently: padded and packed give each cloud its own choice."""
        _, quiet = noisy_unit_sphere(2000, 0.002, seed=1)
        _, loud = noisy_unit_sphere(1500, 0.03, seed=2)
        alone = [int(auto_k(quiet)), int(auto_k(loud))]
        padded = torch.zeros(2, 2000, 3)
        padded[0], padded[1, :1500] = quiet, loud
        lengths = torch.tensor([2000, 1500])
        assert auto_k(padded, lengths).tolist() == alone
        packed = torch.cat([quiet, loud])
        batch = torch.cat([torch.zeros(2000, dtype=torch.long), torch.ones(1500, dtype=torch.long)])
        assert auto_k(packed, batch=batch).tolist() == alone
        assert alone[0] != alone[1]  # the test means something only if they differ

    def test_denoised_batch_equals_each_cloud(self):
        _, quiet = noisy_unit_sphere(2000, 0.002, seed=1)
        _, loud = noisy_unit_sphere(1500, 0.03, seed=2)
        padded = torch.zeros(2, 2000, 3)
        padded[0], padded[1, :1500] = quiet, loud
        out = rpca_denoise(padded, "auto", torch.tensor([2000, 1500]), iterations="auto").points
        torch.testing.assert_close(out[0], rpca_denoise(quiet, "auto", iterations="auto").points, rtol=0, atol=1e-5)
        torch.testing.assert_close(
            out[1, :1500], rpca_denoise(loud, "auto", iterations="auto").points, rtol=0, atol=1e-5
        )
        assert torch.equal(out[1, 1500:], padded[1, 1500:])

    def test_deterministic(self):
        _, x = noisy_unit_sphere(3000, 0.01)
        assert torch.equal(rpca_denoise(x, "auto").points, rpca_denoise(x, "auto").points)

    def test_tiny_and_empty_clouds(self):
        for n in (0, 2, 5, 11):
            x = torch.rand(n, 3)
            assert rpca_denoise(x, "auto", iterations="auto").points.shape == (n, 3)
            assert auto_k(x).shape == (1,)


class TestFilter:
    def test_equals_the_paper_at_the_chosen_k(self):
        """k="auto" with one pass is the paper's method at the size auto_k reports."""
        _, x = noisy_unit_sphere(3000, 0.01)
        k = int(auto_k(x))
        torch.testing.assert_close(rpca_denoise(x, "auto").points, rpca_denoise(x, k).points, rtol=0, atol=1e-6)

    def test_gradients_flow(self):
        _, x = noisy_unit_sphere(400, 0.01)
        x = x.double().requires_grad_()
        rpca_denoise(x, "auto", iterations="auto").points.square().sum().backward()
        assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0

    def test_preset_beats_the_paper_on_noisy_dense_clouds(self):
        clean, x = noisy_unit_sphere(10000, 0.02)
        paper = (rpca_denoise(x).points.norm(dim=-1) - 1).square().mean()
        auto = (RPCADenoiser.preset("auto")(x).norm(dim=-1) - 1).square().mean()
        assert auto < 0.2 * paper, (auto, paper)

    def test_preset_keeps_a_thin_tube(self):
        """The failure of the old preset: extra passes flattened thin parts (70x the paper's error here)."""
        g = torch.Generator().manual_seed(3)
        shape = torus(5000, minor=0.08, generator=g)
        x = shape.points + 0.005 * torch.randn(shape.points.shape, generator=g)
        paper = shape.distance(rpca_denoise(x).points).square().mean()
        auto = shape.distance(RPCADenoiser.preset("auto")(x)).square().mean()
        assert auto < 1.2 * paper, (auto, paper)

    def test_a_second_pass_only_when_the_noise_asks(self, caplog):
        """iterations="auto": one pass at low noise, more where even the widest neighbourhood is noise-bound."""
        with caplog.at_level(logging.INFO, logger="rpca_torch"):
            rpca_denoise(noisy_unit_sphere(5000, 0.002)[1], "auto", iterations="auto")
            rpca_denoise(noisy_unit_sphere(50000, 0.03)[1], "auto", iterations="auto")
        quiet, loud = [r.getMessage() for r in caplog.records]
        assert ", 1 pass(es)" in quiet and ", 1 pass(es)" not in loud, (quiet, loud)

    def test_module_repr_and_settings(self):
        auto = RPCADenoiser.preset("auto")
        assert repr(auto).startswith("RPCADenoiser(k='auto',") and "iterations='auto'" in repr(auto)
        assert RPCADenoiser(k="auto", k_candidates=(16, 8)).k_candidates == (8, 16)
