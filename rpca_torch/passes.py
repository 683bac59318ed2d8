"""The filter's passes over a padded batch.

One pass F (:func:`rpca_pass`, the sharp variant's too), the layout of a batch's rows (:class:`FilterBatch`),
the iterations and the bias correction.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch.profiler import record_function

from .adaptive import (
    MAD_TO_SIGMA,
    candidate_scores,
    choose_sizes,
    cloud_medians,
    noise_scale,
    prefix_eigenvalues,
    truncate,
)
from .batching import cloud_frame, compute_dtype, gather_centred, gather_rows, lengths_to_mask
from .linalg import resolve_eigen_solver, smallest_eigenpair, weighted_mean_cov
from .neighbors import knn_padded, spatial_order
from .options import DEFAULT_CHUNK_SIZE, PAPER_PARAMS, CloudDecision, DenoisePlan, FilterParams, noise_per_cloud
from .selection import noise_sigma
from .stages import (
    Strength,
    best_plane,
    feature_shift,
    filtered_normal,
    normal_agreement,
    plane_agreement,
    planes_projection,
    robust_weights,
    shrink_back,
    spread_step,
)

_log = logging.getLogger("rpca_torch")

# iterations="auto": a cloud is done when its noise ratio (noise level over neighbourhood radius)
# falls below AUTO_NOISE_RATIO, or stalls (falls by less than 1 - AUTO_STALL in a pass) below
# AUTO_BIAS_RATIO, within AUTO_MAX_ITERATIONS passes; bias_correction="auto" corrects a cloud whose
# ratio ends below AUTO_BIAS_RATIO. Calibrated on synthetic shapes, checked on real ones (docs/beyond.md).
AUTO_NOISE_RATIO = 0.06
AUTO_BIAS_RATIO = 0.1
AUTO_STALL = 0.85
AUTO_MAX_ITERATIONS = 5
# sharpness_angle: rounds of bilateral normal filtering before the position update, the nearest
# neighbours whose planes that update averages, the width of the residual kernel in standard
# deviations, and the rings of neighbours over which the smallest fit residual sets that deviation
# (docs/edges.md says how they were set and what they give).
SHARP_NORMAL_ROUNDS = 4
SHARP_PLANES = 64
SHARP_RESIDUAL_SCALE = 20.0
SHARP_VARIANCE_RINGS = 3
# sharpness_angle: the normals returned are re-estimated on the output points: robust fits of each
# point's SHARP_OUTPUT_FIT nearest, each point taking the plane, of the fits of its
# SHARP_OUTPUT_CANDIDATES nearest, that best explains it (stages.best_plane, its squared residual
# weighted by SHARP_OUTPUT_RESIDUAL_WEIGHT), then SHARP_NORMAL_ROUNDS rounds of bilateral filtering
# over the SHARP_OUTPUT_FIT nearest. Set on the 20K cube, octahedron, fandisk and Icosahedron of
# benchmarks/edges.py at 1 and 2 % noise; docs/edges.md gives what they cost on the bunny.
SHARP_OUTPUT_FIT = 32
SHARP_OUTPUT_CANDIDATES = 96
SHARP_OUTPUT_RESIDUAL_WEIGHT = 0.5
# spread: each round pushes a point by its SPREAD_NEIGHBOURS nearest (found once, on the output), through
# a Gaussian of SPREAD_WIDTH times its cloud's median distance to the nearest (stages.spread_step). Set in
# one-off runs on the meshes and PU-Net clouds of benchmarks/quality.py, not held out (docs/beyond_the_paper.md).
SPREAD_NEIGHBOURS = 8
SPREAD_WIDTH = 1.5


def rpca_pass(
    points: torch.Tensor,
    neighbours: torch.Tensor,
    weighting: str = "inverse",
    shift: bool = True,
    shrink: bool = True,
    eigen_solver: str = "auto",
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    params: FilterParams = PAPER_PARAMS,
    sharpness_angle: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One pass F of the filter (steps 1-5) over a set of neighbourhoods.

    Args:
        points: (P, D) table of points.
        neighbours: (M, k) indices into ``points``, -1 for an empty slot;
            column 0 is the point being filtered, sorted as :func:`knn` returns.
        weighting: "inverse" or "uniform", as in :class:`DenoiseOptions`.
        shift: apply the feature-preserving shift (step 4).
        shrink: apply the shrinkage prevention (step 5).
        eigen_solver: "auto", "eigh" or "closed_form", as in :class:`DenoiseOptions`.
        chunk_size: neighbourhoods processed at once; bounds the temporaries
            to about 40 * chunk_size * k * D bytes without changing the result.
        params: weight_exponent, shift and shrink strengths (:class:`FilterParams`).
        sharpness_angle: None (the paper), or the sharp variant's angle in degrees: steps 4-5 give
            way to :func:`_sharp_update`. A neighbour filtered in no row of this call (absent from
            column 0 of ``neighbours``) counts as having no normal.

    Returns:
        filtered points (M, D) and unit normals (M, D), zero where the
        neighbourhood has no extent.
    """
    if neighbours.shape[0] == 0:
        return points.new_zeros(0, points.shape[-1]), points.new_zeros(0, points.shape[-1])
    if sharpness_angle is not None:  # the sharp update needs only the fits' normals and residuals
        shift = shrink = False
    solver = resolve_eigen_solver(eigen_solver, points.shape[-1])
    filtered, normals, variances = _fits(points, neighbours, weighting, shift, shrink, solver, chunk_size, params)
    if sharpness_angle is not None:
        return _sharp_update(points, neighbours, normals, variances, sharpness_angle, chunk_size)
    return filtered, normals


