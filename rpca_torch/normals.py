"""Normals only: the robust fit's normals without moving the points, and their orientation.

The peer of Open3D's ``estimate_normals`` (+ ``orient_normals_*``) and PyTorch3D's
``estimate_pointcloud_normals``: one pass of the weighted fit (steps 1-3 of the paper) over each
point's k nearest neighbours.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from . import _checks
from .batching import to_padded
from .functional import rpca_denoise
from .neighbors import knn

ORIENTATIONS = (None, "viewpoint", "disambiguate", "mst")
# "mst" propagates the signs of smoother normals, from this many times k neighbours, and gives each
# normal the sign that agrees with its guide. Measured on the shared meshes at 1 % noise, 10K / 50K
# points, outward fractions with the guide against without: cow 0.943 / 0.932 against 0.928 / 0.915,
# fandisk 0.997 / 0.973 against 0.996 / 0.963, spot 0.9997 / 0.991 against 0.9996 / 0.984 (one
# sampling; benchmarks/normals.py compares with Open3D). Tried and not kept (a one-off script): flipping each
# guide normal that disagrees with the field of the other points' oriented dipoles (the idea of Metzer et al.'s
# dipole propagation, 2021; a hole of twice the 16-NN radius around the point, 2048 sampled sources): cow
# 0.935 -> 0.954 at 10K, 0.948 -> 0.951 at 50K, the other meshes within 0.001, for 1-26 s per cloud. Nor (30
# samplings: 5 meshes, 10K / 50K, 3 seeds) adding lambda max(|n_i . e|, |n_j . e|), e the unit edge, lambda 0.5
# or 1, to the weights, on the noisy or the paper-filtered positions: mean 0.980 -> 0.981-0.982, cow 50K 0.932 -> 0.919.
MST_GUIDE_SCALE = 2


def estimate_normals(
    x: torch.Tensor,
    k: int = 16,
    lengths: torch.Tensor | None = None,
    batch: torch.Tensor | None = None,
    *,
    orient: str | None = None,
    viewpoint: Sequence[float] | torch.Tensor | None = None,
    robust: bool = True,
    knn_backend: str = "auto",
) -> torch.Tensor:
    """Unit normals of every point, from the robust (or plain) PCA of its k nearest neighbours.

    Args:
        x: (N, D) one cloud, (B, N, D) a padded batch, or (N, D) packed clouds with ``batch``.
        k: neighbourhood size (>= 3), the point itself included.
        lengths: (B,) real points of each padded cloud.
        batch: (N,) sorted cloud ids of a packed input.
        orient: None: the eigenvector's own sign (arbitrary); "viewpoint": towards ``viewpoint``,
            the origin by default (Open3D's ``orient_normals_towards_camera_location``);
            "disambiguate": towards the side holding most of the neighbours (PyTorch3D's
            ``disambiguate_directions``); "mst": consistent over each cloud, propagated along a
            minimum spanning tree of the kNN graph weighted by 1 - |n_i . n_j| from the point of
            largest first coordinate, which is turned outward (Hoppe et al. 1992, Open3D's
            ``orient_normals_consistent_tangent_plane``), on the smoother normals of
            MST_GUIDE_SCALE * k neighbours, whose signs each normal then follows; on a closed
            surface that is outward.
        robust: the paper's 1/d weights; False: plain PCA.
        viewpoint: (D,) the point normals face with orient="viewpoint" (None: the origin).
        knn_backend: as in :func:`rpca_torch.knn`.

    Returns:
        normals, x's shape: unit length, zero for padding and where undefined (fewer than D
        points, identical points). Differentiable as :func:`rpca_torch.rpca_denoise`'s normals;
        the orientation's sign flips are constants.

    >>> square = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    >>> n = estimate_normals(square, k=4, orient="viewpoint", viewpoint=[0, 0, 5])
    >>> n[:, 2].tolist()
    [1.0, 1.0, 1.0, 1.0]
    """
    _checks.check_points(x)
    _checks.check_choice(orient, ORIENTATIONS, "orient")
    robust = _checks.check_switch(robust, "robust")
    normals = rpca_denoise(
        x,
        k,
        lengths,
        batch,
        weighting="inverse" if robust else "uniform",
        bias_correction=False,
        knn_backend=knn_backend,
    ).normals
    if orient is None or x.numel() == 0:
        return normals
    if orient == "viewpoint":
        return _towards(x, normals, viewpoint)
    batch = _checks.check_batch(batch, x)
    padded, lengths, restore = to_padded(x, _checks.check_lengths(lengths, x), batch)
    padded_normals = to_padded(normals, None, batch)[0] if batch is not None else normals.view_as(padded)
    k = min(_checks.check_int(k, 3, "k"), padded.shape[1])
    if orient == "disambiguate":
        return restore(_disambiguated(padded.detach(), padded_normals, lengths, k, knn_backend))
    guide = estimate_normals(padded.detach(), MST_GUIDE_SCALE * k, lengths, robust=robust, knn_backend=knn_backend)
    guide = _propagated(padded.detach(), guide, lengths, k, knn_backend)
    agree = (padded_normals.detach() * guide).sum(-1, keepdim=True) >= 0
    return restore(torch.where(agree, padded_normals, -padded_normals))


def _towards(x: torch.Tensor, normals: torch.Tensor, viewpoint) -> torch.Tensor:
    """Each normal turned to face ``viewpoint`` (D,) (the origin if None)."""
    target = (
        torch.zeros(x.shape[-1], dtype=x.dtype, device=x.device)
        if viewpoint is None
        else torch.as_tensor(viewpoint, dtype=x.dtype, device=x.device)
    )
    if target.shape != (x.shape[-1],):
        raise ValueError(f"viewpoint must have shape ({x.shape[-1]},), got {tuple(target.shape)}")
    sign = torch.where(((target - x.detach()) * normals.detach()).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    return normals * sign


def _disambiguated(
    x: torch.Tensor, normals: torch.Tensor, lengths: torch.Tensor, k: int, knn_backend: str
) -> torch.Tensor:
    """PyTorch3D's rule: flip a normal unless at least half of its neighbours lie on its side."""
    idx = knn(x, k, lengths, backend=knn_backend)  # (B, N, k)
    valid = idx >= 0
    neighbours = torch.gather(x, 1, idx.clamp(min=0).view(x.shape[0], -1, 1).expand(-1, -1, x.shape[-1])).view(
        *idx.shape, -1
    )
    ahead = (((neighbours - x[:, :, None]) * normals.detach()[:, :, None]).sum(-1) > 0) & valid
    flip = ahead.sum(-1) < valid.sum(-1) / 2
    return torch.where(flip[..., None], -normals, normals)


