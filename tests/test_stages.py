import pytest
import torch

from rpca_torch.batching import gather_centred
from rpca_torch.linalg import vector_length, weighted_mean_cov
from rpca_torch.stages import WEIGHT_FLOOR, feature_shift, robust_weights, shrink_back


def test_weighted_mean_cov_matches_explicit_sum(generator):
    points = torch.randn(5, 7, 3, generator=generator, dtype=torch.float64)
    weights = torch.rand(5, 7, generator=generator, dtype=torch.float64)
    weights = weights / weights.sum(-1, keepdim=True)
    mean, cov = weighted_mean_cov(points, weights)
    for b in range(5):
        mu = sum(w * p for w, p in zip(weights[b], points[b], strict=True))
        c = sum(w * torch.outer(p - mu, p - mu) for w, p in zip(weights[b], points[b], strict=True))
        torch.testing.assert_close(mean[b], mu)
        torch.testing.assert_close(cov[b], c)


def test_covariance_is_accurate_far_from_the_origin_in_float32(generator):
    points = (torch.randn(50, 16, 3, generator=generator) * 1e-2 + 1e3).float()
    weights = torch.full((50, 16), 1 / 16)
    _, cov32 = weighted_mean_cov(points, weights)
    _, cov64 = weighted_mean_cov(points.double(), weights.double())  # same quantised input, exact arithmetic
    # centring on the weighted mean keeps float32 near its own precision; E[xx^T] - mu mu^T would
    # lose everything here (1e6 cancelling down to 1e-4)
    assert (cov32.double() - cov64).abs().max() < 1e-3 * cov64.abs().max()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_vector_length_is_vector_norm_with_a_zero_gradient_at_zero(generator, dtype):
    v = torch.randn(1000, 3, generator=generator, dtype=dtype) * torch.logspace(-15, 15, 1000, dtype=dtype)[:, None]
    v[:3] = 0.0
    torch.testing.assert_close(
        vector_length(v), torch.linalg.vector_norm(v, dim=-1), rtol=4 * torch.finfo(dtype).eps, atol=0
    )
    ours, theirs = v.clone().requires_grad_(), v.clone().requires_grad_()
    vector_length(ours).sum().backward()
    torch.linalg.vector_norm(theirs, dim=-1).sum().backward()
    assert torch.equal(ours.grad[:3], torch.zeros(3, 3, dtype=dtype))
    torch.testing.assert_close(ours.grad, theirs.grad)


@pytest.mark.parametrize("complete", [True, False])
def test_gathered_coordinates_are_contiguous_and_centred(generator, complete):
    points = torch.randn(50, 3, generator=generator)
    neighbours = torch.randint(0, 50, (20, 6), generator=generator)
    if not complete:
        neighbours[:, 4:] = -1
    mask, gathered, mean, centred = gather_centred(points, neighbours, complete)
    real = torch.ones_like(neighbours, dtype=torch.bool) if complete else neighbours >= 0
    expected_mean = (points[neighbours.clamp(min=0)] * real[..., None]).sum(1) / real.sum(1, keepdim=True)
    torch.testing.assert_close(mean, expected_mean)
    torch.testing.assert_close(centred, (points[neighbours.clamp(min=0)] - expected_mean[:, None]) * real[..., None])
    assert all(centred[..., d].is_contiguous() for d in range(3))  # the statistics' fast path


class TestRobustWeights:
    def test_inverse_distance(self):
        centred = torch.tensor([[1.0, 0.0], [0.0, 2.0], [-4.0, 0.0]])
        w = robust_weights(centred, torch.ones(3, dtype=torch.bool), "inverse")
        expected = torch.tensor([1.0, 0.5, 0.25]) / 1.75
        torch.testing.assert_close(w, expected)

    def test_mask_excludes_and_renormalises(self):
        centred = torch.tensor([[1.0, 0.0], [0.0, 2.0], [9.0, 9.0]])
        w = robust_weights(centred, torch.tensor([True, True, False]), "inverse")
        torch.testing.assert_close(w, torch.tensor([2 / 3, 1 / 3, 0.0]))
        u = robust_weights(centred, torch.tensor([True, True, False]), "uniform")
        torch.testing.assert_close(u, torch.tensor([0.5, 0.5, 0.0]))

    def test_point_at_the_mean_gets_a_finite_bounded_weight(self):
        centred = torch.tensor([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0]])
        w = robust_weights(centred, torch.ones(3, dtype=torch.bool), "inverse")
        floor = WEIGHT_FLOOR * 2 / 3
        torch.testing.assert_close(w, torch.tensor([1 / floor, 1.0, 1.0]) / (1 / floor + 2))

    def test_identical_points_get_equal_weights(self):
        w = robust_weights(torch.zeros(4, 3), torch.ones(4, dtype=torch.bool), "inverse")
        torch.testing.assert_close(w, torch.full((4,), 0.25))

    @pytest.mark.parametrize("scale", [1e-15, 1e15])
    def test_scale_free(self, generator, scale):
        centred = torch.randn(10, 3, generator=generator)
        mask = torch.ones(10, dtype=torch.bool)
        centred[0] = 0.0
        torch.testing.assert_close(
            robust_weights(centred * scale, mask, "inverse"), robust_weights(centred, mask, "inverse")
        )


def test_feature_shift_lands_on_the_plane_through_the_plain_mean():
    n = torch.tensor([0.0, 0.0, 1.0])
    pw = torch.tensor([0.3, -0.2, 0.5])  # relative to m
    torch.testing.assert_close(feature_shift(pw, n), torch.tensor([0.3, -0.2, 0.0]))


def test_shrink_back_projects_onto_the_tangent_plane():
    n = torch.tensor([0.0, 1.0])
    p, fitted = torch.tensor([2.0, 3.0]), torch.tensor([0.5, 1.0])
    torch.testing.assert_close(shrink_back(p, fitted, n), torch.tensor([2.0, 1.0]))
