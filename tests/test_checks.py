"""Bad input gets a clear exception that names the problem."""

import numpy as np
import pytest
import torch

from rpca_torch import RPCADenoiser, rpca_denoise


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


@pytest.mark.parametrize("k, error", [(2, ValueError), (0, ValueError), (4.0, TypeError), (True, TypeError), ("8", TypeError)])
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