def _propagated(
    x: torch.Tensor, normals: torch.Tensor, lengths: torch.Tensor, k: int, knn_backend: str
) -> torch.Tensor:
    """Consistent signs per cloud: a minimum spanning tree of the kNN graph, weights 1 - |n_i .

    n_j| (plus a tiny share of the distance, which breaks the ties of flat regions), walked breadth first from the
    point of largest first coordinate, whose normal is turned to +x.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

    idx = knn(x, k, lengths, backend=knn_backend).cpu().numpy()
    points, n = x.cpu().double().numpy(), normals.detach().cpu().double().numpy()
    signs = np.ones(x.shape[:2])
    for b, length in enumerate(lengths.tolist()):
        if length < 2:
            continue
        rows = np.repeat(np.arange(length), idx.shape[-1])
        cols = idx[b, :length].reshape(-1)
        keep = (cols >= 0) & (cols != rows)
        rows, cols = rows[keep], cols[keep]
        distance = np.linalg.norm(points[b, rows] - points[b, cols], axis=1)
        weight = 1.0 - np.abs((n[b, rows] * n[b, cols]).sum(1)) + 1e-3 * distance / max(distance.max(), 1e-300) + 1e-12
        tree = minimum_spanning_tree(coo_matrix((weight, (rows, cols)), shape=(length, length)))
        tree = tree + tree.T
        count, component = connected_components(tree, directed=False)
        for c in range(count):  # each piece of the graph from its own extreme point
            members = np.flatnonzero(component == c)
            seed = members[np.argmax(points[b, members, 0])]
            order, parent = breadth_first_order(tree, seed, directed=False)
            signs[b, seed] = 1.0 if n[b, seed, 0] >= 0 else -1.0
            for node in order[1:]:
                up = parent[node]
                agree = (n[b, node] * n[b, up]).sum() * signs[b, up] >= 0
                signs[b, node] = 1.0 if agree else -1.0
    return normals * torch.as_tensor(signs, dtype=normals.dtype, device=normals.device)[..., None]
