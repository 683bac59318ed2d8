"""Bad input gets a clear exception that names the problem."""

import numpy as np
import pytest
import torch

from rpca_torch import FilterParams, RPCADenoiser, rpca_denoise


@pytest.mark.parametrize(
    "x, error, message",
    [
        (np.zeros((5, 3)), TypeError, "must be a torch.Tensor"),
        (torch.zeros(5, 3, dtype=torch.int64), TypeError, "floating dtype"),
        (torch.zeros(5), ValueError, r"\(N, D\) or \(B, N, D\)"),
        (torch.zeros(2, 2, 5, 3), ValueError, r"\(N, D\) or \(B, N, D\)"),
        (torch.zeros(5, 4), ValueError, "last dimension 2 or 3"),
        (torch.zeros(5, 1), ValueError, "last dimension 2 or 3"),
    ],
    ids=["numpy", "int", "1d", "4d", "4-dims", "1-dim"],
)
def test_bad_points(x, error, message):
    with pytest.raises(error, match=message):
        rpca_denoise(x)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_points_are_counted(bad):
    x = torch.rand(10, 3)
    x[3, 0] = bad
    x[7, 2] = bad
    with pytest.raises(ValueError, match="2 point"):
        rpca_denoise(x)


@pytest.mark.parametrize(
    "k, error", [(2, ValueError), (0, ValueError), (4.0, TypeError), (True, TypeError), ("8", ValueError)]
)
def test_bad_k(k, error):
    with pytest.raises(error, match="integer >= 3"):
        rpca_denoise(torch.rand(10, 3), k=k)
    with pytest.raises(error, match="integer >= 3"):
        RPCADenoiser(k=k)


def test_numpy_integer_k_is_accepted():
    assert rpca_denoise(torch.rand(10, 3), k=np.int64(4)).points.shape == (10, 3)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"weighting": "median"}, "weighting must be one of 'inverse', 'uniform'"),
        ({"knn_backend": "faiss"}, "knn_backend must be one of"),
        ({"eigen_solver": "jacobi"}, "eigen_solver must be one of"),
    ],
)
def test_bad_choices(kwargs, message):
    with pytest.raises(ValueError, match=message):
        rpca_denoise(torch.rand(10, 3), **kwargs)
    with pytest.raises(ValueError, match=message):
        RPCADenoiser(**kwargs)


def test_closed_form_needs_3d():
    with pytest.raises(ValueError, match="3 x 3 matrices only"):
        rpca_denoise(torch.rand(10, 2), eigen_solver="closed_form")


@pytest.mark.parametrize("chunk_size", [0, 2.5])
def test_bad_chunk_size(chunk_size):
    with pytest.raises((ValueError, TypeError), match="chunk_size must be an integer >= 1"):
        rpca_denoise(torch.rand(10, 3), chunk_size=chunk_size)


class TestLengths:
    def test_wrong_shape(self):
        with pytest.raises(ValueError, match=r"shape \(B,\) = \(2,\)"):
            rpca_denoise(torch.rand(2, 10, 3), lengths=torch.tensor([10, 10, 10]))

    @pytest.mark.parametrize("lengths", [[11, 3], [-1, 3]])
    def test_out_of_range(self, lengths):
        with pytest.raises(ValueError, match=r"\[0, N\] = \[0, 10\]"):
            rpca_denoise(torch.rand(2, 10, 3), lengths=torch.tensor(lengths))

    def test_float_lengths(self):
        with pytest.raises(TypeError, match="integer tensor"):
            rpca_denoise(torch.rand(2, 10, 3), lengths=torch.tensor([10.0, 3.0]))

    def test_with_unbatched_input(self):
        with pytest.raises(ValueError, match="padded"):
            rpca_denoise(torch.rand(10, 3), lengths=torch.tensor([10]))

    def test_other_device(self):
        with pytest.raises(ValueError, match="same device"):
            rpca_denoise(torch.rand(2, 10, 3), lengths=torch.tensor([10, 3], device="meta"))

    def test_list_is_accepted(self):
        assert rpca_denoise(torch.rand(2, 10, 3), lengths=[10, 4]).points.shape == (2, 10, 3)