def _fits(points, neighbours, weighting, shift, shrink, solver, chunk_size: int, params: FilterParams):
    """:func:`_pass_chunk` over the neighbourhoods (M, k) of ``points``, ``chunk_size`` at a time.

    Returns the fitted points (M, D), unit normals (M, D) and residual variances (M,); M > 0.
    """
    complete = bool((neighbours >= 0).all())
    pieces = [
        _pass_chunk(points, neighbours[start : start + chunk_size], complete, weighting, shift, shrink, solver, params)
        for start in range(0, neighbours.shape[0], chunk_size)
    ]
    return tuple(torch.cat(piece) for piece in zip(*pieces, strict=True))


def _sharp_update(
    points: torch.Tensor,
    neighbours: torch.Tensor,
    normals: torch.Tensor,
    variances: torch.Tensor,
    sharpness_angle: float,
    chunk_size: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The sharp variant of steps 4-5.

    The sharp variant of steps 4-5: SHARP_NORMAL_ROUNDS rounds of bilateral normal filtering
    (:func:`filtered_normal`), then each point moved onto the planes of its SHARP_PLANES nearest
    neighbours that share its side of an edge (:func:`planes_projection`). A neighbour counts by
    the agreement of its normal (:func:`normal_agreement`) times how near its plane passes
    (:func:`plane_agreement`) on the scale of the smallest residual variance of the fits within
    SHARP_VARIANCE_RINGS rings of neighbours. On a noiseless piecewise-planar cloud that variance is
    0 wherever a face has a point whose whole neighbourhood lies on it, only planes through p count,
    and the cloud is a fixed point.

    Args:
        points: (P, D) table of points.
        neighbours: (M, k) rows into it, column 0 the point.
        normals: (M, D) the robust fit's unit normals of the M neighbourhoods.
        variances: (M,) the residual variances of those fits (their smallest eigenvalues).
        sharpness_angle: the normal kernel's angle in degrees, in (0, 90).
        chunk_size: neighbourhoods processed at once (bounds memory, never the result).

    Returns:
        moved points (M, D) and filtered normals (M, D).
    """
    owners = neighbours[:, 0]
    mask = None if bool((neighbours >= 0).all()) else neighbours >= 0
    safe = neighbours.clamp(min=0)
    for _ in range(SHARP_VARIANCE_RINGS):  # the noise scale: the most planar fit within these rings
        table = variances.new_full(points.shape[:1], math.inf).index_put((owners,), variances)
        near = gather_rows(table, safe)
        variances = (near if mask is None else torch.where(mask, near, math.inf)).amin(1)
    chunks = [slice(start, start + chunk_size) for start in range(0, len(neighbours), chunk_size)]
    normals = _bilateral_rounds(points, owners, safe, mask, normals, variances, chunks, sharpness_angle)
    table = points.new_zeros(points.shape).index_put((owners,), normals)
    width = min(SHARP_PLANES, safe.shape[1])
    moved = []
    for rows in chunks:
        near_normals, weights, _ = _agreement(
            points, table, normals, variances, safe, mask, rows, width, sharpness_angle
        )
        moved.append(
            planes_projection(
                gather_rows(points, owners[rows]), gather_rows(points, safe[rows, :width]), near_normals, weights
            )
        )
    return torch.cat(moved), normals


def _bilateral_rounds(points, owners, safe, mask, normals, variances, chunks: list, angle: float) -> torch.Tensor:
    """SHARP_NORMAL_ROUNDS rounds of bilateral filtering (:func:`filtered_normal`) of ``normals`` (M, D).

    Over the neighbourhoods ``safe`` (M, w) (rows of ``points``, ``mask`` their real slots) of the
    rows ``owners`` (M,), weighted by :func:`_agreement` (``variances`` (M,), or None for the normal
    kernel alone); ``chunks`` slice the M rows.
    """
    for _ in range(SHARP_NORMAL_ROUNDS):
        table = points.new_zeros(points.shape).index_put((owners,), normals)  # every point's normal
        normals = torch.cat(
            [
                filtered_normal(*_agreement(points, table, normals, variances, safe, mask, rows, safe.shape[1], angle))
                for rows in chunks
            ]
        )
    return normals


def _sharp_output_normals(points: torch.Tensor, neighbours: torch.Tensor, plan: DenoisePlan) -> torch.Tensor:
    """The sharp variant's normals of its output: each point's best plane among its neighbours' fits.

    Robust fits (steps 1-3) of the SHARP_OUTPUT_FIT nearest of every row; each row takes the normal
    of :func:`best_plane` among the fits of its SHARP_OUTPUT_CANDIDATES nearest, then
    :func:`_bilateral_rounds` over its SHARP_OUTPUT_FIT nearest (normal kernel only: the output
    has no noise scale left to weigh residuals by).

    Args:
        points: (P, D) table of the output points.
        neighbours: (M, SHARP_OUTPUT_CANDIDATES) sorted rows into it, column 0 the point, -1 empty.
        plan: the call's plan (weighting, eigen solver, chunk size, parameters, sharpness angle).

    Returns:
        (M, D) unit normals, zero where no fit has extent.
    """
    solver = resolve_eigen_solver(plan.eigen_solver, points.shape[-1])
    fit = neighbours[:, :SHARP_OUTPUT_FIT]
    centres, normals, variances = _fits(points, fit, plan.weighting, False, False, solver, plan.chunk_size, plan.params)
    chunks = [slice(start, start + plan.chunk_size) for start in range(0, len(neighbours), plan.chunk_size)]
    owners = neighbours[:, 0]
    tables = [points.new_zeros(points.shape).index_put((owners,), values) for values in (centres, normals)]
    variance_table = variances.new_full(points.shape[:1], math.inf).index_put((owners,), variances)
    mask = None if bool((neighbours >= 0).all()) else neighbours >= 0
    safe = neighbours.clamp(min=0)
    normals = torch.cat(
        [
            best_plane(
                gather_rows(points, owners[rows]),
                gather_rows(tables[0], safe[rows]),
                gather_rows(tables[1], safe[rows]),
                gather_rows(variance_table, safe[rows]),
                None if mask is None else mask[rows],
                SHARP_OUTPUT_RESIDUAL_WEIGHT,
            )
            for rows in chunks
        ]
    )
    fit_mask = None if mask is None else mask[:, :SHARP_OUTPUT_FIT]
    return _bilateral_rounds(
        points, owners, safe[:, :SHARP_OUTPUT_FIT], fit_mask, normals, None, chunks, plan.sharpness_angle
    )


def _agreement(points, normal_table, normals, variances, safe, mask, rows: slice, width: int, angle: float):
    """The neighbours' normals and weights of the sharp variant's kernels.

    For the neighbourhoods ``rows`` cut to ``width``: the neighbours' normals (m, width, D) from
    ``normal_table`` (P, D), each neighbour's weight (m, width) (normal times plane agreement; the
    normal's alone where ``variances`` is None) and the signs (m, width) that orient its normal like
    the point's.
    """
    near = safe[rows, :width]
    near_normals = gather_rows(normal_table, near)
    psi, signs = normal_agreement(normals[rows], near_normals, None if mask is None else mask[rows, :width], angle)
    if variances is None:
        return near_normals, psi, signs
    near_points = gather_rows(points, near)
    rho = plane_agreement(near_points[:, 0], near_points, near_normals, variances[rows], SHARP_RESIDUAL_SCALE)
    return near_normals, psi * rho, signs


def _pass_chunk(points, neighbours, complete: bool, weighting, shift, shrink, solver, params: FilterParams):
    """:func:`rpca_pass` on one chunk of neighbourhoods; ``complete``: no empty slots.

    The profiler ranges name the stages that benchmarks/speed.py times.
    """
    with record_function("rpca_torch.statistics"):
        mask, _, mean, centred = gather_centred(points, neighbours, complete)  # centred: relative to m
        weights = robust_weights(centred, mask, weighting, params.weight_exponent)
        weighted_mean, cov = weighted_mean_cov(centred, weights)
    with record_function("rpca_torch.eigen"):
        variance, normal = smallest_eigenpair(cov, solver)
    with record_function("rpca_torch.stages"):
        fitted = feature_shift(weighted_mean, normal, params.shift) if shift else weighted_mean
        if shrink:
            fitted = shrink_back(centred[:, 0], fitted, normal, params.shrink)
        has_extent = cov.detach().abs().amax((-2, -1)) > 0
        return mean + fitted, normal * has_extent[:, None], variance


class _Layout(NamedTuple):
    """A padded batch laid out for the filter.

    A padded batch (B, N, D) laid out for the filter: its filtered rows (the real points of
    clouds with at least D points) in the unit frame, in Z-order so that neighbourhoods lie close
    in memory.
    """

    table: torch.Tensor  # (B N, D) every row, sorted, in the unit frame (padding rows zero)
    order: torch.Tensor  # (B, N) original index of each sorted row
    active: torch.Tensor  # (B, N) filtered rows, in the original order
    active_lengths: torch.Tensor  # (B,) filtered rows per cloud
    rows: torch.Tensor  # (M,) flat indices of the filtered rows in ``table``
    centre: torch.Tensor  # (B, 1, D) and scale (B, 1, 1): the unit frame
    scale: torch.Tensor


def _layout(work: torch.Tensor, lengths: torch.Tensor) -> _Layout:
    batch_size, num_points, dim = work.shape
    active_lengths = torch.where(lengths >= dim, lengths, 0)
    active = lengths_to_mask(active_lengths, num_points)
    centre, scale = cloud_frame(work.detach(), active)
    normalised = torch.where(active[..., None], (work - centre) / scale, 0.0)
    order = spatial_order(normalised.detach(), active_lengths)  # (B, N), active rows first
    table = torch.gather(normalised, 1, order[..., None].expand(-1, -1, dim)).reshape(-1, dim)
    rows = active.reshape(-1).nonzero()[:, 0]
    return _Layout(table, order, active, active_lengths, rows, centre, scale)


def _search(current: torch.Tensor, layout: _Layout, width: int, backend: str) -> torch.Tensor:
    """(M, width) sorted neighbours, as rows of ``current`` (B N, D), of the filtered rows."""
    batch_size, num_points = layout.order.shape
    with torch.no_grad(), record_function("rpca_torch.knn"):
        current_padded = current.detach().view(batch_size, num_points, -1)
        idx = knn_padded(current_padded, layout.active_lengths, width, backend, z_ordered=True)
        if batch_size > 1:  # per-cloud indices -> rows of the table
            offsets = torch.arange(batch_size, device=current.device).view(-1, 1, 1) * num_points
            idx = torch.where(idx >= 0, idx + offsets, -1)
        idx = idx.view(-1, width)
        return idx if layout.rows.numel() == batch_size * num_points else idx[layout.rows]


class FilterBatch:
    """A validated padded batch and the operations the passes need on its rows.

    A validated padded batch (B, N, D) laid out for the filter (:class:`_Layout`), with the
    operations on its M filtered rows that the passes need.
    """

    def __init__(self, x: torch.Tensor, lengths: torch.Tensor, plan: DenoisePlan) -> None:
        self.plan = plan
        self.batch_size, self.num_points, self.dim = x.shape
        self.layout = _layout(x.to(compute_dtype(x.dtype)), lengths)
        rows = self.layout.rows
        self.cloud_of_row = rows // self.num_points  # (M,)
        self.every_row_active = rows.numel() == self.batch_size * self.num_points
        # A cloud of fewer than k points uses all of them: k beyond N only adds empty slots.
        self.search_k = plan.k if plan.k_mode != "fixed" else min(plan.k, self.num_points)

    def neighbourhoods(self, current: torch.Tensor, width: int | None = None) -> torch.Tensor:
        """(M, width) sorted neighbours of the rows in ``current`` (B N, D); for k="adaptive", cut per row."""
        plan = self.plan
        idx = _search(current, self.layout, width or self.search_k, plan.knn_backend)
        if plan.k_mode == "adaptive":
            with torch.no_grad():
                usable = [c for c in plan.candidates if c <= idx.shape[1]]
                scores = candidate_scores(_prefix_eigenvalues(current, idx, usable, plan.chunk_size), plan.k_criterion)
                idx = truncate(
                    idx, choose_sizes(scores, usable, plan.k_criterion, (idx >= 0).sum(1), self.cloud_of_row)
                )
        return idx

    def noise_levels(self, current: torch.Tensor) -> torch.Tensor:
        """Each cloud's noise sigma (B,), in the input's units: the given ``noise``, else estimated."""
        if self.plan.options.noise is not None:
            return noise_per_cloud(self.plan.options.noise, self.batch_size, current)
        return self.unit_noise_levels(current) * self.layout.scale.view(-1)

    def unit_noise_levels(self, current: torch.Tensor) -> torch.Tensor:
        """Each cloud's estimated noise sigma (B,), in its unit frame.

        :func:`rpca_torch.selection.noise_sigma` of each cloud's filtered rows of ``current`` (B N, D),
        the estimate k="auto" chooses with (on a sphere of 5K to 50K points at 1-3 % noise, about
        0.9-1.1 sigma); 0 for a cloud too small to filter.
        """
        rows = current.detach().view(self.batch_size, self.num_points, -1)
        return torch.stack([noise_sigma(rows[b, :n]) for b, n in enumerate(self.layout.active_lengths.tolist())])

    def sized(self, neighbours: torch.Tensor, sizes: torch.Tensor | None) -> torch.Tensor:
        """Neighbours (M, K) cut to their cloud's size (sizes (B,), k="auto"); unchanged for None."""
        if sizes is None:
            return neighbours
        row_sizes = sizes[self.cloud_of_row]
        widest = int(row_sizes.max()) if len(row_sizes) else 1
        if bool((row_sizes == widest).all()):  # one size: a plain slice keeps the fast, unmasked pass
            return neighbours[:, :widest].contiguous()
        return truncate(neighbours, row_sizes)[:, :widest]

    def on_rows(self, current: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """``current`` (B N, ...) with its filtered rows replaced by ``values`` (M, ...)."""
        return values if self.every_row_active else current.index_put((self.layout.rows,), values)

    def row_mask(self, per_row: torch.Tensor) -> torch.Tensor:
        """(B N, 1) bool of the table from (M,) bool of the filtered rows (False elsewhere)."""
        return self.on_rows(per_row.new_zeros(self.layout.table.shape[0]), per_row)[:, None]

    def filter_pass(self, current: torch.Tensor, neighbours: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One pass F on the filtered rows: the table (B N, D) filtered, and its normals."""
        plan = self.plan
        filtered, normals = rpca_pass(
            current,
            neighbours,
            plan.weighting,
            plan.shift,
            plan.shrink,
            plan.eigen_solver,
            plan.chunk_size,
            plan.params,
            plan.sharpness_angle,
        )
        return self.on_rows(current, filtered), self.on_rows(torch.zeros_like(current), normals)

    def output_normals(self, current: torch.Tensor) -> torch.Tensor:
        """The sharp variant's normals (B N, D) of the output points ``current``, by :func:`_sharp_output_normals`."""
        if self.layout.rows.numel() == 0:  # every cloud too small to filter
            return torch.zeros_like(current)
        neighbours = _search(current, self.layout, SHARP_OUTPUT_CANDIDATES, self.plan.knn_backend)
        return self.on_rows(torch.zeros_like(current), _sharp_output_normals(current, neighbours, self.plan))

    def spread(self, current: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        """``current`` (B N, D) after ``plan.spread`` rounds of :func:`rpca_torch.stages.spread_step` on its rows.

        The neighbours are searched once, on ``current``; each round moves every row from the positions of
        the round before. The kernel width is SPREAD_WIDTH times the cloud's median distance to the nearest.
        """
        rows, chunk = self.layout.rows, self.plan.chunk_size
        if rows.numel() == 0:
            return current
        neighbours = _search(current, self.layout, SPREAD_NEIGHBOURS + 1, self.plan.knn_backend)[:, 1:]
        mask = neighbours >= 0
        safe = neighbours.clamp(min=0)
        # a filtered cloud has D >= 2 points besides each one: column 0 is never empty
        nearest = (current[safe[:, 0]] - current[rows]).norm(dim=-1)
        width = SPREAD_WIDTH * cloud_medians(nearest, self.cloud_of_row, self.batch_size)[self.cloud_of_row]
        complete = bool(mask.all())
        row_normals = normals[rows]
        for _ in range(self.plan.spread):
            moved = [
                spread_step(
                    gather_rows(current, rows[i : i + chunk]),
                    gather_rows(current, safe[i : i + chunk]),
                    row_normals[i : i + chunk],
                    width[i : i + chunk],
                    None if complete else mask[i : i + chunk],
                )
                for i in range(0, len(rows), chunk)
            ]
            current = self.on_rows(current, torch.cat(moved))
        return current

    def noise_ratio(self, current: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        """Per row (M,), its cloud's noise level (MAD_TO_SIGMA median plane residual) over its median radius."""
        residual, radius = noise_scale(current.detach(), neighbours)
        noise = MAD_TO_SIGMA * cloud_medians(residual, self.cloud_of_row, self.batch_size)
        radius = cloud_medians(radius, self.cloud_of_row, self.batch_size).clamp_min(torch.finfo(current.dtype).tiny)
        return (noise / radius)[self.cloud_of_row]

    def restore(
        self, x: torch.Tensor, current: torch.Tensor, normals: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The table's points and normals (B N, D) back in x's order, frame and dtype (B, N, D)."""
        order, active = self.layout.order, self.layout.active
        inverse = torch.empty_like(order).scatter_(
            1, order, torch.arange(self.num_points, device=x.device).expand_as(order)
        )
        unsort = inverse[..., None].expand(-1, -1, self.dim)
        shape = (self.batch_size, self.num_points, self.dim)
        points = torch.gather(current.view(shape), 1, unsort) * self.layout.scale + self.layout.centre
        points = torch.where(active[..., None], points.to(x.dtype), x)
        _check_representable(points.detach(), active, x.dtype)
        return points, torch.gather(normals.view(shape), 1, unsort).to(x.dtype)


@dataclass
class _PassState:
    """Where the passes stand.

    Per row (M,): ratio (the noise ratio, where estimated), running (the row's cloud still iterates), passes (kept so
    far, for the log); per cloud (B,): sizes (k="auto": the chosen size, which the bias correction's pass keeps too:
    the bootstrap estimates the bias of the same operator). neighbours: the full search.
    """

    current: torch.Tensor
    normals: torch.Tensor
    neighbours: torch.Tensor
    ratio: torch.Tensor | None
    sizes: torch.Tensor | None
    running: torch.Tensor
    passes: torch.Tensor
    noise: torch.Tensor | None = None  # (B,) the input's noise sigma, estimated only for the INFO log


def bias_corrected_as_planned(
    batch: FilterBatch, current: torch.Tensor, second: torch.Tensor, corrected: torch.Tensor | None
) -> torch.Tensor:
    """The bootstrap correction of the passes' points ``current`` (B N, D) by their next pass ``second``.

    With bias_correction="auto" only on the rows ``corrected`` (M,) bool marks (their noise ratio
    ended below AUTO_BIAS_RATIO); otherwise on every row by :func:`bias_corrected` (``corrected`` may be None).
    """
    if batch.plan.bias_correction == "auto":
        beta = batch.on_rows(torch.zeros_like(current[:, :1]), corrected.to(current.dtype)[:, None])
        return current + beta * (current - second)
    return bias_corrected(current, second, batch.plan.params.bias)


def stepped(current: torch.Tensor, filtered: torch.Tensor, step: Strength) -> torch.Tensor:
    """Current (..., D) moved a step towards a pass's output filtered (..., D).

    current + step (filtered - current); filtered itself for the paper's step 1 (its bits).
    """
    if isinstance(step, float) and step == 1.0:
        return filtered
    return current + step * (filtered - current)


def bias_corrected(current: torch.Tensor, second: torch.Tensor, bias: Strength) -> torch.Tensor:
    """The bootstrap correction of current (..., D) by the second pass's output second (..., D).

    current + bias (current - second); for bias 1 the paper's 2 P1 - F(P1), written as such (its bits).
    """
    if isinstance(bias, float) and bias == 1.0:
        return 2.0 * current - second
    return current + bias * (current - second)


def iterate_passes(batch: FilterBatch, plan: DenoisePlan, settings: tuple | None, log: bool) -> _PassState:
    """Run the passes before the bias correction.

    The passes before the bias correction: plan.iterations of them; with k="auto" each cloud's own
    size and count (``settings``, per cloud (B,) each); or, for iterations="auto" with an integer k,
    as the noise ratio decides (:func:`_ratio_stop`).
    """
    table = batch.layout.table
    sizes, counts = settings if settings is not None else (None, None)
    width = int(sizes.max()) if sizes is not None and len(sizes) else None  # k="auto": the widest chosen size
    neighbours = batch.neighbourhoods(table, width)
    auto_iterations = plan.iterations == "auto"
    ratio_stops = auto_iterations and sizes is None
    needs_ratio = ratio_stops or plan.bias_correction == "auto"
    rows = len(batch.cloud_of_row)
    noise = batch.noise_levels(table) if log and _log.isEnabledFor(logging.INFO) else None
    state = _PassState(
        table,
        torch.zeros_like(table),
        neighbours,
        batch.noise_ratio(table, batch.sized(neighbours, sizes)) if needs_ratio else None,
        sizes,
        torch.ones(rows, dtype=torch.bool, device=table.device),
        torch.zeros(rows, dtype=torch.long, device=table.device),
        noise,
    )
    if counts is not None:
        most = int(counts.max()) if len(counts) else 0
    else:
        most = AUTO_MAX_ITERATIONS if auto_iterations else plan.iterations
    for t in range(most):
        if counts is not None:
            state.running = counts[batch.cloud_of_row] > t
        last = _PassState(**vars(state)) if ratio_stops else None  # what a stalled pass returns to
        state.passes = state.passes + state.running
        filtered, normals = batch.filter_pass(state.current, batch.sized(state.neighbours, state.sizes))
        filtered = stepped(state.current, filtered, 1.0 if plan.params.steps is None else plan.params.steps[t])
        if auto_iterations:  # clouds already done keep their state
            moving = batch.row_mask(state.running)
            filtered, normals = (
                torch.where(moving, filtered, state.current),
                torch.where(moving, normals, state.normals),
            )
        state.current, state.normals = filtered, normals
        if plan.recompute_knn:
            state.neighbours = None  # freed before the new search (at 10^6 points and k = 96, 0.8 GB)
            state.neighbours = batch.neighbourhoods(state.current, width)
        if needs_ratio:
            state.ratio = torch.where(
                state.running, batch.noise_ratio(state.current, batch.sized(state.neighbours, state.sizes)), state.ratio
            )
        if ratio_stops and _ratio_stop(batch, state, last, t):
            break
    return state


def _ratio_stop(batch: FilterBatch, state: _PassState, last: _PassState, t: int) -> bool:
    """Stop the clouds that are done or have stalled (iterations="auto", an integer k).

    iterations="auto" with an integer k, after pass t: a cloud is done when its noise ratio fell
    below AUTO_NOISE_RATIO; stalled when it stopped falling while below AUTO_BIAS_RATIO (what is
    left is curvature, not noise), and then that pass is undone; the first pass is always kept
    (undoing it would leave the noisy input). True: every cloud is done.
    """
    stalled = state.running & (t > 0) & (state.ratio < AUTO_BIAS_RATIO) & (state.ratio > AUTO_STALL * last.ratio)
    undo = batch.row_mask(stalled)
    state.current = torch.where(undo, last.current, state.current)
    state.normals = torch.where(undo, last.normals, state.normals)
    state.neighbours = torch.where(stalled[:, None], last.neighbours, state.neighbours)
    state.ratio = torch.where(stalled, last.ratio, state.ratio)
    state.passes = state.passes - stalled.long()
    state.running = state.running & (state.ratio >= AUTO_NOISE_RATIO) & ~stalled
    return not bool(state.running.any())


def _prefix_eigenvalues(
    current: torch.Tensor, neighbours: torch.Tensor, sizes: Sequence[int], chunk_size: int
) -> torch.Tensor:
    """Prefix eigenvalues of the rows' neighbourhoods, chunk by chunk.

    :func:`prefix_eigenvalues` (M, len(sizes), D) of the rows' neighbourhoods (M, K), chunk by
    chunk; empty slots repeat the point (they add nothing to a prefix of real neighbours).
    """
    safe = torch.where(neighbours >= 0, neighbours, neighbours[:, :1])
    usable = [s for s in sizes if s <= safe.shape[1]]
    if len(safe) == 0:
        return current.new_zeros(0, len(usable), current.shape[-1])
    return torch.cat(
        [
            prefix_eigenvalues(current.detach(), safe[s : s + chunk_size], usable)
            for s in range(0, len(safe), chunk_size)
        ]
    )


def log_decisions(cloud_of_row: torch.Tensor, state: _PassState, corrected: torch.Tensor, batch_size: int) -> None:
    """One INFO record per filtered cloud, carrying its :class:`CloudDecision`.

    cloud_of_row and corrected are per filtered row (M,), a cloud's rows sharing the state's per-row values.
    """
    row_of_cloud = torch.full((batch_size,), -1, dtype=torch.long, device=cloud_of_row.device)
    row_of_cloud.scatter_reduce_(
        0, cloud_of_row, torch.arange(len(cloud_of_row), device=cloud_of_row.device), "amin", include_self=False
    )
    for cloud, row in enumerate(row_of_cloud.tolist()):
        if row >= 0:
            decision = CloudDecision(
                cloud,
                batch_size,
                int(state.sizes[cloud]) if state.sizes is not None else None,
                int(state.passes[row]),
                float(state.noise[cloud]),
                float(state.ratio[row]) if state.ratio is not None else None,
                bool(corrected[row]),
            )
            _log.info("%s", decision.describe(), extra={"decision": decision})


def _check_representable(points: torch.Tensor, active: torch.Tensor, dtype: torch.dtype) -> None:
    """Raise where a denoised point is not finite in the output dtype.

    Raise where a denoised point (B, N, D) of an active row (B, N) is not finite in ``dtype``: the
    finite input lay so close to the dtype's largest value that the output left its range.
    """
    overflow = int(((~torch.isfinite(points)).any(-1) & active).sum())
    if overflow:
        raise OverflowError(
            f"{overflow} denoised point(s) exceed the range of {dtype} (largest {torch.finfo(dtype).max:.4g}): "
            "the input lies too close to it; pass the points in a wider dtype (float32 or float64)"
        )
