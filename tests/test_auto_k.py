"""k="auto": the neighbourhood size and passes chosen per cloud from the data, and preset("auto") built on it."""

import logging

import pytest
import torch
from helpers import noisy_unit_sphere, slab, thin_plate

from rpca_torch import RPCADenoiser, auto, auto_k, rpca_denoise, selection
from rpca_torch.auto import _Ladder, _least_within, _TrialDraw
from rpca_torch.batching import compute_dtype
from rpca_torch.data import plane, sphere, torus
from rpca_torch.functional import _denoise_padded
from rpca_torch.options import AUTO_K_CANDIDATES, DenoisePlan, FilterParams
from rpca_torch.selection import (
    CROP_CORE_SHARE,
    CROP_PATCH_POINTS,
    CROP_PATCHES,
    NOISE_FIRST_SEARCH,
    NOISE_SIZES,
    RECORRUPTION_DRAWS,
    crop,
    noise_sigma,
    normal_residual,
    recorrupted,
    sided_noise_sigma,
)


class TestChoice:
    def test_grows_with_noise(self):
        """For one pass, more noise asks for more neighbours (with passes chosen too, k and passes trade off)."""
        ks = [int(auto_k(noisy_unit_sphere(10000, sigma)[1], iterations=1)) for sigma in (0.0, 0.003, 0.01, 0.03)]
        assert ks == sorted(ks) and ks[-1] > ks[0], ks

    def test_grows_with_density(self):
        """At one noise level, a denser cloud needs more neighbours to reach the same radius."""
        ks = [int(auto_k(noisy_unit_sphere(n, 0.003)[1], iterations=1)) for n in (1000, 3000, 10000)]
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

    def test_bad_candidates(self):
        x = torch.rand(50, 3)
        with pytest.raises(ValueError, match="k_candidates entries"):
            auto_k(x, k_candidates=(2, 8))
        with pytest.raises(ValueError, match="at least one size"):
            rpca_denoise(x, "auto", k_candidates=())
        with pytest.raises(TypeError, match="k_candidates must be a sequence"):
            rpca_denoise(x, "auto", k_candidates=16)