class TestBatchVector:
    def test_unsorted(self):
        with pytest.raises(ValueError, match="sorted"):
            rpca_denoise(torch.rand(4, 3), batch=torch.tensor([0, 1, 0, 1]))

    def test_wrong_length(self):
        with pytest.raises(ValueError, match=r"shape \(N,\) = \(4,\)"):
            rpca_denoise(torch.rand(4, 3), batch=torch.tensor([0, 0, 1]))

    def test_negative(self):
        with pytest.raises(ValueError, match=">= 0"):
            rpca_denoise(torch.rand(4, 3), batch=torch.tensor([-1, 0, 0, 1]))

    def test_with_padded_input(self):
        with pytest.raises(ValueError, match="packed"):
            rpca_denoise(torch.rand(1, 4, 3), batch=torch.tensor([0, 0, 0, 0]))

    def test_other_device(self):
        with pytest.raises(ValueError, match="same device"):
            rpca_denoise(torch.rand(4, 3), batch=torch.zeros(4, dtype=torch.long, device="meta"))

    def test_not_a_tensor(self):
        with pytest.raises(TypeError, match="batch must be a torch.Tensor"):
            rpca_denoise(torch.rand(4, 3), batch=[0, 0, 1, 1])


@pytest.mark.parametrize(
    "x, error, message",
    [
        (torch.rand(10, 3).to_sparse(), TypeError, "dense"),
        (torch.rand(10, 3, device="meta"), ValueError, "meta tensor"),
    ],
    ids=["sparse", "meta"],
)
def test_sparse_and_meta_tensors_are_refused_clearly(x, error, message):
    """A13."""
    with pytest.raises(error, match=message):
        rpca_denoise(x)


def test_empty_lengths_list_for_an_empty_batch():
    """A12: lengths=[] with B = 0."""
    assert rpca_denoise(torch.zeros(0, 5, 3), lengths=[]).points.shape == (0, 5, 3)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(bias_correction=0.5), TypeError, "bias_correction must be True or False or 'auto'"),
        (dict(bias_correction=None), TypeError, "bias_correction"),
        (dict(shift="False"), ValueError, "shift must be True or False"),
        (dict(shrink=1), TypeError, "shrink must be True or False"),
        (dict(recompute_knn="no"), ValueError, "recompute_knn"),
    ],
)
def test_switches_must_be_booleans(kwargs, error, message):
    """A7: 0.5 no longer means True, "False" no longer means True."""
    with pytest.raises(error, match=message):
        rpca_denoise(torch.rand(50, 3), **kwargs)
    with pytest.raises(error, match=message):
        RPCADenoiser(**kwargs)


def test_numpy_booleans_are_switches():
    x = torch.rand(50, 3)
    assert torch.equal(rpca_denoise(x, shift=np.bool_(False)).points, rpca_denoise(x, shift=False).points)


@pytest.mark.parametrize(
    "params, error, message",
    [
        (FilterParams(shift=float("nan")), ValueError, "params.shift must be a finite number"),
        (FilterParams(shrink=float("inf")), ValueError, "params.shrink must be a finite number"),
        (FilterParams(shift="a"), TypeError, "params.shift must be a number"),
        (FilterParams(bias=torch.ones(2)), TypeError, "0-dim"),
        (FilterParams(weight_exponent=-1.0), ValueError, r"params.weight_exponent .* \[0.0, 4.0\]"),
        (FilterParams(weight_exponent=100.0), ValueError, "params.weight_exponent"),
        (FilterParams(shift=torch.tensor(float("nan"))), ValueError, "finite"),
        ((1.0, 1.0, 1.0, 1.0, None), TypeError, "params must be a FilterParams"),
        (FilterParams(steps="ab"), TypeError, "params.steps"),
    ],
    ids=["nan", "inf", "text", "1-d tensor", "negative exponent", "huge exponent", "nan tensor", "tuple", "steps text"],
)
@pytest.mark.parametrize("knn_backend", ["brute", "kdtree"])
def test_filter_params_are_validated(params, error, message, knn_backend):
    """A9: every backend refuses the same bad strengths before any search."""
    with pytest.raises(error, match=message):
        rpca_denoise(torch.rand(300, 3), knn_backend=knn_backend, params=params)


def test_huge_k_acts_like_k_equal_n():
    """A6: k beyond N uses all points, without allocating (N, k)."""
    x = torch.rand(200, 3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(rpca_denoise(x, k=10**12).points, rpca_denoise(x, k=200).points, rtol=0, atol=1e-6)


def test_batch_ids_with_a_huge_gap():
    """A6: ids 0 and 10**9 are two clouds, as 0 and 1 are."""
    x = torch.rand(500, 3, generator=torch.Generator().manual_seed(0))
    gap = torch.tensor([0] * 250 + [10**9] * 250)
    assert torch.equal(rpca_denoise(x, batch=gap).points, rpca_denoise(x, batch=(gap > 0).long()).points)
