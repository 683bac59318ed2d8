"""k="adaptive": per-point neighbourhood sizes from prefix eigenvalues and their criteria."""

import pytest
import torch

from rpca_torch import rpca_denoise
from rpca_torch.adaptive import candidate_scores, choose_sizes, prefix_eigenvalues
from rpca_torch.data import cube, gaussian_noise


class TestAdaptiveK:
    def test_prefix_eigenvalues_match_each_size_computed_alone(self, generator):
        x = torch.rand(200, 3, generator=generator, dtype=torch.float64)
        from rpca_torch import knn

        idx = knn(x, 24)
        lam = prefix_eigenvalues(x, idx, (4, 10, 24))
        for j, s in enumerate((4, 10, 24)):
            nb = x[idx[:, :s]]
            c = nb - nb.mean(1, keepdim=True)
            torch.testing.assert_close(
                lam[:, j], torch.linalg.eigvalsh(c.transpose(1, 2) @ c / s), rtol=1e-6, atol=1e-12
            )

    def test_small_neighbourhoods_at_edges_large_on_faces(self):
        """The residual criterion on a noisy cube: corners and edges get smaller k than face centres."""
        shape = cube(20_000, generator=torch.Generator().manual_seed(0))
        x = gaussian_noise(shape.points, 0.005, torch.Generator().manual_seed(1))
        from rpca_torch import knn

        idx = knn(x, 48)
        candidates = (8, 12, 16, 24, 32, 48)
        scores = candidate_scores(prefix_eigenvalues(x, idx, candidates), "residual")
        sizes = choose_sizes(
            scores, candidates, "residual", torch.full((len(x),), 48), torch.zeros(len(x), dtype=torch.long)
        )
        near_edge = ((1 - shape.points.abs()) < 0.05).sum(-1) >= 2
        face_centre = ((1 - shape.points.abs()) > 0.3).sum(-1) == 2
        assert sizes[near_edge].float().mean() < 0.7 * sizes[face_centre].float().mean()

    @pytest.mark.parametrize("criterion", ["residual", "eigenentropy", "surface_variation"])
    def test_adaptive_runs_batched_and_small(self, criterion, generator):
        x = torch.rand(2, 120, 3, generator=generator)
        out = rpca_denoise(x, "adaptive", lengths=torch.tensor([120, 10]), k_criterion=criterion).points
        assert out.shape == x.shape and torch.isfinite(out).all()

    def test_adaptive_gradients(self, generator):
        x = torch.rand(40, 3, generator=generator, dtype=torch.float64)
        x[:, 2] *= 0.1
        assert torch.autograd.gradcheck(
            lambda p: rpca_denoise(p, "adaptive", k_candidates=(6, 10)).points, (x.requires_grad_(),)
        )

    def test_bad_adaptive_options(self):
        with pytest.raises(ValueError, match="'auto' or 'adaptive'"):
            rpca_denoise(torch.rand(20, 3), "big")
        with pytest.raises(ValueError, match="k_criterion"):
            rpca_denoise(torch.rand(20, 3), "adaptive", k_criterion="vibes")
