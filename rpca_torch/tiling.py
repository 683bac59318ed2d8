"""The filter on clouds too large to search at once: spatial tiles with an exact halo.

Each pass runs tile by tile. A tile is a run of points consecutive in Z-order;
its neighbour search looks at the points inside the tile's bounding box
grown by a halo h. h starts from an estimate and grows until every point of the
tile has its k-th neighbour within h, which proves that the halo held all its
true neighbours. So each pass, and the result, equal the untiled run (up to
the order of exact distance ties), while the search memory is that of one tile.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch

from . import _checks
from .auto import auto_settings
from .batching import cloud_frame, compute_dtype
from .neighbors import has_pykdtree, self_first, spatial_order, tree_query
from .options import CloudDecision, DenoiseOptions, DenoisePlan, RPCAResult
from .passes import bias_corrected, rpca_pass, stepped
from .selection import noise_sigma

_log = logging.getLogger("rpca_torch")


@torch.no_grad()
def rpca_denoise_tiled(
    x: torch.Tensor, k: int | str = 16, *, max_tile_points: int = 1_000_000, **options: Any
) -> RPCAResult:
    """:func:`rpca_torch.rpca_denoise` on one large cloud x (N, D), tile by tile.

    The neighbour search is a k-d tree on the CPU (the filter itself runs
    on x's device); no gradients. Memory grows with ``max_tile_points``, not N.

    Takes the options of :func:`rpca_torch.rpca_denoise` (:class:`rpca_torch.DenoiseOptions`,
    checked the same way). k="auto" (with ``iterations`` "auto" or an integer, ``k_candidates``
    and ``noise``, as there) is chosen once for the whole cloud, by the trials
    :func:`rpca_torch.rpca_denoise` makes (on a crop of a large cloud, so the choice is the same),
    and every tile then runs at that size and pass count: the result is the untiled call's, with
    the memory of a tile at the chosen size (which may be 6x the paper's 16). Refused, with the
    reason, are those a tile cannot run exactly: k="adaptive", iterations="auto" with an integer
    k and bias_correction="auto" (whole-cloud statistics or per-tile choices, which would leave
    seams), sharpness_angle and spread (their wider neighbourhood rings), and a knn_backend other
    than "auto", "kdtree" or "pykdtree" (the halo search is a k-d tree: pykdtree's where installed
    and asked for or "auto", else cKDTree).

    Returns:
        :class:`RPCAResult`, points and normals (N, D), as the untiled call gives.
    """
    _checks.check_points(x)
    if x.dim() != 2:
        raise ValueError(f"rpca_denoise_tiled takes one cloud of shape (N, D), got {tuple(x.shape)}")
    if isinstance(k, str) and k != "auto":
        raise ValueError(
            f"rpca_denoise_tiled takes an integer k or 'auto', got {k!r}: a size chosen per point would differ "
            "across a tile's border and leave seams"
        )
    plan = DenoisePlan.validated(k=k, **options)
    max_tile_points = _checks.check_int(max_tile_points, 1, "max_tile_points")
    _checks.check_finite(x, torch.ones(x.shape[0], dtype=torch.bool, device=x.device)[None])
    refuse_untileable(plan.options, "rpca_denoise_tiled", plan.k_mode)
    work = x.to(compute_dtype(x.dtype))
    chosen = plan.k_mode == "auto"
    given_noise = plan.options.noise
    if chosen:
        plan = chosen_plan(work, plan)
    num_points, dim = x.shape
    if num_points < dim:
        return RPCAResult(x.clone(), torch.zeros_like(x))
    k = min(plan.k, num_points)  # a cloud of fewer than k points uses all of them

    everything = torch.ones(1, num_points, dtype=torch.bool, device=x.device)
    centre, scale = cloud_frame(work[None], everything)
    current, normals, order = _tiled_passes(work, centre[0], scale[0], k, max_tile_points, plan.options)
    if _log.isEnabledFor(logging.INFO):
        _log_decision(((work - centre[0]) / scale[0])[order], scale[0], plan, chosen, given_noise)

    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(num_points, device=x.device)
    points = (current[inverse] * scale[0] + centre[0]).to(x.dtype)
    return RPCAResult(points, normals[inverse].to(x.dtype))


def chosen_plan(work: torch.Tensor, plan: DenoisePlan) -> DenoisePlan:
    """The plan of a k="auto" ``plan`` with the size and pass count it gives the one cloud work (N, D).

    work is the cloud in its compute dtype, as :func:`rpca_torch.rpca_denoise` hands it to the
    trials (:func:`rpca_torch.auto.auto_settings`), so the choice is that call's; its final run
    is the fixed plan returned, every other option kept.
    """
    sizes, counts = auto_settings(work[None], torch.tensor([len(work)], device=work.device), plan)
    return plan.fixed_at(int(sizes[0]), int(counts[0]))


def _log_decision(table: torch.Tensor, scale: torch.Tensor, plan: DenoisePlan, chosen: bool, noise) -> None:
    """The INFO record of :func:`rpca_torch.rpca_denoise` for the cloud: table (N, D) in its unit frame and Z-order.

    scale (1, 1): the frame's; noise: the given ``noise`` option (None: estimated on the table, as there).
    """
    if noise is None:
        noise = float(noise_sigma(table) * scale.view(-1)[0])
    decision = CloudDecision(0, 1, plan.k if chosen else None, plan.iterations, noise, None, bool(plan.bias_correction))
    _log.info("%s", decision.describe(), extra={"decision": decision})


def refuse_untileable(o: DenoiseOptions, caller: str, k_mode: str = "fixed") -> None:
    """Raise ValueError for the validated options (``o``) a tiled run (``caller``) cannot give exactly.

    iterations="auto" is taken with k="auto" (``k_mode``), whose trials choose the count once for the cloud.
    """
    refused = {
        "iterations": o.iterations == "auto" and k_mode != "auto",
        "bias_correction": o.bias_correction == "auto",
        "sharpness_angle": o.sharpness_angle is not None,
        "spread": o.spread > 0,
        "knn_backend": o.knn_backend not in ("auto", "kdtree", "pykdtree"),
    }
    for name, bad in refused.items():
        if bad:
            raise ValueError(
                f"{caller} cannot take {name}={getattr(o, name)!r}: it runs the passes tile by tile with "
                "k-d tree neighbourhoods, so an 'auto' rule (whole-cloud statistics), the sharp variant and spread "
                "(wider rings) and other search backends are left to rpca_denoise"
            )


def _tiled_passes(
    work: torch.Tensor, centre: torch.Tensor, scale: torch.Tensor, k: int, max_tile_points: int, o: DenoiseOptions
):
    """Run the passes and the bias correction tile by tile.

    The passes and the bias correction of :func:`rpca_torch.rpca_denoise` (its ``iterate_passes``
    with a fixed k and iteration count) on the cloud work (N, D) in its unit frame (centre (1, D),
    scale (1, 1)), Z-ordered, tile by tile: the filtered table, the last pass's normals and the
    Z-order (N,). Only the arrays still needed are kept while a pass runs: at 10^7 points each
    copy of the table is 120 MB (float32).
    """
    num_points = len(work)
    order = spatial_order(((work - centre) / scale)[None], torch.tensor([num_points], device=work.device))[0]
    current, neighbours, normals = ((work - centre) / scale)[order], None, None  # neighbours: kept if not recomputed
    tiles = [(start, min(start + max_tile_points, num_points)) for start in range(0, num_points, max_tile_points)]
    switches = (o.weighting, o.shift, o.shrink, o.eigen_solver, o.chunk_size, o.params)
    library = tree_library(o.knn_backend)
    for t in range(o.iterations):
        keep = not o.recompute_knn and neighbours is None and (t < o.iterations - 1 or bool(o.bias_correction))
        normals = None  # the previous pass's are not needed while this one runs
        filtered, normals, found = _tiled_pass(current, tiles, (k, library), switches, neighbours, keep)
        neighbours = neighbours if found is None else found
        current = stepped(current, filtered, 1.0 if o.params.steps is None else o.params.steps[t])
        del filtered
    if o.bias_correction:
        normals = None
        second, normals, _ = _tiled_pass(current, tiles, (k, library), switches, neighbours, False)
        current = bias_corrected(current, second, o.params.bias)
    return current, normals, order


def _tiled_pass(table: torch.Tensor, tiles, search: tuple[int, str], switches, reuse, keep: bool):
    """One pass F tile by tile.

    One pass F over the Z-ordered table (N, D), tile by tile, searching neighbourhoods (``search``:
    k and the tree library) unless ``reuse`` gives them; with ``keep``, also returns each tile's
    neighbourhoods (N k int64 in all).
    """
    filtered = torch.empty_like(table)
    normals = torch.empty_like(table)
    values = table.detach().cpu().numpy() if reuse is None else None
    region = _box_of(values) if reuse is None else None
    found, halo = [], None
    for t, (start, end) in enumerate(tiles):
        if reuse is None:
            tile = values[start:end].astype(np.float64)
            neighbours, _, farthest = exact_neighbours(tile, region, *search, halo)
            neighbours = self_first(neighbours.to(table.device), torch.arange(start, end, device=table.device))
            halo = 2.0 * farthest  # the next tile, beside this one in Z-order, starts from this one's reach
        else:
            neighbours = reuse[t]
        filtered[start:end], normals[start:end] = rpca_pass(table, neighbours, *switches)
        if keep:
            found.append(neighbours)
    return filtered, normals, found or None


def _box_of(values: np.ndarray):
    """The region function of :func:`exact_neighbours` for the table's values (N, D), all in memory.

    The box test runs axis by axis on contiguous columns of the compute dtype (comparing them
    with float64 bounds is exact), each axis on the survivors of the one before: 3x faster than
    testing every coordinate of every point (3e6 points, 10 tiles), and no float64 copy of the
    whole table (at 10^7 points, 240 MB less). Points come back as float64, for the k-d tree.
    """
    columns = np.ascontiguousarray(values.T)

    def region(lowest: np.ndarray, highest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inside = np.flatnonzero((columns[0] >= lowest[0]) & (columns[0] <= highest[0]))
        for axis in range(1, len(columns)):
            kept = columns[axis][inside]
            inside = inside[(kept >= lowest[axis]) & (kept <= highest[axis])]
        return values[inside].astype(np.float64), inside

    return region


def tree_library(knn_backend: str) -> str:
    """The k-d tree of a tiled search for the validated ``knn_backend`` ("auto", "kdtree" or "pykdtree")."""
    return "pykdtree" if knn_backend in ("auto", "pykdtree") and has_pykdtree() else "kdtree"


def exact_neighbours(
    tile: np.ndarray, region, k: int, library: str = "kdtree", halo: float | None = None
) -> tuple[torch.Tensor, np.ndarray, float]:
    """The exact k nearest neighbours of each point of a tile, searched in a halo around it.

    Args:
        tile: (n, D) float64 points of the tile, n >= 1.
        region: function (lowest (D,), highest (D,)) -> (points (R, D), ids (R,)): every point of
            the whole cloud inside that closed box (the tile's own points included), and their ids.
        k: neighbours per point, at most the whole cloud's size.
        library: the k-d tree, "kdtree" (scipy's cKDTree) or "pykdtree" (the same neighbours).
        halo: where h starts (a guess from a neighbouring tile or an earlier pass), else at twice
            the tile's own k-th neighbour distance over a sample (which costs a tree of the tile).

    The box is the tile's bounding box grown by a halo h: it holds every point within h of the
    tile. h grows until every point of the tile has its k-th neighbour within h; then no true
    neighbour can lie outside the box, so the neighbourhoods are those of the whole cloud (up to
    the order of exact distance ties). The guess decides only the work, never the result.

    Returns:
        (n, k) int64 ids of each point's neighbours, nearest first (self_first is the caller's),
        the points (R, D) of the region they were found in, and the largest k-th neighbour
        distance over the tile.
    """
    lowest, highest = tile.min(0), tile.max(0)
    halo = _halo_estimate(tile, k, library) if halo is None else halo
    while True:
        points, ids = region(lowest - halo, highest + halo)
        if len(points) < k:  # a sparse corner: widen until the box holds k points at all
            halo = 2.0 * halo if halo > 0 else 1.0
            continue
        kth, local = tree_query(points, tile, k, library)
        farthest = kth.max()
        if farthest <= halo:  # every k-th neighbour lies within the halo: none is missing
            return torch.from_numpy(np.asarray(ids)[local]), points, float(farthest)
        halo = farthest  # >= each point's true k-th distance, so the next round is exact


def _halo_estimate(tile: np.ndarray, k: int, library: str) -> float:
    """Twice the largest k-th neighbour distance within the tile (n, D) over a sample of its points."""
    sample = tile[np.random.default_rng(0).choice(len(tile), min(len(tile), 2048), replace=False)]
    return 2.0 * float(np.max(tree_query(tile, sample, min(k, len(tile)), library)[0]))
