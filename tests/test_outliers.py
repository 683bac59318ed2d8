"""outlier_scores and remove_outliers."""

import pytest
import torch
from helpers import noisy_unit_sphere, unit_sphere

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
        with pytest.raises(ValueError, match="lengths describes a padded"):
            outlier_scores(torch.rand(10, 3), lengths=torch.tensor([10]))
        with pytest.raises(ValueError, match="NaN"):
            outlier_scores(torch.full((10, 3), float("nan")))

    def test_padded_and_packed_batches_score_each_cloud_alone(self):
        """The layouts of rpca_denoise: each cloud scored as if alone; padding rows score 0 and are never kept."""
        g = torch.Generator().manual_seed(3)
        clouds = [
            torch.cat([noisy_unit_sphere(n, 0.005, seed=n)[1], 3 * torch.rand(5, 3, generator=g)]) for n in (400, 250)
        ]
        alone = [outlier_scores(c) for c in clouds]
        padded = torch.zeros(2, 405, 3)
        padded[0], padded[1, :255] = clouds[0], clouds[1]
        padded[1, 255:] = float("nan")  # padding is never read
        lengths = torch.tensor([405, 255])
        scores = outlier_scores(padded, lengths=lengths)
        assert torch.equal(scores[0], alone[0]) and torch.equal(scores[1, :255], alone[1]) and not scores[1, 255:].any()
        packed, batch = torch.cat(clouds), torch.repeat_interleave(torch.arange(2), torch.tensor([405, 255]))
        assert torch.equal(outlier_scores(packed, batch=batch), torch.cat(alone))
        kept, keep = remove_outliers(padded, lengths=lengths)
        assert keep.shape == (2, 405) and not keep[1, 255:].any()
        assert torch.equal(kept, torch.cat([c[remove_outliers(c)[1]] for c in clouds]))
        assert torch.equal(remove_outliers(packed, batch=batch)[1], torch.cat([remove_outliers(c)[1] for c in clouds]))


class TestOutlierRobustness:
    """A5: duplicate clusters, clean boundaries, extreme scales and bad thresholds."""

    @staticmethod
    def sphere(n=1000):
        return unit_sphere(n, torch.Generator().manual_seed(0), torch.float32)

    @pytest.mark.parametrize("zeros", [900, 1100, 3000])
    def test_a_majority_of_duplicates_keeps_the_surface(self, zeros, backend):
        keep = remove_outliers(torch.cat([self.sphere(), torch.zeros(zeros, 3)]), knn_backend=backend)[1]
        assert bool(keep[:1000].all())

    def test_a_clean_grid_keeps_its_boundary(self):
        """All but its 4 corners (the MAD alone would remove all 116 boundary points)."""
        g = torch.stack(torch.meshgrid(torch.linspace(0, 1, 30), torch.linspace(0, 1, 30), indexing="ij"), -1).reshape(
            -1, 2
        )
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