class TestEstimates:
    @pytest.mark.parametrize("sigma", [0.002, 0.01, 0.03])
    def test_noise_sigma_on_a_plane(self, sigma):
        """On a noisy plane, sparse (noise below the spacing) to dense (noise above it), within 10 %."""
        g = torch.Generator().manual_seed(0)
        x = plane(20000, generator=g).points
        estimate = float(noise_sigma(x + sigma * torch.randn(x.shape, generator=g)))
        assert abs(estimate / sigma - 1) < 0.1, estimate / sigma

    @pytest.mark.parametrize(("sigma", "searches"), [(0.002, [NOISE_FIRST_SEARCH]), (0.03, [NOISE_FIRST_SEARCH, 128])])
    def test_noise_sigma_narrow_first_search_changes_nothing(self, sigma, searches, monkeypatch):
        """Searching NOISE_FIRST_SEARCH wide first, and wider only where needed, gives one wide search's estimate."""
        g = torch.Generator().manual_seed(0)
        x = plane(20000, generator=g).points
        x = x + sigma * torch.randn(x.shape, generator=g)
        widths = []
        search = selection.knn_points
        monkeypatch.setattr(selection, "knn_points", lambda *a, **kw: widths.append(kw["K"]) or search(*a, **kw))
        narrow_first = noise_sigma(x)
        assert widths == searches  # stops within the first search / needs the wide one (r_128 < 4 sigma)
        monkeypatch.setattr(selection, "NOISE_FIRST_SEARCH", NOISE_SIZES[-1])
        torch.testing.assert_close(noise_sigma(x), narrow_first, rtol=1e-6, atol=0)  # the same neighbours

    def test_median_radii_equal_a_brute_force_reference(self):
        """Each size's median distance to the k-th nearest (the point itself first); past N, at N."""
        x = noisy_unit_sphere(500, 0.01)[1]
        kth = torch.cdist(x, x, compute_mode="donot_use_mm_for_euclid_dist").sort(1).values  # every point a query
        sizes = (8, 16, 96, 600)
        expected = torch.stack([kth[:, min(k, 500) - 1].median() for k in sizes])
        torch.testing.assert_close(selection.median_radii(x, sizes), expected)

    @pytest.mark.parametrize("seed", [0, 1])
    def test_sided_noise_sigma_keeps_pairs_off_a_thin_parts_other_side(self, seed):
        """A closed box 5 sigma thin: noise_sigma pairs across its faces (measured 1.29 and 1.32 sigma for seeds
        0 and 1), the sided estimate does not (1.00 and 1.00)."""
        x, _ = slab(5000, 0.05, torch.Generator().manual_seed(seed), sigma=0.01)
        plain, sided = float(noise_sigma(x)) / 0.01, float(sided_noise_sigma(x)) / 0.01
        assert plain > 1.2, plain
        assert abs(sided - 1) < 0.1, sided
        assert float(sided_noise_sigma(x)) / 0.01 == sided  # deterministic

    @pytest.mark.parametrize("sigma", [0.01, 0.03])
    def test_sided_noise_sigma_of_an_open_surface_is_noise_sigma(self, sigma):
        """A plane is seen from both sides: too few points are voted (under SIDE_VOTED_SHARE in a round), and the
        estimate is noise_sigma's (without that guard it came out 0.76 and 0.77 sigma)."""
        g = torch.Generator().manual_seed(0)
        x = plane(5000, generator=g).points
        x = x + sigma * torch.randn(x.shape, generator=g)
        assert torch.equal(sided_noise_sigma(x), noise_sigma(x))

    @pytest.mark.parametrize("dim", [2, 3])
    def test_sided_noise_sigma_equals_noise_sigma_where_nothing_is_thin(self, dim):
        """On a sphere or a circle, where every ball has one side, both estimates agree (measured within 0.5 %)."""
        g = torch.Generator().manual_seed(0)
        x = torch.randn(5000, dim, generator=g)
        x = x / x.norm(dim=-1, keepdim=True) + 0.01 * torch.randn(5000, dim, generator=g)
        torch.testing.assert_close(sided_noise_sigma(x), noise_sigma(x), rtol=0.02, atol=0)

    def test_sided_noise_sigma_falls_back_to_noise_sigma(self):
        """Outside 2-D and 3-D (no views), and for too few points, it is noise_sigma itself."""
        x = torch.randn(500, 4, generator=torch.Generator().manual_seed(0))
        assert torch.equal(sided_noise_sigma(x), noise_sigma(x))
        assert float(sided_noise_sigma(x[:3, :3])) == 0.0

    def test_trial_noise_is_sided_only_for_clouds_that_are_their_own_crop(self):
        """k="auto" estimates a cloud measured whole by sided_noise_sigma, a cropped one by noise_sigma."""
        crops = torch.stack([thin_plate(seed)[0] for seed in (0, 1)])
        lengths = torch.tensor([5000, 5000])
        sigma = auto.trial_noise(crops, lengths, None, whole=torch.tensor([True, False]))
        torch.testing.assert_close(sigma, torch.stack([sided_noise_sigma(crops[0]), noise_sigma(crops[1])]))
        torch.testing.assert_close(auto.trial_noise(crops, lengths, None), torch.stack(list(map(noise_sigma, crops))))

    def test_noise_sigma_of_a_clean_cloud_is_about_zero(self):
        x = sphere(5000, generator=torch.Generator().manual_seed(0)).points.double()
        assert float(noise_sigma(x)) < 1e-3  # the curvature term alone: about 2e-4 here
        assert float(noise_sigma(x[:3])) == 0.0  # too few points to measure

    def test_recorrupted_halves_carry_independent_noise(self):
        """The identity the choice rests on: with z of the noise's sigma, y1 - x and y2 - x are uncorrelated."""
        g = torch.Generator().manual_seed(1)
        clean = torch.zeros(1, 200000, 3, dtype=torch.float64)
        noisy = clean + 0.01 * torch.randn(clean.shape, generator=g, dtype=torch.float64)
        first, second = recorrupted(noisy, torch.tensor([200000]), torch.tensor([0.01], dtype=torch.float64), 0)
        correlation = torch.corrcoef(torch.stack([(first - clean).reshape(-1), (second - clean).reshape(-1)]))[0, 1]
        assert abs(float(correlation)) < 0.01
        # A cloud's draw does not depend on the batch around it.
        pair = torch.zeros(2, 300, 3, dtype=torch.float64)
        both = recorrupted(pair, torch.tensor([300, 100]), torch.tensor([1.0, 1.0], dtype=torch.float64), 0)[0]
        alone = recorrupted(pair[1:, :100], torch.tensor([100]), torch.tensor([1.0], dtype=torch.float64), 0)[0]
        assert torch.equal(both[1, :100], alone[0]) and torch.equal(both[1, 100:], pair[1, 100:])

    def test_normal_residual_by_hand(self):
        points = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [5.0, 0.0, 0.0]]])
        normals = torch.tensor([[[0.0, 0.0, 1.0]] * 3])
        counted = torch.tensor([[True, True, True]])
        assert normal_residual(points, normals, torch.zeros_like(points), counted).tolist() == [pytest.approx(5 / 3)]
        assert normal_residual(points, normals, torch.zeros_like(points), ~counted).isnan().all()

    def test_the_estimate_ranks_settings_as_the_truth_does(self):
        """Without the clean points, the recorrupted error orders three sizes as the true error does."""
        clean, x = noisy_unit_sphere(3000, 0.02, dtype=torch.float64)
        sizes = (8, 24, 96)
        true = [float((rpca_denoise(x, k).points.norm(dim=-1) - 1).square().mean()) for k in sizes]
        counted, lengths = torch.ones(1, 3000, dtype=torch.bool), torch.tensor([3000])
        draws = [recorrupted(x[None], lengths, noise_sigma(x)[None], draw) for draw in range(RECORRUPTION_DRAWS)]
        trials = [_TrialDraw(*draw, lengths, counted, DenoisePlan.validated(k=sizes[-1])) for draw in draws]
        estimated = [float(torch.stack([t.errors(k, [1]) for t in trials]).mean()) for k in sizes]
        assert sorted(range(3), key=true.__getitem__) == sorted(range(3), key=estimated.__getitem__), (true, estimated)

    @pytest.mark.parametrize(
        "options",
        [
            {},
            {"bias_correction": False},
            {"bias_correction": "auto"},
            {"recompute_knn": False},
            {"params": FilterParams(bias=0.5, steps=[1.0, 0.7, 0.5])},
            {"sharpness_angle": 20.0},
        ],
        ids=["paper", "no-correction", "auto-correction", "one-search", "steps", "sharp"],
    )
    def test_shared_trials_equal_separate_runs(self, options):
        """One chain of passes scores every pass count, at every size, as separate runs of the filter would."""
        _, quiet = noisy_unit_sphere(1200, 0.01, seed=4)
        _, loud = noisy_unit_sphere(900, 0.03, seed=5)
        x = torch.zeros(2, 1200, 3)
        x[0], x[1, :900] = quiet, loud
        lengths = torch.tensor([1200, 900])
        counted = torch.arange(1200) < lengths[:, None]
        first, second = recorrupted(x, lengths, torch.tensor([0.01, 0.03]), 0)
        draw = _TrialDraw(first, second, lengths, counted, DenoisePlan.validated(**options, k=48, iterations=3))
        for k in (8, 24, 48):
            shared = draw.errors(k, [1, 2, 3])
            for row, count in enumerate((1, 2, 3)):
                params = options.get("params", FilterParams())
                steps = None if params.steps is None else params.steps[:count]  # one step per pass
                run = DenoisePlan.validated(
                    **{**options, "params": params._replace(steps=steps)}, k=k, iterations=count
                )
                alone = normal_residual(*_denoise_padded(first, lengths, run, final=False), second, counted)
                assert torch.equal(shared[row], alone), (k, count, shared[row], alone)

    def test_least_within_by_hand(self):
        """At tolerance 0 the least error wins; with a tolerance, the least smoothing near it (fewer passes,
        then the smaller size); a trial a cloud no longer chooses from, or an error NaN, never counts."""
        sigma = torch.tensor([1.0, 1.0, 1.0])
        yes, no = torch.tensor([True, True, True]), torch.tensor([True, False, True])
        nan = float("nan")
        tried = [  # (count, k, error (B,), choosing (B,)) in the order tried: sizes, then counts per size
            (1, 8, torch.tensor([5.0, 2.0, nan]), yes),
            (2, 8, torch.tensor([4.0, 3.0, nan]), yes),
            (1, 16, torch.tensor([4.3, 1.0, nan]), no),
            (2, 16, torch.tensor([4.2, 2.5, nan]), yes),
        ]
        nothing = float(selection.identity_error(sigma[:1]))  # 6.25 at alpha = 0.5
        sizes, passes = _least_within(tried, (1, 2), sigma, 0.0, 8)
        assert sizes.tolist() == [8, 8, 8] and passes.tolist() == [2, 1, 1]
        sizes, passes = _least_within(tried, (1, 2), sigma, 0.5 / nothing, 8)
        assert sizes.tolist() == [16, 8, 8] and passes.tolist() == [1, 1, 1]  # cloud 0: 4.3 within 0.5 of 4.0
        sizes, passes = _least_within(tried, (1, 2), sigma, 1.0 / nothing, 8)
        assert sizes.tolist() == [8, 8, 8] and passes.tolist() == [1, 1, 1]  # cloud 0: 5.0 within 1 of 4.0

    def test_ladder_counts_rises_only_where_the_neighbourhood_outgrows_the_noise(self):
        """A dip and two rises in balls narrower than NOISE_RADIUS sigma settle nothing; the same past it do."""
        sigma = torch.tensor([0.01, 0.01])
        nothing = float(selection.identity_error(sigma)[0])
        ladder = _Ladder(sigma)
        narrow, wide = torch.tensor([0.02, 0.05]), torch.tensor([0.05, 0.05])  # NOISE_RADIUS sigma is 0.04
        for error in (0.97, 0.94, 0.975, 0.974):  # the dip at the second size, as on a dense cloud at 3 %
            ladder.step(torch.full((2,), error * nothing), narrow)
        assert ladder.settled.tolist() == [False, True]
        ladder.step(torch.full((2,), 0.9 * nothing), wide)
        ladder.step(torch.full((2,), 0.95 * nothing), wide)
        ladder.step(torch.full((2,), 0.96 * nothing), wide)
        assert ladder.settled.tolist() == [True, True]

    def test_each_variant_takes_its_own_tolerance(self, monkeypatch):
        """AUTO_TOLERANCE governs the paper's filter and SHARP_TOLERANCE the sharp variant: a tolerance that
        takes in every trial leaves the first (the smallest size, one pass), the other variant's choice as it was."""
        _, noisy = noisy_unit_sphere(1500, 0.03)
        sharp = {"iterations": 2, "sharpness_angle": 20.0}
        before = auto_k(noisy), auto_k(noisy, **sharp)
        assert before[0] > AUTO_K_CANDIDATES[0] and before[1] > AUTO_K_CANDIDATES[0]
        monkeypatch.setattr(auto, "AUTO_TOLERANCE", 1e9)
        assert auto_k(noisy) == AUTO_K_CANDIDATES[0] and auto_k(noisy, **sharp) == before[1]
        monkeypatch.setattr(auto, "AUTO_TOLERANCE", 0.0)
        monkeypatch.setattr(auto, "SHARP_TOLERANCE", 1e9)
        assert auto_k(noisy, **sharp) == AUTO_K_CANDIDATES[0]

    def test_crop_of_a_large_cloud(self):
        x = torch.rand(CROP_PATCHES * CROP_PATCH_POINTS + 1000, 3, generator=torch.Generator().manual_seed(0))
        index, core = crop(x)
        assert len(index.unique()) == len(index) <= CROP_PATCHES * CROP_PATCH_POINTS
        assert 0 < int(core.sum()) <= CROP_PATCHES * CROP_PATCH_POINTS // CROP_CORE_SHARE
        small = x[:5000]
        index, core = crop(small)
        assert torch.equal(index, torch.arange(5000)) and bool(core.all())


