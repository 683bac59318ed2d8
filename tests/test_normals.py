"""estimate_normals: the robust fit's normals, their layouts and their orientations."""

import numpy as np
import pytest
import torch
from helpers import data_path, noisy_sphere, require_module

from rpca_torch import RPCADenoiser, estimate_normals, rpca_denoise


def test_are_the_first_pass_normals_of_the_filter(generator):
    x = noisy_sphere(500, generator, dtype=torch.float32)
    np.testing.assert_array_equal(estimate_normals(x, 12), rpca_denoise(x, 12, bias_correction=False).normals)
    plain = rpca_denoise(x, 12, weighting="uniform", bias_correction=False).normals
    np.testing.assert_array_equal(estimate_normals(x, 12, robust=False), plain)


@pytest.mark.parametrize("orient", [None, "viewpoint", "disambiguate", "mst"])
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


def test_disambiguate_follows_the_majority_of_neighbours(generator):
    """PyTorch3D's rule, against a loop: a normal points to the side with at least half its neighbours."""
    x = noisy_sphere(400, generator, sigma=0.05, dtype=torch.float32)
    out = estimate_normals(x, 10, orient="disambiguate")
    from rpca_torch import knn

    idx = knn(x, 10)
    for i in range(0, 400, 7):
        ahead = int(((x[idx[i]] - x[i]) @ out[i] > 0).sum())
        assert ahead >= 5


def test_mst_orients_a_closed_surface_outward(generator):
    x = noisy_sphere(3000, generator, dtype=torch.float32)
    n = estimate_normals(x, 16, orient="mst")
    assert ((n * x).sum(-1) > 0).double().mean() >= 0.999


def test_mst_on_a_real_mesh():
    """spot at 10K Poisson-disk points, 1 % noise: at least 99 % outward (measured 0.9997)."""
    require_module("point_cloud_utils")
    from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh

    mesh = normalise_mesh(load_mesh(data_path("meshes", "spot.obj")))
    clean, true_normals = sample_mesh(mesh, 10_000, method="poisson", seed=0)
    noisy = (
        clean + 0.01 * torch.randn(clean.shape, generator=torch.Generator().manual_seed(1), dtype=clean.dtype)
    ).float()
    n = estimate_normals(noisy, 16, orient="mst")
    assert ((n.double() * true_normals).sum(-1) > 0).double().mean() >= 0.99


def test_normals_are_differentiable(generator):
    x = noisy_sphere(200, generator, dtype=torch.float32).double().requires_grad_()
    n = estimate_normals(x, 8, orient="mst")
    (grad,) = torch.autograd.grad((n[:, 2] ** 2).sum(), x)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_bad_orientation():
    with pytest.raises(ValueError, match="orient must be one of"):
        estimate_normals(torch.rand(20, 3), 8, orient="outward")


def test_module_returns_normals(generator):
    x = noisy_sphere(300, generator, dtype=torch.float32)
    result = RPCADenoiser(k=8, return_normals=True)(x)
    reference = rpca_denoise(x, 8)
    assert torch.equal(result.points, reference.points) and torch.equal(result.normals, reference.normals)
    assert "return_normals=True" in repr(RPCADenoiser(return_normals=True))
