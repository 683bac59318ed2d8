"""estimate_normals: the robust fit's normals, their layouts and their orientations."""

import numpy as np
import pytest
import torch
from helpers import data_path, noisy_sphere, require_module, slab

from rpca_torch import RPCADenoiser, estimate_normals, knn, orient_normals, rpca_denoise


def test_are_the_first_pass_normals_of_the_filter(generator):
    x = noisy_sphere(500, generator, dtype=torch.float32)
    np.testing.assert_array_equal(estimate_normals(x, 12), rpca_denoise(x, 12, bias_correction=False).normals)
    plain = rpca_denoise(x, 12, weighting="uniform", bias_correction=False).normals
    np.testing.assert_array_equal(estimate_normals(x, 12, robust=False), plain)


@pytest.mark.parametrize("orient", [None, "viewpoint", "disambiguate", "mst", "spectral", "visibility"])
def test_layouts_agree_with_each_cloud_alone(generator, orient):
    clouds = [noisy_sphere(n, generator, dtype=torch.float32) for n in (300, 200)]
    alone = [estimate_normals(c, 10, orient=orient) for c in clouds]
    padded = torch.zeros(2, 300, 3)
    padded[0], padded[1, :200] = clouds
    out = estimate_normals(padded, 10, torch.tensor([300, 200]), orient=orient)
    torch.testing.assert_close(out[0], alone[0], rtol=0, atol=1e-6)
    torch.testing.assert_close(out[1, :200], alone[1], rtol=0, atol=1e-6)
    assert (out[1, 200:] == 0).all()
    packed = estimate_normals(torch.cat(clouds), 10, batch=torch.tensor([0] * 300 + [1] * 200), orient=orient)
    torch.testing.assert_close(packed, torch.cat(alone), rtol=0, atol=1e-6)


def test_viewpoint(generator):
    x = noisy_sphere(1000, generator, dtype=torch.float32)
    inward = estimate_normals(x, 16, orient="viewpoint")  # towards the origin, the default
    assert ((inward * -x).sum(-1) > 0).all()
    outward = estimate_normals(x, 16, orient="viewpoint", viewpoint=[0.0, 0.0, 100.0])
    assert ((outward * (torch.tensor([0.0, 0.0, 100.0]) - x)).sum(-1) > 0).all()
    with pytest.raises(ValueError, match="viewpoint must have shape"):
        estimate_normals(x, 16, orient="viewpoint", viewpoint=[0.0, 1.0])
    with pytest.raises(ValueError, match="viewpoint must be finite"):  # every comparison with NaN is False
        estimate_normals(x, 16, orient="viewpoint", viewpoint=[0.0, float("nan"), 1.0])


def test_disambiguate_follows_the_majority_of_neighbours(generator):
    """PyTorch3D's rule, against a loop: a normal points to the side with at least half its neighbours."""
    x = noisy_sphere(400, generator, sigma=0.05, dtype=torch.float32)
    out = estimate_normals(x, 10, orient="disambiguate")
    from rpca_torch import knn

    idx = knn(x, 10)
    for i in range(0, 400, 7):
        ahead = int(((x[idx[i]] - x[i]) @ out[i] > 0).sum())
        assert ahead >= 5


@pytest.mark.parametrize("orient", ["mst", "spectral", "visibility"])
def test_consistent_orientations_turn_a_closed_surface_outward(generator, orient):
    x = noisy_sphere(3000, generator, dtype=torch.float32)
    n = estimate_normals(x, 16, orient=orient)
    assert ((n * x).sum(-1) > 0).double().mean() >= 0.999