class TestKnownNoise:
    """noise=: k="auto" scores its trials with a sigma the user knows instead of estimating it."""

    def test_the_estimate_given_changes_nothing(self):
        x = noisy_unit_sphere(5000, 0.02)[1]
        estimate = float(sided_noise_sigma(x.to(compute_dtype(x.dtype))))  # the whole cloud is its own crop
        assert torch.equal(RPCADenoiser.preset("auto")(x), RPCADenoiser.preset("auto", noise=estimate)(x))

    def test_a_thin_plate_given_its_noise_keeps_both_sheets(self):
        """Two sheets 3 sigma apart read as one sheet of 1.28 sigma (noise_sigma: 1.77); the known sigma keeps
        them apart (measured: 1.18x the paper's error with the estimate, 2.36x with noise_sigma's, 1.00x
        given sigma; k 32 against 24)."""
        sigma = 0.01
        x, error = thin_plate(sigma=sigma)
        paper = error(rpca_denoise(x).points)
        estimated = error(RPCADenoiser.preset("auto")(x))
        given = error(RPCADenoiser.preset("auto", noise=sigma)(x))
        assert given < 1.1 * paper and given < 0.9 * estimated, (given, paper, estimated)
        assert estimated < 1.4 * paper, (estimated, paper)
        assert int(auto_k(x, iterations="auto", noise=sigma)) < int(auto_k(x, iterations="auto"))

    def test_one_per_cloud_of_a_batch(self):
        """A sequence gives each cloud its own sigma: the batch equals each cloud alone with its own."""
        clouds = [noisy_unit_sphere(1500, 0.01, seed=1)[1], 3.0 * noisy_unit_sphere(1000, 0.03, seed=2)[1]]
        noise = (0.01, 0.09)
        padded, lengths = torch.nn.utils.rnn.pad_sequence(clouds, batch_first=True), torch.tensor([1500, 1000])
        batch = rpca_denoise(padded, "auto", lengths, noise=noise).points
        for cloud, sigma, out, n in zip(clouds, noise, batch, lengths, strict=True):
            torch.testing.assert_close(out[:n], rpca_denoise(cloud, "auto", noise=sigma).points)
        as_tensor = rpca_denoise(padded, "auto", lengths, noise=torch.tensor(noise)).points
        assert torch.equal(as_tensor, batch)
        with pytest.raises(ValueError, match="3 sigmas for a batch of 2 clouds"):
            rpca_denoise(padded, "auto", lengths, noise=(0.01, 0.02, 0.03))

    def test_it_is_what_the_log_reports(self, caplog):
        with caplog.at_level(logging.INFO, logger="rpca_torch"):
            rpca_denoise(noisy_unit_sphere(2000, 0.01)[1], "auto", noise=0.0123)
        assert [r.decision.noise for r in caplog.records] == [pytest.approx(0.0123)]

    @pytest.mark.parametrize(
        "options, error, match",
        [
            ({"k": 16, "noise": 0.01}, ValueError, "needs k='auto', got k=16"),
            ({"k": "adaptive", "noise": 0.01}, ValueError, "needs k='auto'"),
            ({"k": "auto", "noise": 0.0}, ValueError, "> 0"),
            ({"k": "auto", "noise": float("nan")}, ValueError, "> 0"),
            ({"k": "auto", "noise": True}, TypeError, "a number"),
            ({"k": "auto", "noise": "0.01"}, TypeError, "a number"),
            ({"k": "auto", "noise": torch.tensor(0.01)}, TypeError, "a number"),
            ({"k": "auto", "noise": [0.01, -1.0]}, ValueError, "> 0"),
        ],
    )
    def test_bad_noise(self, options, error, match):
        with pytest.raises(error, match=match):
            rpca_denoise(noisy_unit_sphere(100, 0.01)[1], **options)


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
        assert auto_k(torch.zeros(0, 5, 3), torch.zeros(0, dtype=torch.long)).shape == (0,)  # a batch of no clouds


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
        """iterations="auto": one pass at low noise, two where the noise is high and the cloud dense."""
        with caplog.at_level(logging.INFO, logger="rpca_torch"):
            rpca_denoise(noisy_unit_sphere(5000, 0.002)[1], "auto", iterations="auto")
            rpca_denoise(noisy_unit_sphere(50000, 0.03)[1], "auto", iterations="auto")
        quiet, loud = [r.getMessage() for r in caplog.records]
        assert ", 1 pass(es)" in quiet and ", 1 pass(es)" not in loud, (quiet, loud)

    def test_module_repr_and_settings(self):
        auto = RPCADenoiser.preset("auto")
        assert repr(auto).startswith("RPCADenoiser(k='auto',") and "iterations='auto'" in repr(auto)
        assert RPCADenoiser(k="auto", k_candidates=(16, 8)).k_candidates == (8, 16)
