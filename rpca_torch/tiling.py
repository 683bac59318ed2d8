"""The filter on clouds too large to search at once: spatial tiles with an exact halo.

Each pass runs tile by tile. A tile is a run of points consecutive in Z-order;
its neighbour search looks at the points inside the tile's bounding box
grown by a halo h. h starts from an estimate and grows until every point of the
tile has its k-th neighbour within h, which proves that the halo held all its
true neighbours. So each pass, and the result, equal the untiled run (up to
the order of exact distance ties), while the search memory is that of one tile.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from . import _checks
from .batching import cloud_frame, compute_dtype
from .functional import DenoiseOptions, DenoisePlan, RPCAResult, bias_corrected, rpca_pass, stepped
from .neighbors import self_first, spatial_order


@torch.no_grad()
def rpca_denoise_tiled(x: torch.Tensor, k: int = 16, *, max_tile_points: int = 1_000_000, **options: Any) -> RPCAResult:
    """:func:`rpca_torch.rpca_denoise` on one large cloud x (N, D), tile by tile.

    The neighbour search is scipy's cKDTree on the CPU (the filter itself runs
    on x's device); no gradients. Memory grows with ``max_tile_points``, not N.

    Takes the options of :func:`rpca_torch.rpca_denoise` (:class:`rpca_torch.DenoiseOptions`,
    checked the same way) and refuses, with the reason, those a tile cannot run exactly:
    k="auto" or "adaptive", iterations="auto" and bias_correction="auto" (whole-cloud
    statistics or per-tile choices, which would leave seams), sharpness_angle (its wider
    neighbourhood rings), and a knn_backend other than "auto" or "kdtree".

    Returns:
        :class:`RPCAResult`, points and normals (N, D), as the untiled call gives.
    """
    _checks.check_points(x)
    if x.dim() != 2:
        raise ValueError(f"rpca_denoise_tiled takes one cloud of shape (N, D), got {tuple(x.shape)}")
    if isinstance(k, str):
        raise ValueError(
            f"rpca_denoise_tiled takes an integer k, got {k!r}: a size chosen per tile would differ between "
            "neighbouring tiles and leave seams; choose it once with rpca_torch.auto_k on a spatial crop of the cloud "
            "(a crop keeps the density, a random subsample would not)"
        )
    plan = DenoisePlan.validated(k=k, **options)
    refuse_untileable(plan.options, "rpca_denoise_tiled")
    max_tile_points = _checks.check_int(max_tile_points, 1, "max_tile_points")
    _checks.check_finite(x, torch.ones(x.shape[0], dtype=torch.bool, device=x.device)[None])
    num_points, dim = x.shape
    if num_points < dim:
        return RPCAResult(x.clone(), torch.zeros_like(x))
    k = min(plan.k, num_points)  # a cloud of fewer than k points uses all of them

    work = x.to(compute_dtype(x.dtype))
    everything = torch.ones(1, num_points, dtype=torch.bool, device=x.device)
    centre, scale = cloud_frame(work[None], everything)
    table = (work - centre[0]) / scale[0]
    order = spatial_order(table[None], torch.tensor([num_points], device=x.device))[0]
    current, normals = _tiled_passes(table[order], k, max_tile_points, plan.options)

    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(num_points, device=x.device)
    points = (current[inverse] * scale[0] + centre[0]).to(x.dtype)
    return RPCAResult(points, normals[inverse].to(x.dtype))


def refuse_untileable(o: DenoiseOptions, caller: str) -> None:
    """Raise ValueError for the validated options (``o``) a tiled run (``caller``) cannot give exactly."""
    refused = {
        "iterations": o.iterations == "auto",
        "bias_correction": o.bias_correction == "auto",
        "sharpness_angle": o.sharpness_angle is not None,
        "knn_backend": o.knn_backend not in ("auto", "kdtree"),
    }
    for name, bad in refused.items():
        if bad:
            raise ValueError(
                f"{caller} cannot take {name}={getattr(o, name)!r}: it runs the passes tile by tile with "
                "cKDTree neighbourhoods, so an 'auto' rule (whole-cloud statistics), the sharp variant (wider rings) "
                "and other search backends are left to rpca_denoise"
            )


def _tiled_passes(table: torch.Tensor, k: int, max_tile_points: int, o: DenoiseOptions):
    """Run the passes and the bias correction tile by tile.

    The passes and the bias correction of :func:`rpca_torch.rpca_denoise` (its ``_iterate``
    with a fixed k and iteration count) on the Z-ordered table (N, D), tile by tile: the
    filtered table and the last pass's normals.
    """
    num_points = len(table)
    tiles = [(start, min(start + max_tile_points, num_points)) for start in range(0, num_points, max_tile_points)]
    switches = (o.weighting, o.shift, o.shrink, o.eigen_solver, o.chunk_size, o.params)
    current, neighbours = table, None  # neighbours: the first pass's, kept where recompute_knn is off
    for t in range(o.iterations):
        keep = not o.recompute_knn and neighbours is None and (t < o.iterations - 1 or bool(o.bias_correction))
        filtered, normals, found = _tiled_pass(current, tiles, k, switches, neighbours, keep)
        neighbours = neighbours if found is None else found
        current = stepped(current, filtered, 1.0 if o.params.steps is None else o.params.steps[t])
    if o.bias_correction:
        second, normals, _ = _tiled_pass(current, tiles, k, switches, neighbours, False)
        current = bias_corrected(current, second, o.params.bias)
    return current, normals


def _tiled_pass(table: torch.Tensor, tiles, k: int, switches, reuse, keep: bool):
    """One pass F tile by tile.

    One pass F over the Z-ordered table (N, D), tile by tile, searching neighbourhoods unless
    ``reuse`` gives them; with ``keep``, also returns each tile's neighbourhoods (N k int64 in all).
    """
    filtered = torch.empty_like(table)
    normals = torch.empty_like(table)
    points = table.cpu().double().numpy() if reuse is None else None
    found = []
    for t, (start, end) in enumerate(tiles):
        if reuse is None:
            neighbours = exact_neighbours(points[start:end], _box_of(points), k)[0].to(table.device)
            neighbours = self_first(neighbours, torch.arange(start, end, device=table.device))
        else:
            neighbours = reuse[t]
        filtered[start:end], normals[start:end] = rpca_pass(table, neighbours, *switches)
        if keep:
            found.append(neighbours)
    return filtered, normals, found or None


def _box_of(points: np.ndarray):
    """The region function of :func:`exact_neighbours` for points (N, D) all in memory."""

    def region(lowest: np.ndarray, highest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inside = np.flatnonzero(((points >= lowest) & (points <= highest)).all(1))
        return points[inside], inside

    return region


def exact_neighbours(tile: np.ndarray, region, k: int) -> tuple[torch.Tensor, np.ndarray]:
    """The exact k nearest neighbours of each point of a tile, searched in a halo around it.

    Args:
        tile: (n, D) float64 points of the tile, n >= 1.
        region: function (lowest (D,), highest (D,)) -> (points (R, D), ids (R,)): every point of
            the whole cloud inside that closed box (the tile's own points included), and their ids.
        k: neighbours per point, at most the whole cloud's size.

    The box is the tile's bounding box grown by a halo h: it holds every point within h of the
    tile. h starts at twice the tile's own k-th neighbour distance (over a sample) and grows
    until every point of the tile has its k-th neighbour within h; then no true neighbour can lie
    outside the box, so the neighbourhoods are those of the whole cloud (up to the order of exact
    distance ties).

    Returns:
        (n, k) int64 ids of each point's neighbours, nearest first (self_first is the caller's),
        and the points (R, D) of the region they were found in.
    """
    from scipy.spatial import cKDTree

    lowest, highest = tile.min(0), tile.max(0)
    halo = _halo_estimate(tile, k)
    while True:
        points, ids = region(lowest - halo, highest + halo)
        if len(points) < k:  # a sparse corner: widen until the box holds k points at all
            halo = 2.0 * halo if halo > 0 else 1.0
            continue
        dist, local = cKDTree(points).query(tile, k=k, workers=-1)
        dist, local = dist.reshape(len(tile), k), local.reshape(len(tile), k)
        farthest = dist[:, -1].max()
        if farthest <= halo:  # every k-th neighbour lies within the halo: none is missing
            return torch.from_numpy(np.asarray(ids)[local]), points
        halo = farthest  # >= each point's true k-th distance, so the next round is exact


def _halo_estimate(tile: np.ndarray, k: int) -> float:
    """Twice the largest k-th neighbour distance within the tile (n, D) over a sample of its points."""
    from scipy.spatial import cKDTree

    sample = tile[np.random.default_rng(0).choice(len(tile), min(len(tile), 2048), replace=False)]
    dist = cKDTree(tile).query(sample, k=min(k, len(tile)))[0]
    return 2.0 * float(np.max(dist))
