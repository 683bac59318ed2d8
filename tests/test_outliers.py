"""outlier_scores and remove_outliers."""

import pytest
import torch
from helpers import noisy_unit_sphere

from rpca_torch import outlier_scores, remove_outliers
from rpca_torch.data import uniform_outliers


class TestOutliers:
    def test_scattered_outliers_are_found(self):
        _, x = noisy_unit_sphere(5000, 0.005, seed=6)
        points, is_outlier = uniform_outliers(x, 0.05, generator=torch.Generator().manual_seed(7))
        kept, keep = remove_outliers(points)
        removed = ~keep
        precision = (removed & is_outlier).sum() / removed.sum()
        recall = (removed & is_outlier).sum() / is_outlier.sum()
        assert precision > 0.8 and recall > 0.8, (precision, recall)
        assert torch.equal(kept, points[keep])

    def test_clean_cloud_loses_little(self):
        _, x = noisy_unit_sphere(5000, 0.005, seed=8)
        _, keep = remove_outliers(x)
        assert keep.float().mean() > 0.98

    def test_scores_shape_and_errors(self):
        assert outlier_scores(torch.rand(100, 2), k=8).shape == (100,)
        assert outlier_scores(torch.rand(1, 3)).shape == (1,)
        with pytest.raises(ValueError, match=r"one cloud"):
            outlier_scores(torch.rand(2, 10, 3))


class TestOutlierRobustness:
    """A5: duplicate clusters, clean boundaries, extreme scales and bad thresholds."""

    @staticmethod
    def sphere(n=1000):
        s = torch.randn(n, 3, generator=torch.Generator().manual_seed(0))
        return s / s.norm(dim=1, keepdim=True)

    @pytest.mark.parametrize("zeros", [900, 1100, 3000])
    def test_a_majority_of_duplicates_keeps_the_surface(self, zeros, backend):
        keep = remove_outliers(torch.cat([self.sphere(), torch.zeros(zeros, 3)]), knn_backend=backend)[1]
        assert bool(keep[:1000].all())

    def test_a_clean_grid_keeps_its_boundary(self):
        """All but its 4 corners (the MAD alone would remove all 116 boundary points)."""
        g = torch.stack(torch.meshgrid(torch.linspace(0, 1, 30), torch.linspace(0, 1, 30), indexing="ij"), -1).reshape(-1, 2)
        keep = remove_outliers(torch.cat([g, torch.zeros(900, 1)], 1))[1].view(30, 30)
        corners = torch.zeros(30, 30, dtype=torch.bool)
        corners[[0, 0, -1, -1], [0, -1, 0, -1]] = True
        assert bool(keep[~corners].all())

    @pytest.mark.parametrize("scale, dtype", [(1e20, torch.float32), (1e300, torch.float64), (1e-30, torch.float32)])
    def test_scale_does_not_change_the_decision(self, scale, dtype, backend):
        x = torch.cat([self.sphere(200), torch.tensor([[3.0, 3.0, 3.0]])])
        plain = remove_outliers(x, knn_backend=backend)[1]
        assert torch.equal(remove_outliers(x.to(dtype) * scale, knn_backend=backend)[1], plain)
        assert not plain[-1] and plain[:-1].all()

    @pytest.mark.parametrize("threshold, error", [(float("nan"), ValueError), ("x", TypeError), (None, TypeError)])
    def test_bad_threshold(self, threshold, error):
        with pytest.raises(error, match="threshold"):
            remove_outliers(self.sphere(), threshold=threshold)
