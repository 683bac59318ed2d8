"""The eigen solvers: the closed-form 3 x 3 solver against torch.linalg.eigh."""

import math

import pytest
import torch
from helpers import unit_sphere

from rpca_torch import knn, rpca_denoise
from rpca_torch.linalg import resolve_eigen_solver, smallest_eigenpair


def angle(u, v):
    """Unoriented angle between unit vectors, accurate near 0 (arccos of the dot product is not)."""
    return torch.atan2(torch.linalg.cross(u, v).norm(dim=-1), (u * v).sum(-1).abs())


@pytest.mark.parametrize(
    "matrix, value",
    [
        (torch.eye(3), 1.0),
        (torch.zeros(3, 3), 0.0),
        (torch.diag(torch.tensor([3.0, -1.0, 2.0])), -1.0),
        (torch.diag(torch.tensor([0.0, 1.0, 1.0])), 0.0),  # plane: the two larger tie
        (torch.diag(torch.tensor([1.0, 0.0, 0.0])), 0.0),  # line: the two smaller tie
        (torch.full((3, 3), 1.0), 0.0),  # rank 1, not axis-aligned
    ],
    ids=["identity", "zero", "diagonal", "plane", "line", "ones"],
)
@pytest.mark.parametrize("scale", [1e-30, 1.0, 1e30])
def test_special_matrices(matrix, value, scale):
    a = matrix * scale
    got_value, vector = smallest_eigenpair(a, "closed_form")
    assert math.isclose(got_value.item(), value * scale, rel_tol=1e-5, abs_tol=1e-6 * scale)
    assert torch.isfinite(vector).all() and math.isclose(vector.norm().item(), 1.0, rel_tol=1e-6)
    assert (matrix @ vector - got_value / scale * vector).norm() <= 1e-5  # in units where |a| ~ 1


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_random_matrices_agree_with_eigh(generator, dtype):
    a = torch.randn(2000, 3, 3, generator=generator, dtype=dtype)
    cov = a @ a.transpose(-1, -2)
    values, vectors = torch.linalg.eigh(cov.double())
    gap = (values[:, 1] - values[:, 0]) / values[:, 2]
    value, vector = smallest_eigenpair(cov, "closed_form")
    torch.testing.assert_close(
        value.double(), values[:, 0], rtol=0, atol=100 * torch.finfo(dtype).eps * values[:, 2].max().item()
    )
    well_conditioned = gap > 1e-2
    assert angle(vector.double(), vectors[:, :, 0])[well_conditioned].max() < 100 * torch.finfo(dtype).eps / 1e-2


def test_surface_normals_agree_with_eigh_in_float32(generator):
    """The issue's criterion: on neighbourhoods of a noisy sphere, within 1e-4 rad of eigh."""
    x = unit_sphere(20_000, generator, torch.float32)
    x = x + 0.002 * torch.randn(x.shape, generator=generator)
    nb = x[knn(x, 16)]
    centred = nb - nb.mean(1, keepdim=True)
    cov = centred.transpose(1, 2) @ centred / 16
    _, ours = smallest_eigenpair(cov, "closed_form")
    _, theirs = smallest_eigenpair(cov, "eigh")
    assert angle(ours, theirs).max() < 1e-4


SPECTRA = {
    "rank 1 (line)": [0.0, 0.0, 1.0],
    "rank 2 (plane)": [0.0, 1.0, 1.0],
    "rank 2, distinct": [0.0, 1e-6, 1.0],
    "isotropic": [1.0, 1.0, 1.0],
    "smaller two tie": [2.0, 2.0, 5.0],
    "larger two tie": [1.0, 2.0, 2.0],
    "near tie": [1.0, 1.0 + 1e-7, 3.0],
    "thin plane": [1e-3, 1.0, 1.0],
    "generic": [0.3, 0.5, 0.9],
    "zero": [0.0, 0.0, 0.0],
}


def residual_in_eps(a, vector):
    """max |(a - l_0 I) v| / (max|a| eps): how far v is from the smallest eigenspace, whatever its ties."""
    smallest = torch.linalg.eigvalsh(a.double())[:, 0]
    eye = torch.eye(3, dtype=torch.float64)
    residual = ((a.double() - smallest[:, None, None] * eye) @ vector.double()[..., None])[..., 0].norm(dim=-1)
    return (residual / a.double().abs().amax((1, 2)).clamp_min(1e-300)).max().item() / torch.finfo(a.dtype).eps


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("spectrum", SPECTRA.values(), ids=SPECTRA.keys())
def test_closed_form_is_as_accurate_as_eigh_for_every_rank_and_tie(generator, dtype, spectrum):
    """Over 5000 random orientations each: the closed form's eigenvector lies in the smallest
    eigenspace to within 32 eps of the matrix scale (eigh's own worst case here is about 6 eps)."""
    q, _ = torch.linalg.qr(torch.randn(5000, 3, 3, generator=generator, dtype=torch.float64))
    a = q @ torch.diag_embed(torch.tensor(spectrum, dtype=torch.float64).expand(5000, 3)) @ q.transpose(1, 2)
    a = (0.5 * (a + a.transpose(1, 2))).to(dtype)
    _, vector = smallest_eigenpair(a, "closed_form")
    assert torch.allclose(
        vector.double().norm(dim=-1), torch.ones(5000, dtype=torch.float64), atol=10 * torch.finfo(dtype).eps
    )
    assert residual_in_eps(a, vector) <= 32


def test_repeated_eigenvalues_give_a_vector_of_the_eigenspace(generator):
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=generator, dtype=torch.float64))
    a = q @ torch.diag(torch.tensor([2.0, 2.0, 5.0], dtype=torch.float64)) @ q.T
    _, vector = smallest_eigenpair(a, "closed_form")
    assert abs((vector * q[:, 2]).sum()) < 1e-12  # orthogonal to the distinct eigenvector


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_points_on_an_exact_line_stay_on_it(dtype):
    """Collinear neighbourhoods (rank-1 covariances) in a generic direction: the output stays on the line."""
    direction = torch.tensor([-0.7822416080837925, 0.5004939983616153, -0.3709498944419391], dtype=torch.float64)
    x = (torch.linspace(0, 1, 100, dtype=torch.float64)[:, None] * direction).to(dtype)
    result = rpca_denoise(x, bias_correction=False)
    off_line = result.points.double() - (result.points.double() @ direction)[:, None] * direction
    assert off_line.norm(dim=1).max() < 100 * torch.finfo(dtype).eps
    assert (result.normals.double() @ direction).abs().max() < 100 * torch.finfo(dtype).eps


def test_solver_choice():
    assert resolve_eigen_solver("auto", 3) == "closed_form"
    assert resolve_eigen_solver("auto", 2) == "eigh"
    with pytest.raises(ValueError, match="3 x 3 matrices only"):
        resolve_eigen_solver("closed_form", 2)
