"""The sharp variant (sharpness_angle, preset("sharp")): its stages against naive loops, its limit
that is the paper's eq. 6-9, what it does to a cube's edges, and the layouts, gradients and errors."""

import math

import pytest
import torch

from rpca_torch import RPCADenoiser, rpca_denoise
from rpca_torch.data import cube
from rpca_torch.stages import (
    best_plane,
    feature_shift,
    filtered_normal,
    normal_agreement,
    planes_projection,
    shrink_back,
)

ANGLE = 20.0


def unit(v):
    return v / v.norm(dim=-1, keepdim=True)


def psi_by_hand(n, m, angle):
    return math.exp(-(((1 - abs(float(n @ m))) / (1 - math.cos(math.radians(angle)))) ** 2))


class TestStages:
    def test_agreement_by_hand(self, generator):
        normal = unit(torch.randn(5, 3, generator=generator, dtype=torch.float64))
        near = unit(torch.randn(5, 7, 3, generator=generator, dtype=torch.float64))
        mask = torch.rand(5, 7, generator=generator) > 0.3
        psi, signs = normal_agreement(normal, near, mask, ANGLE)
        for i in range(5):
            for j in range(7):
                want = psi_by_hand(normal[i], near[i, j], ANGLE) if mask[i, j] else 0.0
                assert float(psi[i, j]) == pytest.approx(want, rel=1e-12, abs=1e-300)
                assert float(signs[i, j]) == (1.0 if float(normal[i] @ near[i, j]) >= 0 else -1.0)

    def test_agreement_is_sign_blind_and_exp_minus_one_at_the_angle(self):
        n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        tilted = torch.tensor([math.sin(math.radians(ANGLE)), 0.0, math.cos(math.radians(ANGLE))], dtype=torch.float64)
        psi, signs = normal_agreement(n, torch.stack([n, -n, tilted]), None, ANGLE)
        assert psi.tolist() == pytest.approx([1.0, 1.0, math.exp(-1)])
        assert signs.tolist() == [1.0, -1.0, 1.0]
        # A right angle (a cube's edge) drops out entirely, even in float64.
        assert float(normal_agreement(n, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64), None, ANGLE)[0]) < 1e-100

    def test_unknown_normal_agrees_with_nothing(self):
        near = torch.eye(3, dtype=torch.float64)[None]
        psi, _ = normal_agreement(torch.zeros(1, 3, dtype=torch.float64), near, None, ANGLE)
        assert psi.abs().max() == 0
        assert filtered_normal(near, psi, torch.ones_like(psi)).abs().max() == 0
        point = torch.rand(1, 3, dtype=torch.float64)
        assert torch.equal(planes_projection(point, torch.rand(1, 3, 3, dtype=torch.float64), near, psi), point)

    def test_filtered_normal_by_hand(self, generator):
        near = unit(torch.randn(4, 6, 3, generator=generator, dtype=torch.float64))
        psi = torch.rand(4, 6, generator=generator, dtype=torch.float64)
        signs = torch.where(torch.rand(4, 6, generator=generator) > 0.5, 1.0, -1.0).double()
        got = filtered_normal(near, psi, signs)
        for i in range(4):
            total = sum(psi[i, j] * signs[i, j] * near[i, j] for j in range(6))
            assert torch.allclose(got[i], total / total.norm())

    def test_projection_by_hand(self, generator):
        point = torch.randn(4, 3, generator=generator, dtype=torch.float64)
        near = torch.randn(4, 6, 3, generator=generator, dtype=torch.float64)
        normals = unit(torch.randn(4, 6, 3, generator=generator, dtype=torch.float64))
        psi = torch.rand(4, 6, generator=generator, dtype=torch.float64)
        got = planes_projection(point, near, normals, psi)
        for i in range(4):
            move = sum(psi[i, j] * float((near[i, j] - point[i]) @ normals[i, j]) * normals[i, j] for j in range(6))
            assert torch.allclose(got[i], point[i] + move / psi[i].sum())

    def test_best_plane_by_hand(self, generator):
        point = torch.randn(6, 3, generator=generator, dtype=torch.float64)
        centres = torch.randn(6, 8, 3, generator=generator, dtype=torch.float64)
        normals = unit(torch.randn(6, 8, 3, generator=generator, dtype=torch.float64))
        normals[0, 2] = 0.0  # a fit with no extent
        variances = torch.rand(6, 8, generator=generator, dtype=torch.float64)
        mask = torch.rand(6, 8, generator=generator) > 0.3
        mask[1] = False
        got = best_plane(point, centres, normals, variances, mask, 0.5)
        for i in range(6):
            scores = [
                float(variances[i, j] + 0.5 * ((point[i] - centres[i, j]) @ normals[i, j]) ** 2)
                if mask[i, j] and normals[i, j].abs().max() > 0
                else math.inf
                for j in range(8)
            ]
            want = normals[i, scores.index(min(scores))] if min(scores) < math.inf else torch.zeros(3).double()
            assert torch.equal(got[i], want)

    def test_best_plane_prefers_the_plane_through_the_point(self):
        """Of two equally flat fits, the one whose plane passes through p wins; of two through p, the flatter."""
        point = torch.zeros(3, dtype=torch.float64)
        centres = torch.tensor([[0.0, 0.0, 0.3], [0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], dtype=torch.float64)
        normals = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
        flat = torch.tensor([0.01, 0.01, 0.01], dtype=torch.float64)
        assert best_plane(point, centres, normals, flat, None, 0.5).tolist() == [0.0, 1.0, 0.0]
        rough = torch.tensor([0.01, 0.02, 0.0], dtype=torch.float64)
        assert best_plane(point, centres, normals, rough, None, 0.5).tolist() == [1.0, 0.0, 0.0]

    def test_one_shared_normal_is_the_papers_shift_and_shrink(self, generator):
        """With every neighbour's normal the point's own and psi = 1, the projection is eq. 6-9."""
        near = torch.randn(5, 9, 3, generator=generator, dtype=torch.float64)
        mean = near.mean(1)
        centred = near - mean[:, None]
        normal = unit(torch.randn(5, 3, generator=generator, dtype=torch.float64))
        weighted = centred[:, 3] * 0.3  # any p_w: the shift puts p' on the plane through m
        paper = mean + shrink_back(centred[:, 0], feature_shift(weighted, normal), normal)
        ours = planes_projection(
            near[:, 0], near, normal[:, None].expand(-1, 9, -1), torch.ones(5, 9, dtype=torch.float64)
        )
        assert torch.allclose(ours, paper)


def noisy_cube(n, sigma, seed=0):
    g = torch.Generator().manual_seed(seed)
    shape = cube(n, half_size=0.5, generator=g)
    return shape, shape.points + sigma * torch.randn(shape.points.shape, generator=g)


def near_edges(points, half_size=0.5, band=0.05):
    """(N,) True within ``band`` of an edge of the cube: two coordinates at the faces."""
    return ((half_size - points.abs()) < band).sum(-1) >= 2


@pytest.fixture(scope="module")
def sharp_cube():
    """A noisy cube (12K points, sigma 0.01 of half size 0.5) and preset("sharp")'s result on it."""
    shape, noisy = noisy_cube(12_000, 0.01)
    return shape, noisy, RPCADenoiser.preset("sharp", return_normals=True)(noisy)


class TestCube:
    def test_sharpens_a_noisy_cube(self):
        """Near the edges the sharp preset ends at most 0.6 times as far from the cube as
        preset("auto") and the paper's defaults, and no farther over all points."""
        shape, noisy = noisy_cube(12_000, 0.01)
        edge = near_edges(shape.points)
        errors = {}
        for name in ("paper", "auto", "sharp"):
            d = shape.distance(RPCADenoiser.preset(name)(noisy)).square()
            errors[name] = (float(d.mean()), float(d[edge].mean()))
        for other in ("paper", "auto"):
            assert errors["sharp"][1] < 0.6 * errors[other][1], errors
            assert errors["sharp"][0] < errors[other][0], errors

    @pytest.mark.parametrize("sampling", ["uniform", "Poisson-disk"])
    def test_noiseless_cube_is_a_fixed_point(self, sampling):
        """preset("sharp") returns a noiseless cube unchanged, edges and corners included: the noise
        scale there is the smallest fit residual within SHARP_VARIANCE_RINGS rings, 0 on a cube."""
        if sampling == "uniform":
            points = noisy_cube(12_000, 0.0)[0].points
        else:
            from rpca_torch.data.mesh import Mesh, sample_mesh

            corners = torch.tensor(
                [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=torch.float64
            )
            quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
            faces = torch.tensor([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
            points = sample_mesh(Mesh(corners, faces), 12_000, method="poisson", seed=0)[0].float()
        out = RPCADenoiser.preset("sharp")(points)
        assert float((out - points).abs().max()) < 1e-6

    def test_face_normals_on_faces(self, sharp_cube):
        shape, noisy, res = sharp_cube
        inside = ~near_edges(shape.points, band=0.15)
        cos = (res.normals[inside] * shape.normals[inside]).sum(-1).abs()
        assert float(torch.rad2deg(torch.acos(cos.clamp(max=1))).median()) < 3.0

    def test_normals_near_edges_follow_the_faces(self, sharp_cube):
        """Near the edges the returned normals (re-estimated on the output, each point taking its
        best neighbouring plane) err at most half as much as plain PCA's, against the normal of the
        face nearest each output point."""
        shape, noisy, res = sharp_cube
        pca = rpca_denoise(noisy, k=16, weighting="uniform", shift=False, bias_correction=False)

        def edge_error(points, normals):
            axis = points.abs().argmax(-1)
            face = torch.nn.functional.one_hot(axis, 3).to(normals.dtype)
            cos = (normals * face).sum(-1).abs().clamp(max=1)
            return float(torch.rad2deg(torch.acos(cos))[near_edges(shape.points)].mean())

        assert edge_error(res.points, res.normals) < 0.5 * edge_error(pca.points, pca.normals)

    def test_square_in_2d_keeps_its_corners(self):
        """The paper's 2-D curves: a noisy square's corner points end nearer the square than with
        the paper's filter at the same k, and than with preset("auto")."""
        g = torch.Generator().manual_seed(0)
        t = torch.rand(4000, generator=g) * 4
        side, u = t.floor().long(), (t % 1) * 2 - 1
        one = torch.ones_like(u)
        sides = torch.stack(
            [
                torch.stack([u, one], -1),
                torch.stack([one, -u], -1),
                torch.stack([-u, -one], -1),
                torch.stack([-one, u], -1),
            ],
            1,
        )
        clean = sides[torch.arange(4000), side]
        noisy = clean + 0.005 * torch.randn(clean.shape, generator=g)

        def corner_error(points):
            excess = points.abs() - 1
            distance = (excess.clamp(min=0).norm(dim=-1) + excess.amax(-1).clamp(max=0)).abs()
            return float(distance[((1 - clean.abs()) < 0.05).all(-1)].square().mean())

        assert corner_error(rpca_denoise(noisy, k=16, iterations=2, sharpness_angle=ANGLE).points) < 0.6 * corner_error(
            rpca_denoise(noisy, k=16).points
        )
        # 0.70x: preset("auto") smooths the corners less since its tolerance (0.51x before, docs/auto_k.md)
        assert corner_error(RPCADenoiser.preset("sharp")(noisy)) < 0.8 * corner_error(
            RPCADenoiser.preset("auto")(noisy)
        )


def same_lines(a, b):
    """Unit normals (N, D) along the same lines (an eigenvector's sign is its own), zero in the same rows.

    All but 0.5 % of the rows: a float32 rounding that differs between layouts may break a near-tie
    of best_plane's scores in another CPU's kernels, which changes that point's normal (measured
    here: no row differs).
    """
    known = a.abs().amax(-1) > 0
    aligned = (a * b).sum(-1).abs() > 1 - 1e-5
    return torch.equal(known, b.abs().amax(-1) > 0) and float((aligned != known).float().mean()) <= 0.005


class TestLayouts:
    def test_padded_and_packed_batches_match_single_clouds(self):
        clouds = [noisy_cube(n, 0.01, seed)[1] for n, seed in ((900, 1), (700, 2))]
        options = dict(k=12, iterations=2, sharpness_angle=ANGLE)
        alone = [rpca_denoise(c, **options) for c in clouds]
        padded = torch.zeros(2, 900, 3)
        padded[0], padded[1, :700] = clouds
        out = rpca_denoise(padded, lengths=torch.tensor([900, 700]), **options)
        packed = rpca_denoise(torch.cat(clouds), batch=torch.repeat_interleave(torch.tensor([900, 700])), **options)
        for i, n in enumerate((900, 700)):
            assert torch.allclose(out.points[i, :n], alone[i].points, atol=1e-6)
            assert same_lines(out.normals[i, :n], alone[i].normals)
        assert torch.allclose(packed.points, torch.cat([a.points for a in alone]), atol=1e-6)
        assert same_lines(packed.normals, torch.cat([a.normals for a in alone]))
        assert torch.equal(out.points[1, 700:], padded[1, 700:])
        assert out.normals[1, 700:].abs().max() == 0

    def test_clouds_too_small_to_filter_pass_through(self):
        """A batch whose every cloud has fewer than D points comes back unchanged, with zero normals."""
        padded = torch.rand(2, 5, 3)
        res = rpca_denoise(padded, lengths=torch.tensor([2, 1]), k=8, sharpness_angle=ANGLE)
        assert torch.equal(res.points, padded)
        assert res.normals.abs().max() == 0
        lone = rpca_denoise(padded[0, :2], k=8, sharpness_angle=ANGLE)
        assert torch.equal(lone.points, padded[0, :2]) and lone.normals.abs().max() == 0

    def test_chunk_size_does_not_change_the_result(self):
        _, noisy = noisy_cube(1500, 0.01)
        whole = rpca_denoise(noisy, k=12, sharpness_angle=ANGLE)
        chunked = rpca_denoise(noisy, k=12, sharpness_angle=ANGLE, chunk_size=97)
        assert torch.allclose(chunked.points, whole.points, atol=1e-6)
        assert same_lines(chunked.normals, whole.normals)

    def test_noncontiguous_input(self):
        _, noisy = noisy_cube(800, 0.01)
        wide = torch.stack([noisy, noisy], -1)[..., 0]
        assert not wide.is_contiguous()
        assert torch.allclose(
            rpca_denoise(wide, k=12, sharpness_angle=ANGLE).points,
            rpca_denoise(noisy, k=12, sharpness_angle=ANGLE).points,
        )


def test_gradcheck(generator):
    x = torch.rand(30, 3, generator=generator, dtype=torch.float64)
    x[:, 2] *= 0.2

    direction = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)

    def loss(points):
        res = rpca_denoise(points, k=6, sharpness_angle=30.0)
        return res.points.square().sum() + (res.normals @ direction).square().sum()

    assert torch.autograd.gradcheck(loss, (x.requires_grad_(),))


class TestOptions:
    @pytest.mark.parametrize("angle", [0.0, 90.0, -5.0, float("nan")])
    def test_angle_out_of_range(self, angle):
        with pytest.raises(ValueError, match="sharpness_angle must be in"):
            rpca_denoise(torch.rand(50, 3), k=8, sharpness_angle=angle)

    @pytest.mark.parametrize("angle", ["20", True, torch.tensor(20.0)])
    def test_angle_type(self, angle):
        with pytest.raises(TypeError, match="sharpness_angle must be None or a number"):
            rpca_denoise(torch.rand(50, 3), k=8, sharpness_angle=angle)

    @pytest.mark.parametrize("switch", [{"shift": False}, {"shrink": False}])
    def test_needs_the_papers_shift_and_shrink(self, switch):
        with pytest.raises(ValueError, match="replaces the shift and the shrinkage prevention"):
            rpca_denoise(torch.rand(50, 3), k=8, sharpness_angle=ANGLE, **switch)

    def test_not_learnable(self):
        with pytest.raises(ValueError, match="which sharpness_angle replaces"):
            RPCADenoiser(sharpness_angle=ANGLE, learnable=True)

    def test_preset(self):
        module = RPCADenoiser.preset("sharp")
        assert module.sharpness_angle == ANGLE and module.k == "auto" and module.iterations == 2
        assert "sharpness_angle=20.0" in repr(module)
        assert "sharpness_angle" not in repr(RPCADenoiser())
