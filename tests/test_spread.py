"""spread: tangential repulsion after the filter, which evens out the output's spacing."""

import math

import pytest
import torch

from rpca_torch import rpca_denoise, rpca_denoise_tiled
from rpca_torch.neighbors import knn
from rpca_torch.stages import spread_step


def _spacing_variation(x: torch.Tensor) -> float:
    """Coefficient of variation of each point's distance to its nearest neighbour (x (N, D))."""
    nearest = (x - x[knn(x, 2)[:, 1]]).norm(dim=1)
    return float(nearest.std() / nearest.mean())


def _naive_spread_step(point, neighbours, normal, width):
    """spread_step for one point, written as its docstring says, loop by loop."""
    k = len(neighbours)
    push = sum(math.exp(-float((point - q).square().sum()) / width**2) * (point - q) for q in neighbours) / k
    push = push - float(push @ normal) * normal

    def mean_height(at):
        weights, heights = [], []
        for q in neighbours:
            height = float((q - point) @ normal)
            offset = (q - point) - height * normal
            weights.append(math.exp(-float((offset - at).square().sum()) / width**2))
            heights.append(height)
        return sum(w * h for w, h in zip(weights, heights, strict=True)) / sum(weights)

    return point + push + (mean_height(push) - mean_height(torch.zeros_like(push))) * normal


def _neighbourhoods(generator, m: int, k: int):
    """m random points (m, 3), k neighbours each about 0.3 away (m, k, 3), unit normals (m, 3), widths 0.4 (m,)."""
    points = torch.randn(m, 3, generator=generator, dtype=torch.float64)
    neighbours = points[:, None] + 0.3 * torch.randn(m, k, 3, generator=generator, dtype=torch.float64)
    normals = torch.nn.functional.normalize(torch.randn(m, 3, generator=generator, dtype=torch.float64), dim=-1)
    return points, neighbours, normals, torch.full((m,), 0.4, dtype=torch.float64)


def test_spread_step_matches_a_naive_loop(generator):
    points, neighbours, normals, width = _neighbourhoods(generator, 6, 8)
    moved = spread_step(points, neighbours, normals, width, None)
    for i in range(6):
        torch.testing.assert_close(moved[i], _naive_spread_step(points[i], neighbours[i], normals[i], 0.4))


def test_masked_neighbours_do_not_count(generator):
    points, neighbours, normals, width = _neighbourhoods(generator, 4, 8)
    mask = torch.ones(4, 8, dtype=torch.bool)
    mask[:, 5:] = False
    far = neighbours.clone()
    far[:, 5:] = 1e3  # what the masked slots hold must not matter
    torch.testing.assert_close(
        spread_step(points, far, normals, width, mask), spread_step(points, neighbours[:, :5], normals, width, None)
    )


def test_a_point_far_from_all_its_neighbours_and_one_without_normal_stay_put(generator):
    points = torch.zeros(2, 3, dtype=torch.float64)
    neighbours = torch.randn(2, 8, 3, generator=generator, dtype=torch.float64)
    neighbours[0] += 100.0  # an outlier: its neighbours lie far beyond the kernel
    normals = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    width = torch.full((2,), 0.5, dtype=torch.float64)
    torch.testing.assert_close(spread_step(points, neighbours, normals, width, None), points, atol=1e-12, rtol=0)


def test_points_of_a_plane_stay_in_it_and_even_out(generator):
    xy = torch.rand(2000, 2, generator=generator, dtype=torch.float64)  # uniform: clumps and gaps
    plane = torch.cat([xy, torch.zeros(2000, 1, dtype=torch.float64)], 1)
    before, after = rpca_denoise(plane, 16).points, rpca_denoise(plane, 16, spread=6).points
    assert after[:, 2].abs().max() < 1e-12
    # measured 0.52-0.55 -> 0.29-0.31 on four seeds
    assert _spacing_variation(after) < 0.65 * _spacing_variation(before)


def test_points_of_a_sphere_follow_it_rather_than_their_tangent_planes(generator):
    sphere = torch.nn.functional.normalize(torch.randn(4000, 3, generator=generator, dtype=torch.float64), dim=-1)
    before, after = rpca_denoise(sphere, 16).points, rpca_denoise(sphere, 16, spread=6).points
    move = (after - before).norm(dim=1)
    added = (after.norm(dim=1) - 1).abs().mean() - (before.norm(dim=1) - 1).abs().mean()
    # a move within the tangent plane would leave the unit sphere by about |move|^2 / 2 (mean 8.4e-5 to 9.0e-5 on
    # four seeds); following the neighbours' heights it adds 2.5e-5 to 3.4e-5
    assert added < 0.5 * (move.square() / 2).mean()
    assert _spacing_variation(after) < 0.65 * _spacing_variation(before)


def test_a_padded_batch_and_packed_clouds_equal_each_cloud_alone(generator):
    clouds = [
        torch.rand(n, 3, generator=generator, dtype=torch.float64) * torch.tensor([1.0, 1.0, 0.1]) for n in (300, 200)
    ]
    alone = [rpca_denoise(c, 12, spread=3).points for c in clouds]
    padded = torch.zeros(2, 300, 3, dtype=torch.float64)
    padded[0], padded[1, :200] = clouds
    out = rpca_denoise(padded, 12, torch.tensor([300, 200]), spread=3).points
    torch.testing.assert_close(out[0], alone[0], atol=1e-12, rtol=0)
    torch.testing.assert_close(out[1, :200], alone[1], atol=1e-12, rtol=0)
    batch = torch.repeat_interleave(torch.arange(2), torch.tensor([300, 200]))
    packed = rpca_denoise(torch.cat(clouds), 12, batch=batch, spread=3).points
    torch.testing.assert_close(packed, torch.cat(alone), atol=1e-12, rtol=0)


def test_noncontiguous_input_gives_the_same_points(generator):
    x = torch.rand(3, 400, generator=generator, dtype=torch.float64).T  # (400, 3), not contiguous
    torch.testing.assert_close(rpca_denoise(x, 12, spread=2).points, rpca_denoise(x.contiguous(), 12, spread=2).points)


def test_gradcheck_of_one_round(generator):
    points, neighbours, normals, width = _neighbourhoods(generator, 3, 6)
    inputs = (points.requires_grad_(), neighbours.requires_grad_(), normals.requires_grad_())
    assert torch.autograd.gradcheck(lambda p, q, n: spread_step(p, q, n, width, None), inputs)


@pytest.mark.parametrize("value, error", [(-1, ValueError), (1.5, TypeError), (True, TypeError)])
def test_invalid_rounds_are_refused_by_name(value, error):
    with pytest.raises(error, match="spread"):
        rpca_denoise(torch.rand(50, 3), 8, spread=value)


def test_the_tiled_run_refuses_it():
    with pytest.raises(ValueError, match="cannot take spread="):
        rpca_denoise_tiled(torch.rand(100, 3), spread=2)
