"""Weighted neighbourhood statistics and the smallest eigenpair of their covariance."""

from __future__ import annotations

from typing import Tuple

import torch


def weighted_mean_cov(points: torch.Tensor, weights: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Weighted mean and covariance of each neighbourhood (eq. 4-5 of the paper).

    The covariance is formed from points centred on their weighted mean (never
    as E[xx^T] - mu mu^T, which cancels catastrophically in float32) with one
    batched matmul, so no (..., k, D, D) outer products are built.

    Args:
        points: (..., k, D) neighbourhood coordinates, ideally already centred
            near the neighbourhood.
        weights: (..., k) non-negative weights summing to 1 over k.

    Returns:
        mean (..., D) = sum_i w_i p_i and cov (..., D, D) = sum_i w_i (p_i - mean)(p_i - mean)^T.

    >>> mean, cov = weighted_mean_cov(torch.tensor([[0.0, 0.0], [2.0, 0.0]]), torch.tensor([0.5, 0.5]))
    >>> mean, cov
    (tensor([1., 0.]), tensor([[1., 0.],
            [0., 0.]]))
    """
    mean = (weights[..., None] * points).sum(-2)
    centred = points - mean[..., None, :]
    cov = (weights[..., None] * centred).transpose(-1, -2) @ centred
    return mean, cov


def _gap_floor(eigenvalues: torch.Tensor) -> torch.Tensor:
    """Smallest eigenvalue gap (…, 1) the backward divides by: sqrt(eps) of the matrix scale."""
    rel = torch.finfo(eigenvalues.dtype).eps ** 0.5
    return rel * eigenvalues.abs().amax(-1, keepdim=True)


class _SmallestEigenpair(torch.autograd.Function):
    """eigh's forward; a backward that uses only the gaps to the smallest eigenvalue.

    For symmetric C with eigenpairs (l_j, v_j), l_0 smallest:
        d l_0 = v_0^T dC v_0,      d v_0 = -sum_{j>0} v_j (v_j^T dC v_0) / (l_j - l_0).
    Ties among the larger eigenvalues (a regular planar grid has l_1 = l_2),
    which make torch.linalg.eigh's own backward NaN, never enter. Gaps to l_0
    are floored at sqrt(eps) times the largest |l|; when the whole matrix is
    zero the normal is undefined and gets no gradient.
    """

    @staticmethod
    def forward(ctx, cov: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        eigenvalues, eigenvectors = torch.linalg.eigh(cov)
        ctx.save_for_backward(eigenvalues, eigenvectors)
        return eigenvalues[..., 0], eigenvectors[..., :, 0]

    @staticmethod
    def backward(ctx, grad_value: torch.Tensor, grad_vector: torch.Tensor) -> torch.Tensor:
        eigenvalues, eigenvectors = ctx.saved_tensors
        v0 = eigenvectors[..., :, 0]
        others = eigenvectors[..., :, 1:]  # (..., D, D-1)
        gaps = torch.maximum(eigenvalues[..., 1:] - eigenvalues[..., :1], _gap_floor(eigenvalues))
        positive = gaps > 0
        inverse_gaps = torch.where(positive, 1.0 / torch.where(positive, gaps, 1.0), 0.0)
        coeff = -(grad_vector[..., None, :] @ others)[..., 0, :] * inverse_gaps  # (..., D-1)
        direction = (others @ coeff[..., None])[..., 0] + grad_value[..., None] * v0  # (..., D)
        grad = direction[..., :, None] * v0[..., None, :]
        return 0.5 * (grad + grad.transpose(-1, -2))


def smallest_eigenpair(cov: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Smallest eigenvalue and its unit eigenvector of symmetric matrices.

    Args:
        cov: (..., D, D) symmetric matrices.

    Returns:
        eigenvalue (...,) and eigenvector (..., D), computed by
        ``torch.linalg.eigh``, differentiable with finite gradients when
        other eigenvalues tie (see :class:`_SmallestEigenpair`). The
        eigenvector's sign is arbitrary.

    >>> value, vector = smallest_eigenpair(torch.diag(torch.tensor([3.0, 1.0, 2.0])))
    >>> value.item(), vector.abs().tolist()
    (1.0, [0.0, 1.0, 0.0])
    """
    return _SmallestEigenpair.apply(cov)