def _outward_on_mesh(name: str, seed: int, orient: str) -> float:
    """The outward fraction of estimate_normals(orient=...) on 10K Poisson-disk points of a shared mesh, 1 % noise."""
    require_module("point_cloud_utils")
    from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh

    mesh = normalise_mesh(load_mesh(data_path("meshes", name)))
    clean, true_normals = sample_mesh(mesh, 10_000, method="poisson", seed=seed)
    # the noise's seed is the sampling's; sampling 0 (point-cloud-utils' own stream) takes seed 1
    noise = torch.randn(clean.shape, generator=torch.Generator().manual_seed(seed or 1), dtype=clean.dtype)
    n = estimate_normals((clean + 0.01 * noise).float(), 16, orient=orient)
    return float(((n.double() * true_normals).sum(-1) > 0).double().mean())


@pytest.mark.parametrize("orient", ["mst", "spectral", "visibility"])
def test_consistent_orientations_on_a_real_mesh(orient):
    """spot at 10K Poisson-disk points, 1 % noise: at least 99 % outward (measured 0.9997 for all three)."""
    assert _outward_on_mesh("spot.obj", 0, orient) >= 0.99


def test_spectral_repairs_the_piece_a_wrong_tree_edge_flips():
    """The bunny's sampling 2 at 10K points, 1 % noise: the tree's signs leave 3.9 % of the normals inward
    (measured 0.9610 outward), the synchronised ones 1.1 % (0.9891)."""
    assert _outward_on_mesh("stanford-bunny.obj", 2, "spectral") >= 0.985


def _sphere_and_cap(generator, offset: float = 0.0):
    """600 unit-sphere points (moved by offset along x), their outward normals, signs with a cap (z > 0.5) flipped."""
    x = torch.randn(600, 3, generator=generator, dtype=torch.float64)
    x = x / x.norm(dim=-1, keepdim=True)
    return x + torch.tensor([offset, 0.0, 0.0], dtype=torch.float64), x, torch.where(x[:, 2] > 0.5, -1.0, 1.0)


def test_synchronisation_unflips_a_cap_in_each_piece_and_keeps_each_start(generator):
    from rpca_torch.normals import _edges, _synchronised_signs

    (a, normals_a, signs_a), (b, normals_b, signs_b) = _sphere_and_cap(generator), _sphere_and_cap(generator, 40.0)
    points, normals = torch.cat([a, b]), torch.cat([normals_a, normals_b])
    signs = torch.cat([signs_a, -signs_b])  # the second piece's start (largest x, z near 0) at -1
    out = _synchronised_signs(points, normals, _edges(knn(points, 10)), signs)
    np.testing.assert_array_equal(out[:600].numpy(), np.ones(600))
    np.testing.assert_array_equal(out[600:].numpy(), -np.ones(600))


def test_synchronisation_keeps_signs_it_cannot_improve(generator):
    """Signs that already agree on every edge stay; so do those of a piece below SPECTRAL_MIN_POINTS points."""
    from rpca_torch.normals import SPECTRAL_MIN_POINTS, _edges, _synchronised_signs

    x, normals, cap = _sphere_and_cap(generator)
    edges = _edges(knn(x, 10))
    agreeing = torch.ones(600, dtype=torch.float64)
    assert torch.equal(_synchronised_signs(x, normals, edges, agreeing), agreeing)
    few = SPECTRAL_MIN_POINTS - 1
    small = torch.cat([x[:few], x[:few] + 40.0])
    signs = torch.cat([cap[:few], cap[:few]])
    assert torch.equal(_synchronised_signs(small, normals[:few].repeat(2, 1), _edges(knn(small, 10)), signs), signs)


