"""Gradients: float64 gradcheck on random clouds, finite gradients on degenerate ones."""

import pytest
import torch

from rpca_torch import rpca_denoise
from rpca_torch.linalg import smallest_eigenpair


def _loss_fn(**kwargs):
    def loss(x):
        return rpca_denoise(x, **kwargs).points

    return loss


class TestEigenpairBackward:
    @pytest.mark.parametrize("solver", ["eigh", "closed_form"])
    def test_matches_eigh_backward_for_distinct_eigenvalues(self, generator, solver):
        a = torch.randn(20, 3, 3, generator=generator, dtype=torch.float64)
        cov = (a @ a.transpose(-1, -2)).requires_grad_()
        weights_value = torch.randn(20, generator=generator, dtype=torch.float64)
        weights_vector = torch.randn(20, 3, generator=generator, dtype=torch.float64)

        def objective(values, vectors):
            sign = torch.sign(vectors[:, :1])  # eigh fixes no sign; make the objective sign-free
            return (weights_value * values).sum() + (weights_vector * vectors * sign).sum()

        value, vector = smallest_eigenpair(cov, solver)
        (ours,) = torch.autograd.grad(objective(value, vector), cov)
        values, vectors = torch.linalg.eigh(cov)
        (theirs,) = torch.autograd.grad(objective(values[:, 0], vectors[:, :, 0]), cov)
        theirs = 0.5 * (theirs + theirs.transpose(-1, -2))
        torch.testing.assert_close(ours, theirs)

    @pytest.mark.parametrize("solver", ["eigh", "closed_form"])
    def test_gradcheck(self, generator, solver):
        a = torch.randn(4, 3, 3, generator=generator, dtype=torch.float64)
        sym = a + a.transpose(-1, -2)

        def fn(m):
            m = 0.5 * (m + m.transpose(-1, -2))
            value, vector = smallest_eigenpair(m, solver)
            return value, vector * torch.sign(vector[..., :1]).detach()

        assert torch.autograd.gradcheck(fn, (sym.requires_grad_(),))

    @pytest.mark.parametrize(
        "cov",
        [
            torch.eye(3),
            torch.zeros(3, 3),
            torch.diag(torch.tensor([0.0, 1.0, 1.0])),
            torch.diag(torch.tensor([0.0, 0.0, 1.0])),
        ],
        ids=["identity", "zero", "plane", "line"],
    )
    @pytest.mark.parametrize("solver", ["eigh", "closed_form"])
    def test_finite_on_ties(self, cov, solver):
        cov = cov.double().requires_grad_()
        value, vector = smallest_eigenpair(cov, solver)
        (value + vector.sum()).backward()
        assert torch.isfinite(cov.grad).all()


class TestGradcheck:
    @pytest.mark.parametrize(
        "switches",
        [{}, {"weighting": "uniform"}, {"shift": False}, {"shrink": False}, {"bias_correction": False}, {"spread": 2}],
        ids=["defaults", "uniform", "no-shift", "no-shrink", "no-bias", "spread"],
    )
    @pytest.mark.parametrize("solver", ["eigh", "closed_form"])
    def test_random_cloud(self, generator, switches, solver, device):
        # 30 points: in smaller clouds with shrink=False many points share a neighbourhood, so
        # F(P) holds duplicates whose second-pass normals are undefined (not differentiable).
        x = torch.rand(30, 3, generator=generator, dtype=torch.float64)
        x[:, 2] *= 0.2
        x = x.to(device)
        assert torch.autograd.gradcheck(_loss_fn(k=6, eigen_solver=solver, **switches), (x.requires_grad_(),))

    def test_2d(self, generator, device):
        x = torch.rand(12, 2, generator=generator, dtype=torch.float64).to(device)
        assert torch.autograd.gradcheck(_loss_fn(k=5), (x.requires_grad_(),))

    def test_padded_batch(self, generator, device):
        x = torch.rand(2, 12, 3, generator=generator, dtype=torch.float64).to(device)
        lengths = torch.tensor([12, 9], device=device)
        assert torch.autograd.gradcheck(_loss_fn(k=5, lengths=lengths), (x.requires_grad_(),))


def _grid(n=6):
    u, v = torch.meshgrid(torch.arange(n, dtype=torch.float64), torch.arange(n, dtype=torch.float64), indexing="ij")
    return torch.stack([u.flatten(), v.flatten(), torch.zeros(n * n, dtype=torch.float64)], -1)


DEGENERATE = {
    "planar-grid": lambda: _grid(),
    "duplicated": lambda: torch.cat([_grid(4), _grid(4), _grid(4)]) + torch.tensor([0, 0, 0.1], dtype=torch.float64),
    "all-identical": lambda: torch.ones(8, 3, dtype=torch.float64),
    "collinear": lambda: (
        torch.linspace(0, 1, 20, dtype=torch.float64)[:, None] * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    ),
    "collinear-2d": lambda: (
        torch.linspace(0, 1, 20, dtype=torch.float64)[:, None] * torch.tensor([1.0, 2.0], dtype=torch.float64)
    ),
}


class TestDegenerateGradients:
    @pytest.mark.parametrize(
        "name, solver",
        [
            (name, solver)
            for name in sorted(DEGENERATE)
            for solver in ("eigh", "closed_form")
            if not name.endswith("2d") or solver == "eigh"
        ],
    )
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_finite(self, name, dtype, solver):
        x = DEGENERATE[name]().to(dtype).requires_grad_()
        with torch.autograd.detect_anomaly():
            out = rpca_denoise(x, k=9, eigen_solver=solver).points  # k = 9: the 3 x 3 stencil, where l_1 = l_2 exactly
            out.square().sum().backward()
        assert torch.isfinite(x.grad).all()

    @pytest.mark.parametrize("solver", ["eigh", "closed_form"])
    def test_planar_grid_gradient_is_exact(self, solver):
        """On a plane the filter is the identity for in-plane motion and moves tilted points only
        along the normal, so the gradient of sum(out^2) is 2 x, a case torch.linalg.eigh makes NaN."""
        x = _grid().requires_grad_()
        rpca_denoise(x, k=9, eigen_solver=solver).points.square().sum().backward()
        torch.testing.assert_close(x.grad, 2 * x.detach())

    def test_padded_batch_with_degenerate_cloud(self):
        x = torch.zeros(3, 36, 3, dtype=torch.float64)
        x[0] = _grid()
        x[1, :20] = DEGENERATE["collinear"]()
        x[2, :2] = 1.0  # fewer than D points: passes through
        x.requires_grad_()
        lengths = torch.tensor([36, 20, 2])
        with torch.autograd.detect_anomaly():
            out = rpca_denoise(x, k=9, lengths=lengths).points
            out.square().sum().backward()
        assert torch.isfinite(x.grad).all()
        assert torch.equal(x.grad[1, 20:], 2 * x[1, 20:].detach())  # padding: identity


def test_second_order_gradients_raise_instead_of_being_wrong():
    """A10: the eigen backward is first order only; a Hessian-vector product must not silently be wrong."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(40, 3, generator=g, dtype=torch.float64)
    x = (x / x.norm(dim=1, keepdim=True)).requires_grad_()
    with pytest.raises(RuntimeError, match="differentiable once"):
        torch.autograd.grad((rpca_denoise(x, k=8).points ** 2).sum(), x, create_graph=True)
    (grad,) = torch.autograd.grad((rpca_denoise(x, k=8).points ** 2).sum(), x)  # first order still works
    assert torch.isfinite(grad).all()