def _naive_tree_signs(points, normals, idx):
    """The propagation walked node by node, piece by piece: the reference for the vectorised one."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

    points, normals, idx = points.double().numpy(), normals.double().numpy(), idx.numpy()
    length = len(points)
    rows = np.repeat(np.arange(length), idx.shape[-1])
    cols = idx.reshape(-1)
    keep = (cols >= 0) & (cols != rows)
    rows, cols = rows[keep], cols[keep]
    distance = np.linalg.norm(points[rows] - points[cols], axis=1)
    weight = 1.0 - np.abs((normals[rows] * normals[cols]).sum(1)) + 1e-3 * distance / distance.max() + 1e-12
    tree = minimum_spanning_tree(coo_matrix((weight, (rows, cols)), shape=(length, length)))
    tree = tree + tree.T
    signs = np.ones(length)
    count, component = connected_components(tree, directed=False)
    for c in range(count):
        members = np.flatnonzero(component == c)
        seed = members[np.argmax(points[members, 0])]
        order, parent = breadth_first_order(tree, seed, directed=False)
        signs[seed] = 1.0 if normals[seed, 0] >= 0 else -1.0
        for node in order[1:]:
            agree = (normals[node] * normals[parent[node]]).sum() * signs[parent[node]] >= 0
            signs[node] = 1.0 if agree else -1.0
    return signs


@pytest.mark.parametrize("shape", ["sphere", "flat", "pieces", "right_angles"])
def test_mst_signs_equal_a_node_by_node_walk(generator, shape):
    from rpca_torch.normals import _edges, _tree_signs

    x = torch.randn(600, 3, generator=generator, dtype=torch.float64)
    if shape == "sphere":
        x = x / x.norm(dim=-1, keepdim=True)
    elif shape == "flat":
        x[:, 2] *= 0.01
    elif shape == "pieces":  # three pieces far apart: three walks, each from its own start
        x[200:400] += 40.0
        x[400:] -= 40.0
    normals = estimate_normals(x, 8)
    if shape == "right_angles":  # normals +-z or x: the tree must join the two kinds at dot products of exactly 0
        up = torch.where(torch.rand(300, 1, generator=generator) < 0.5, -1.0, 1.0).double()
        normals[::2] = up * torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        normals[1::2] = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    idx = knn(x, 8)
    expected = _naive_tree_signs(x, normals, idx)
    np.testing.assert_array_equal(_tree_signs(x, normals, _edges(idx)).numpy(), expected)


@pytest.mark.parametrize("orient", ["mst", "spectral", "visibility"])
def test_normals_are_differentiable(generator, orient):
    x = noisy_sphere(200, generator, dtype=torch.float32).double().requires_grad_()
    n = estimate_normals(x, 8, orient=orient)
    (grad,) = torch.autograd.grad((n[:, 2] ** 2).sum(), x)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0


@pytest.mark.parametrize("method", ["viewpoint", "disambiguate", "mst", "spectral", "visibility"])
def test_orient_normals_only_turns_the_filter_output_normals(generator, method):
    """The normals RPCADenoiser returns at its output points, each kept or negated; outward where the rule says so."""
    result = RPCADenoiser(k=16, return_normals=True)(noisy_sphere(2000, generator, dtype=torch.float32))
    oriented = orient_normals(result.points, result.normals, 16, method=method)
    sign = (oriented * result.normals).sum(-1)
    torch.testing.assert_close(sign.abs(), torch.ones(2000), rtol=0, atol=1e-6)
    torch.testing.assert_close(oriented, result.normals * sign.sign()[:, None], rtol=0, atol=0)
    outward = ((oriented * result.points).sum(-1) > 0).double().mean()
    if method == "viewpoint":  # towards the origin
        assert outward == 0
    elif method != "disambiguate":  # whose side, on a sphere this smooth, the residual noise decides
        assert outward >= 0.999


def test_orient_normals_checks_its_arguments(generator):
    x = noisy_sphere(100, generator, dtype=torch.float32)
    with pytest.raises(ValueError, match="normals must have x's shape and device"):
        orient_normals(x, x[:50], 8)
    with pytest.raises(ValueError, match="method must be one of"):
        orient_normals(x, x, 8, method=None)


def test_bad_orientation():
    with pytest.raises(ValueError, match="orient must be one of"):
        estimate_normals(torch.rand(20, 3), 8, orient="outward")


def test_module_returns_normals(generator):
    x = noisy_sphere(300, generator, dtype=torch.float32)
    result = RPCADenoiser(k=8, return_normals=True)(x)
    reference = rpca_denoise(x, 8)
    assert torch.equal(result.points, reference.points) and torch.equal(result.normals, reference.normals)
    assert "return_normals=True" in repr(RPCADenoiser(return_normals=True))


def test_visibility_turns_both_sides_of_a_thin_part_outward(generator):
    """A slab 0.1 thick whose kNN graph joins its two faces: spectral turns one face inward (measured 0.520
    outward), the views see each face from its own side (measured 0.990)."""
    x, true = slab(4000, 0.1, generator)
    outward = {
        orient: float(((estimate_normals(x, 16, orient=orient).double() * true).sum(-1) > 0).double().mean())
        for orient in ("spectral", "visibility")
    }
    assert outward["spectral"] < 0.6 and outward["visibility"] >= 0.98


def test_visibility_orients_the_thin_parts_of_a_real_mesh():
    """The cow (legs, ears, horns), its sampling 3 at 10K points, 1 % noise: measured 0.9735 outward against
    spectral's 0.9476 (samplings 1-5: 0.972-0.977 against 0.937-0.951); the bounds leave room for another CPU's
    near-ties."""
    visibility, spectral = (_outward_on_mesh("cow.obj", 3, orient) for orient in ("visibility", "spectral"))
    assert visibility >= 0.965 and visibility >= spectral + 0.015


def test_visibility_is_not_blinded_by_far_outliers(generator):
    """The slab 0.1 thick with five points 100 units away, which would stretch the images' pixels: measured 0.766
    outward before the image box left such points out, 0.990 after (as without them)."""
    x, true = slab(4000, 0.1, generator)
    outliers = 100 * torch.randn(5, 3, generator=generator)
    n = estimate_normals(torch.cat([x, outliers]), 16, orient="visibility")[:4000]
    assert ((n.double() * true).sum(-1) > 0).double().mean() >= 0.95


def test_visibility_in_the_plane(generator):
    angle = torch.rand(500, generator=generator) * 2 * torch.pi
    circle = torch.stack([angle.cos(), angle.sin()], 1) + 0.01 * torch.randn(500, 2, generator=generator)
    assert ((estimate_normals(circle, 10, orient="visibility") * circle).sum(-1) > 0).all()


def test_a_point_is_seen_unless_one_is_in_front_of_it():
    """Two squares of points, at z = 0 and z = 1: from above only the upper is seen, from below only the lower;
    a point under a hole of the upper square is seen from above."""
    from rpca_torch.visibility import _seen_along

    grid = torch.stack(torch.meshgrid(torch.arange(10.0), torch.arange(10.0), indexing="ij"), -1).reshape(-1, 2) / 10
    lower, upper = (torch.cat([grid, torch.full((100, 1), z)], 1).double() for z in (0.0, 1.0))
    holed = upper[(upper[:, :2] - 0.45).norm(dim=1) > 0.3]  # no upper point within 0.3 of (0.45, 0.45)
    points = torch.cat([lower, holed])
    up, down = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    from_above = _seen_along(points, up, 0.1, 0.01).bool()
    assert from_above[100:].all() and from_above[44] and not from_above[0]
    assert _seen_along(points, down, 0.1, 0.01).bool().tolist() == [True] * 100 + [False] * (len(points) - 100)


def test_sweeps_settle_where_all_at_once_two_points_would_swap_for_ever():
    """Two points, each the other's neighbour, with agreeing normals and opposite signs from no vote: turned at
    once they would swap signs every sweep; one turns, and the signs agree."""
    from rpca_torch.visibility import _swept

    normals = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    others = torch.tensor([[1], [0], [-1]])
    signs = _swept(normals, others, torch.tensor([1e-9, -1e-9, -0.5], dtype=torch.float64))
    assert signs[0] == signs[1] and signs[2] == -1
