"""The robust-PCA filter: one pass (:func:`rpca_pass`) and the full method (:func:`rpca_denoise`)."""

from __future__ import annotations

import functools
import logging
import math
import numbers
from collections.abc import Sequence
from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass, fields, replace
from typing import Any, NamedTuple

import torch
from torch.profiler import record_function

from . import _checks
from ._types import EIGEN_SOLVERS, K_CRITERIA, KNN_BACKENDS, EigenSolver, KCriterion, KnnBackend, Weighting
from .adaptive import (
    MAD_TO_SIGMA,
    candidate_scores,
    choose_sizes,
    cloud_medians,
    noise_scale,
    prefix_eigenvalues,
    truncate,
)
from .batching import cloud_frame, compute_dtype, gather_centred, gather_rows, lengths_to_mask, to_padded
from .interop import is_pointclouds
from .linalg import resolve_eigen_solver, smallest_eigenpair, weighted_mean_cov
from .neighbors import knn_padded, spatial_order
from .selection import (
    NOISE_RADIUS,
    RECORRUPTION_DRAWS,
    crop,
    identity_error,
    median_radii,
    noise_sigma,
    normal_residual,
    recorrupted,
)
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

# Neighbourhoods per chunk: at k = 16 about 40 MB of temporaries, and faster
# than larger chunks, which fall out of the caches (benchmarks/speed.py).
DEFAULT_CHUNK_SIZE = 1 << 16


DEFAULT_K_CANDIDATES = (8, 12, 16, 24, 32, 48)  # k="adaptive"; k="auto" has AUTO_K_CANDIDATES
K_MODES = ("auto", "adaptive")
# k="auto" (rpca_torch.selection): per cloud, the candidate size and pass count (with
# iterations="auto"; else the given count) of least recorrupted error, or near it (AUTO_TOLERANCE);
# the sizes are tried in ascending order until, for every cloud, the error has risen AUTO_K_RISES times in a row after a
# size that beat leaving the cloud as it is by AUTO_K_MARGIN (a filter that does nothing scores
# identity_error; at sizes too small for the noise the error is flat near it and may rise by chance),
# rises counted only where the median neighbourhood radius reaches selection.NOISE_RADIUS sigma (_Ladder).
AUTO_K_CANDIDATES = (8, 12, 16, 24, 32, 48, 64, 96)
AUTO_PASSES = (1, 2)
AUTO_K_RISES = 2
AUTO_K_MARGIN = 0.98
# Of the trials within AUTO_TOLERANCE x that error of the least, the least smoothing wins (_least_within);
# the sharp variant takes the least (SHARP_TOLERANCE = 0). Both calibrated on synthetic shapes only by
# benchmarks/calibrate_tolerance.py (docs/auto_k.md).
AUTO_TOLERANCE = 0.0025
SHARP_TOLERANCE = 0.0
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


class FilterParams(NamedTuple):
    """The filter's continuous knobs; all ones is the paper's method.

    Floats, or 0-dim tensors (RPCADenoiser(learnable=True) makes them parameters).

    weight_exponent: alpha in the weights w_i proportional to d_i^-alpha.
    shift: p' = p_w + shift * t n.
    shrink: the output is p' + shrink * (tangential part of p - p').
    bias: the bias correction's output is P_T + bias * (P_T - F(P_T)).
    steps: one per iteration t: P_t = P_{t-1} + steps[t] * (F(P_{t-1}) - P_{t-1}); None: all 1.
    """

    weight_exponent: Strength = 1.0
    shift: Strength = 1.0
    shrink: Strength = 1.0
    bias: Strength = 1.0
    steps: Sequence[Strength] | None = None


PAPER_PARAMS = FilterParams()  # frozen: one shared default


@dataclass(frozen=True)
class DenoiseOptions:
    """Every option of the filter, with its default.

    Every option of :func:`rpca_denoise` and :class:`rpca_torch.RPCADenoiser`, with its default;
    all defaults together are the paper's method.

    The one place an option is declared: adding one is a field here (its default, its line below)
    plus its check in :meth:`DenoisePlan.validated` and its use; the module, its repr and the
    command line's defaults follow from this class.

    k: neighbourhood size, an integer >= 3 (a cloud with fewer points uses
        all of them); "auto": per cloud, the one of ``k_candidates`` (default
        AUTO_K_CANDIDATES), for every pass and the bias correction's, whose error the
        recorruption estimate of :mod:`rpca_torch.selection` finds least (or, of those within
        AUTO_TOLERANCE of it, the one that smooths least), every other option as given
        (:func:`auto_k` reports it); or "adaptive": per point, the best of
        ``k_candidates`` (default DEFAULT_K_CANDIDATES) by ``k_criterion``.
    weighting: "inverse" (the paper's 1/d weights) or "uniform" (classic PCA).
    shift: apply the feature-preserving shift along the normal (off: p' = p_w).
    shrink: apply the shrinkage prevention (off: the output is p').
    bias_correction: True, the bootstrap correction P_T + beta (P_T - F(P_T))
        with beta = params.bias (1: the paper's 2 P1 - F(P1)); False; or "auto":
        beta = 1 for a cloud whose estimated noise ratio (noise level over
        neighbourhood radius) ends below AUTO_BIAS_RATIO, else 0.
    iterations: passes T of F before the bias correction (1: the paper), or
        "auto", per cloud: with k="auto", the count of AUTO_PASSES chosen with the size, by
        the same estimate; with an integer k, passes until the noise ratio falls below
        AUTO_NOISE_RATIO or stops falling (that pass is undone), at most AUTO_MAX_ITERATIONS.
    knn_backend: "auto", "brute", "kdtree", "pykdtree", "torch_cluster" or "grid" (see :func:`rpca_torch.knn`).
    eigen_solver: "auto" (closed form for D = 3, else eigh), "eigh" or "closed_form";
        both share one tie-safe backward.
    chunk_size: neighbourhoods processed at once; bounds memory, never changes the result.
    recompute_knn: search neighbourhoods again on each P_t (the paper);
        False reuses those of P.
    k_candidates: the sizes k="auto" or k="adaptive" choose from (None: the mode's default).
    k_criterion: for k="adaptive": "residual" (the largest candidate whose plane residual the
        noise explains), "eigenentropy" or "surface_variation" (see rpca_torch.adaptive).
    sharpness_angle: None (the paper), or an angle in degrees in (0, 90) for the sharp variant,
        which keeps edges whose faces meet at more than about this angle: after the robust fit,
        SHARP_NORMAL_ROUNDS rounds of bilateral filtering of the normals, then p moved onto the
        tangent planes of its SHARP_PLANES nearest neighbours whose normals agree with its own
        (:func:`rpca_torch.stages.planes_projection`, which is eq. 6-9 with each neighbour's
        own plane); the normals returned are re-estimated on the output points, each point taking
        the best of its neighbours' fits (:func:`rpca_torch.stages.best_plane`). Needs ``shift``,
        ``shrink`` and their strengths at the paper's values.
    noise: None (estimated per cloud, :func:`rpca_torch.selection.noise_sigma`), or the noise's
        standard deviation in the input's units where it is known (a scanner's range noise): one
        number for every cloud, or one per cloud (B,) as a sequence, 1-D tensor or array. k="auto"
        then scores its trials with it; needs k="auto". On thin walls the estimate reads the two
        sheets as one noisier sheet, which a known sigma avoids (docs/auto_k.md).
    spread: rounds of tangential repulsion after the last pass and the bias correction (0: none, the
        paper), which even out the output's spacing: each point moves away from its nearest
        neighbours within its tangent plane, along the surface (:func:`rpca_torch.stages.spread_step`,
        WLOP's repulsion). The surface's coverage improves (the triangle-to-point half of a two-way
        P2M, Chamfer); where the noise is far below the spacing (5K points at 1 %) the distance to
        the surface grows, up to 1.3x (docs/beyond_the_paper.md). The normals returned are the last
        pass's.
    params: continuous strengths (:class:`FilterParams`); the defaults are the paper's.
    """

    k: int | str = 16
    weighting: Weighting = "inverse"
    shift: bool = True
    shrink: bool = True
    bias_correction: bool | str = True
    knn_backend: KnnBackend = "auto"
    eigen_solver: EigenSolver = "auto"
    chunk_size: int = DEFAULT_CHUNK_SIZE
    recompute_knn: bool = True
    iterations: int | str = 1
    k_candidates: Sequence[int] | None = None
    k_criterion: KCriterion = "residual"
    sharpness_angle: float | None = None
    noise: float | Sequence[float] | None = None
    spread: int = 0
    params: FilterParams = PAPER_PARAMS


OPTION_NAMES = tuple(f.name for f in fields(DenoiseOptions))


class RPCAResult(NamedTuple):
    """Output of :func:`rpca_denoise`.

    points: denoised points, the input's shape, dtype and device.
    normals: unit normals estimated by the last pass (with ``sharpness_angle``: re-estimated on the
        output points), same shape (sign arbitrary); zero for padding rows, for clouds of fewer
        than D points and for neighbourhoods of identical points.
    """

    points: torch.Tensor
    normals: torch.Tensor


@dataclass(frozen=True)
class CloudDecision:
    """What :func:`rpca_denoise` did with one filtered cloud.

    At INFO level the ``rpca_torch`` logger gets one record per cloud, its message :meth:`describe` and this as
    ``record.decision``.

    cloud, num_clouds: the cloud's index in the batch, and the batch size.
    k: the neighbourhood size of the last pass where k="auto" chose it, else None.
    passes: passes of F kept before the bias correction.
    noise: the input's noise sigma, in the input's units: the given ``noise``, else estimated
        (:meth:`_Batch.noise_levels`: the height differences of tangential neighbour pairs,
        :func:`rpca_torch.selection.noise_sigma`).
    noise_ratio: the noise ratio after the passes, where an "auto" rule estimated it, else None.
    bias_correction: whether the correction was applied.
    """

    cloud: int
    num_clouds: int
    k: int | None
    passes: int
    noise: float
    noise_ratio: float | None
    bias_correction: bool

    def describe(self) -> str:
        """The decision as one line of text (the log record's message)."""
        size = f"k {self.k} (chosen), " if self.k is not None else ""
        ratio = f", noise ratio {self.noise_ratio:.3f}" if self.noise_ratio is not None else ""
        return (
            f"cloud {self.cloud} of {self.num_clouds}: {size}{self.passes} pass(es){ratio}, noise sigma "
            f"{self.noise:.3g}, "
            f"bias correction {'applied' if self.bias_correction else 'not applied'}"
        )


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


def _eager_under_compile(function):
    """``torch.compiler.disable(function)``, made on the first call.

    torch.compiler.disable imports torch._dynamo, 2.3 s of this CPU, which every import of the
    package (the command line, each Dask worker) would pay; torch wraps its own functions the same
    way (torch._disable_dynamo).
    """
    disabled = []

    @functools.wraps(function)
    def eager(*args, **kwargs):
        if not disabled:
            disabled.append(torch.compiler.disable(function))
        return disabled[0](*args, **kwargs)

    return eager


# One opaque call for torch.compile: the validation, the neighbour search and the data-dependent
# decisions run eagerly (with autograd) while the user's model around the layer compiles.
@_eager_under_compile
def rpca_denoise(
    x: torch.Tensor,
    k: int | str = 16,
    lengths: torch.Tensor | None = None,
    batch: torch.Tensor | None = None,
    **options: Any,
) -> RPCAResult:
    """Denoise point clouds with the robust-PCA filter of Leal Narváez & Leal Narváez (GRAPP 2006).

    Per point p with its k nearest neighbours N(p) (p included):
    robust weights w_i proportional to 1/|p_i - m| around the plain mean m;
    weighted mean p_w and covariance C_w; the normal n = eigenvector of the
    smallest eigenvalue of C_w; the feature-preserving shift
    p' = p_w + t n with t = mean_i n . (p_i - p_w); and the shrinkage
    prevention that projects p onto the plane through p' with normal n. With
    ``bias_correction`` the pass F runs twice, neighbourhoods recomputed on
    P1 = F(P), and the output is 2 P1 - F(P1). The defaults are exactly that.

    Args:
        x: (N, D) one cloud, (B, N, D) a padded batch, or (N, D) packed clouds
            with ``batch``; D is 2 or 3. float16/bfloat16 are computed in
            float32 and returned in their own dtype. Or a PyTorch3D ``Pointclouds``
            (:func:`rpca_torch.interop.is_pointclouds`), its own layout.
        k: neighbourhood size, an integer >= 3, "auto" or "adaptive" (:class:`DenoiseOptions`).
        lengths: (B,) number of real points of each padded cloud; padding
            rows are returned unchanged.
        batch: (N,) sorted cloud id of each point of a packed input.
        **options: any field of :class:`DenoiseOptions` by name (``rpca_torch.OPTION_NAMES``
            lists them); each defaults to the paper's method.

    Returns:
        :class:`RPCAResult` with ``points`` (x's shape, dtype, device) and
        ``normals`` (same shape). Clouds of fewer than D points pass through
        unchanged with zero normals. Gradients flow to ``x`` (and to tensor
        params); neighbourhoods and the "auto" decisions are constants. For a
        ``Pointclouds``, ``x.update_padded(points, normals)``: a new one.

    >>> x = torch.randn(500, 3, generator=torch.Generator().manual_seed(0))
    >>> x = x / x.norm(dim=-1, keepdim=True)
    >>> res = rpca_denoise(x + 0.01 * torch.randn(500, 3), k=16)
    >>> res.points.shape, res.normals.shape
    (torch.Size([500, 3]), torch.Size([500, 3]))
    """
    if is_pointclouds(x):
        if lengths is not None or batch is not None:
            raise ValueError("a Pointclouds holds its own layout: pass neither lengths nor batch with it")
        result = rpca_denoise(x.points_padded(), k, x.num_points_per_cloud(), **options)
        return x.update_padded(result.points, result.normals)
    _checks.check_points(x)
    plan = DenoisePlan.validated(k=k, **options)
    lengths = _checks.check_lengths(lengths, x)
    batch = _checks.check_batch(batch, x)

    padded, lengths, restore = to_padded(x, lengths, batch)
    _checks.check_finite(padded.detach(), lengths_to_mask(lengths, padded.shape[1]))
    points, normals = _denoise_padded(padded, lengths, plan)
    return RPCAResult(restore(points), restore(normals))


def auto_k(
    x: torch.Tensor,
    lengths: torch.Tensor | None = None,
    batch: torch.Tensor | None = None,
    *,
    k_candidates: Sequence[int] | None = None,
    knn_backend: str = "auto",
    **options: Any,
) -> torch.Tensor:
    """The neighbourhood size ``rpca_denoise(x, k="auto")`` gives each cloud.

    Args:
        x: (N, D) one cloud, (B, N, D) a padded batch, or (N, D) packed clouds with ``batch``.
        lengths: (B,) real points of each padded cloud.
        batch: (N,) sorted cloud id of each point of a packed input.
        k_candidates: the sizes to choose from (default ``AUTO_K_CANDIDATES``).
        knn_backend: as in :func:`rpca_denoise`.
        **options: the other options of the filter the size is chosen for (:class:`DenoiseOptions`),
            ``iterations="auto"`` (the preset's) by default.

    Returns:
        (B,) int64, one size per cloud (B = 1 for a single cloud); a cloud of fewer than D + 1 points
        gets the smallest candidate.

    >>> g = torch.Generator().manual_seed(0)
    >>> x = torch.randn(4000, 3, generator=g)
    >>> x = x / x.norm(dim=-1, keepdim=True)
    >>> noisy, quiet = x + 0.01 * torch.randn(4000, 3, generator=g), x + 0.001 * torch.randn(4000, 3, generator=g)
    >>> int(auto_k(noisy)) > int(auto_k(quiet))
    True
    """
    _checks.check_points(x)
    options.setdefault("iterations", "auto")
    plan = DenoisePlan.validated(k="auto", k_candidates=k_candidates, knn_backend=knn_backend, **options)
    lengths = _checks.check_lengths(lengths, x)
    batch = _checks.check_batch(batch, x)
    padded, lengths, _ = to_padded(x, lengths, batch)
    _checks.check_finite(padded.detach(), lengths_to_mask(lengths, padded.shape[1]))
    return _auto_settings(padded.detach().to(compute_dtype(padded.dtype)), lengths, plan)[0]


@dataclass(frozen=True)
class DenoisePlan:
    """The validated options of one call of the filter.

    The validated options of one :func:`rpca_denoise` call: what k means for the search, and
    every option (``plan.weighting`` and the like read :attr:`options`).
    """

    k: int  # the search size: k, or the largest candidate
    k_mode: str  # "fixed", "auto" (per cloud and pass) or "adaptive" (per point)
    candidates: tuple[int, ...]
    options: DenoiseOptions  # every option as given, normalised (what RPCADenoiser stores)

    def __getattr__(self, name: str):
        """The options themselves (called only for names that are not fields)."""
        if name in OPTION_NAMES:
            return getattr(self.options, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @classmethod
    def validated(cls, **given) -> DenoisePlan:
        """The plan of ``given`` options (names of :class:`DenoiseOptions`), each checked once."""
        unknown = sorted(set(given) - set(OPTION_NAMES))
        if unknown:
            raise TypeError(
                f"unknown option(s) {', '.join(map(repr, unknown))}; the options are {', '.join(OPTION_NAMES)}"
            )
        o = DenoiseOptions(**given)
        k, k_mode, candidates = _checked_sizes(o.k, o.k_candidates, o.k_criterion)
        _checks.check_weighting(o.weighting)
        _checks.check_choice(o.knn_backend, KNN_BACKENDS, "knn_backend")
        _checks.check_choice(o.eigen_solver, EIGEN_SOLVERS, "eigen_solver")
        shift, shrink = _checks.check_switch(o.shift, "shift"), _checks.check_switch(o.shrink, "shrink")
        recompute_knn = _checks.check_switch(o.recompute_knn, "recompute_knn")
        bias_correction = _checks.check_switch(o.bias_correction, "bias_correction", ("auto",))
        params = _checked_params(o.params)
        if isinstance(o.iterations, str):
            iterations = _checks.check_choice(o.iterations, ("auto",), "iterations (a string)")
        else:
            iterations = _checks.check_int(o.iterations, 1, "iterations")
        if params.steps is not None and (iterations == "auto" or len(params.steps) != iterations):
            raise ValueError(
                f"params.steps needs one step per iteration: iterations={iterations!r}, got {len(params.steps)} steps"
            )
        sharpness_angle = _checked_sharpness(o.sharpness_angle, shift, shrink, params)
        noise = _checked_noise(o.noise, o.k, k_mode)
        chunk_size = _checks.check_int(o.chunk_size, 1, "chunk_size")
        spread = _checks.check_int(o.spread, 0, "spread")
        normalised = replace(
            o,
            k=k if k_mode == "fixed" else o.k,
            shift=shift,
            shrink=shrink,
            bias_correction=bias_correction,
            recompute_knn=recompute_knn,
            iterations=iterations,
            chunk_size=chunk_size,
            sharpness_angle=sharpness_angle,
            noise=noise,
            spread=spread,
            k_candidates=None if o.k_candidates is None else tuple(sorted(set(o.k_candidates))),
            params=params,
        )
        return cls(k, k_mode, candidates, normalised)


def _checked_sizes(k, k_candidates, k_criterion) -> tuple[int, str, tuple[int, ...]]:
    """(the search size, the k mode, the candidates) of a k and its candidates."""
    if not isinstance(k, str):
        return _checks.check_int(k, 3, "k"), "fixed", ()
    if k not in K_MODES:
        raise ValueError(f"k must be an integer >= 3, 'auto' or 'adaptive'; got {k!r}")
    given = k_candidates if k_candidates is not None else (AUTO_K_CANDIDATES if k == "auto" else DEFAULT_K_CANDIDATES)
    if isinstance(given, (str, bytes)) or not isinstance(given, SequenceABC):
        raise TypeError(f"k_candidates must be a sequence of sizes, got {type(given).__name__}")
    candidates = tuple(sorted({_checks.check_int(c, 3, "k_candidates entries") for c in given}))
    if not candidates:
        raise ValueError("k_candidates must hold at least one size")
    _checks.check_choice(k_criterion, K_CRITERIA, "k_criterion")
    return candidates[-1], k, candidates


# The weights' exponent beyond which (floor / d)^alpha underflows for ordinary neighbourhoods;
# RPCADenoiser(learnable=True) clamps its parameter to the same range.
MAX_WEIGHT_EXPONENT = 4.0


def _checked_noise(noise, k, k_mode: str) -> float | tuple[float, ...] | None:
    """Check a given noise sigma: None, a number > 0 (as a float) or a sequence of them (a tuple), with k="auto"."""
    if noise is None:
        return None
    if hasattr(noise, "ndim") and hasattr(noise, "tolist") and noise.ndim == 1:  # a 1-D tensor or array
        noise = tuple(noise.tolist())
    many = isinstance(noise, SequenceABC) and not isinstance(noise, (str, bytes))
    for value in noise if many else (noise,):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise TypeError(
                f"noise must be None, a number or a sequence of numbers (sigmas), got {type(value).__name__} {value!r}"
            )
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"noise must be finite and > 0 (a sigma in the input's units), got {value}")
    if k_mode != "auto":
        raise ValueError(f"noise is what k='auto' scores its trials with: it needs k='auto', got k={k!r}")
    return tuple(map(float, noise)) if many else float(noise)


def _checked_sharpness(angle, shift: bool, shrink: bool, params: FilterParams) -> float | None:
    """Check the sharpness angle and what it needs.

    ``angle`` None, or a number of degrees in (0, 90), as a float; the sharp variant replaces the
    shift and the shrinkage prevention, so it needs them as the paper has them.
    """
    if angle is None:
        return None
    if isinstance(angle, bool) or not isinstance(angle, (int, float)):
        raise TypeError(f"sharpness_angle must be None or a number of degrees, got {type(angle).__name__} {angle!r}")
    if not 0.0 < angle < 90.0:
        raise ValueError(f"sharpness_angle must be in (0, 90) degrees, got {angle}")
    paper = all(isinstance(s, float) and s == 1.0 for s in (params.shift, params.shrink))
    if not (shift and shrink and paper):
        raise ValueError(
            "sharpness_angle replaces the shift and the shrinkage prevention (eq. 6-9) by the projection onto "
            "the neighbours' planes: leave shift, shrink and params.shift / params.shrink at the paper's values"
        )
    return float(angle)


def _checked_params(params: FilterParams) -> FilterParams:
    """``params`` with every strength checked: finite, and the exponent in [0, MAX_WEIGHT_EXPONENT]."""
    if not isinstance(params, FilterParams):
        raise TypeError(f"params must be a FilterParams, got {type(params).__name__} {params!r}")
    steps = params.steps
    if steps is not None:
        if isinstance(steps, (str, bytes)) or not isinstance(steps, SequenceABC):
            raise TypeError(f"params.steps must be None or a sequence of strengths, got {type(steps).__name__}")
        steps = [_checks.check_strength(s, f"params.steps[{i}]") for i, s in enumerate(steps)]
    return FilterParams(
        _checks.check_strength(params.weight_exponent, "params.weight_exponent", 0.0, MAX_WEIGHT_EXPONENT),
        _checks.check_strength(params.shift, "params.shift"),
        _checks.check_strength(params.shrink, "params.shrink"),
        _checks.check_strength(params.bias, "params.bias"),
        steps,
    )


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


class _Batch:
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
            return _given_noise(self.plan.options.noise, self.batch_size, current)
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


def _denoise_padded(
    x: torch.Tensor, lengths: torch.Tensor, plan: DenoisePlan, final: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """The filter on a validated padded batch x (B, N, D): points and normals (B, N, D).

    final: the call's own result: one INFO record per cloud (where INFO is enabled), and with
    ``sharpness_angle`` the normals re-estimated on the output (:meth:`_Batch.output_normals`).
    False for k="auto"'s trial runs, which score with the last pass's normals.
    """
    if x.numel() == 0:
        return x.clone(), torch.zeros_like(x)
    settings = _auto_settings(x.detach().to(compute_dtype(x.dtype)), lengths, plan) if plan.k_mode == "auto" else None
    batch = _Batch(x, lengths, plan)
    state = _iterate(batch, plan, settings, final)
    corrected = (
        torch.full_like(state.running, bool(plan.bias_correction))
        if plan.bias_correction != "auto"
        else state.ratio < AUTO_BIAS_RATIO
    )
    if state.noise is not None:
        _log_decisions(batch.cloud_of_row, state, corrected, batch.batch_size)
    current, normals = state.current, state.normals
    if plan.bias_correction:
        second, normals = batch.filter_pass(current, batch.sized(state.neighbours, state.sizes))
        current = _corrected(batch, current, second, corrected)
    if final and plan.sharpness_angle is not None:
        normals = batch.output_normals(current)
    if final and plan.spread:
        current = batch.spread(current, normals)
    return batch.restore(x, current, normals)


def _corrected(
    batch: _Batch, current: torch.Tensor, second: torch.Tensor, corrected: torch.Tensor | None
) -> torch.Tensor:
    """The bootstrap correction of the passes' points ``current`` (B N, D) by their next pass ``second``.

    With bias_correction="auto" only on the rows ``corrected`` (M,) bool marks (their noise ratio
    ended below AUTO_BIAS_RATIO); otherwise on every row by :func:`bias_corrected` (``corrected`` may be None).
    """
    if batch.plan.bias_correction == "auto":
        beta = batch.on_rows(torch.zeros_like(current[:, :1]), corrected.to(current.dtype)[:, None])
        return current + beta * (current - second)
    return bias_corrected(current, second, batch.plan.params.bias)


def _auto_settings(x: torch.Tensor, lengths: torch.Tensor, plan: DenoisePlan) -> tuple[torch.Tensor, torch.Tensor]:
    """k="auto": each cloud's size and pass count (B,), chosen from its trials by :func:`_least_within`.

    Args:
        x: (B, N, D) the padded batch, detached, in its compute dtype.
        lengths: (B,) real points per cloud.
        plan: the call's plan; each trial runs it with a fixed size and pass count.
    """
    counts = _pass_counts(plan)
    if x.numel() == 0:  # no cloud, or none with a point: nothing to choose
        return torch.full_like(lengths, plan.candidates[0]), torch.full_like(lengths, counts[0])
    sigma, tried = _trials(x, lengths, plan, counts)
    tolerance = AUTO_TOLERANCE if plan.sharpness_angle is None else SHARP_TOLERANCE
    return _least_within(tried, counts, sigma, tolerance, plan.candidates[0])


def _pass_counts(plan: DenoisePlan) -> tuple[int, ...]:
    """The pass counts k="auto" tries: AUTO_PASSES with iterations="auto", else the given count."""
    return AUTO_PASSES if plan.iterations == "auto" else (plan.iterations,)


def _trials(x: torch.Tensor, lengths: torch.Tensor, plan: DenoisePlan, counts: tuple[int, ...]) -> tuple:
    """k="auto"'s trials: each cloud's noise estimate sigma (B,) and the trials tried.

    Args:
        x: (B, N, D) the padded batch (not empty), detached, in its compute dtype.
        lengths: (B,) real points per cloud.
        plan: the call's plan.
        counts: the pass counts to try, ascending.

    Returns sigma and a list of (count, k, error (B,), choosing (B,) bool: the clouds for which
    this trial counts), in the order tried. Every trial runs on all clouds at once, on their
    crops; a cloud too small to filter keeps the smallest candidate (and the first pass count).
    Each pass count walks the sizes on its own :class:`_Ladder`; the counts still walking share
    each size's passes (:meth:`_TrialDraw.errors`).
    """
    with torch.no_grad():
        crops, crop_lengths, counted = _crops(x, lengths)
        sigma = _trial_noise(crops, crop_lengths, plan.options.noise)
        given = {name: getattr(plan.options, name) for name in OPTION_NAMES}
        widest = DenoisePlan.validated(**{**given, "k": plan.candidates[-1], "iterations": max(counts), "noise": None})
        draws = [
            _TrialDraw(*recorrupted(crops, crop_lengths, sigma, draw), crop_lengths, counted, widest)
            for draw in range(RECORRUPTION_DRAWS)
        ]
        radii = torch.stack([median_radii(crops[b, :n], plan.candidates) for b, n in enumerate(crop_lengths.tolist())])
        ladders = {count: _Ladder(sigma) for count in counts}
        tried = []
        for size, k in enumerate(plan.candidates):
            walking = [count for count in counts if not bool(ladders[count].settled.all())]
            if not walking:
                break
            errors = torch.stack([draw.errors(k, walking) for draw in draws]).mean(0)  # (counts, B)
            tried += [
                (count, k, error, ladders[count].step(error, radii[:, size]))
                for count, error in zip(walking, errors, strict=True)
            ]
    return sigma, tried


def _trial_noise(crops: torch.Tensor, crop_lengths: torch.Tensor, given) -> torch.Tensor:
    """Each cloud's noise sigma (B,) for the trials: the given ones, or estimated on its crop (B, C, D)."""
    if given is not None:
        return _given_noise(given, len(crop_lengths), crops)
    return torch.stack([noise_sigma(crops[b, :n]) for b, n in enumerate(crop_lengths.tolist())])


def _given_noise(given: float | tuple[float, ...], batch_size: int, like: torch.Tensor) -> torch.Tensor:
    """The validated ``noise`` option as one sigma per cloud (B,), in ``like``'s dtype and device."""
    if isinstance(given, tuple) and len(given) != batch_size:
        raise ValueError(f"noise gives {len(given)} sigmas for a batch of {batch_size} clouds: give one per cloud")
    return torch.as_tensor(given, dtype=like.dtype, device=like.device).expand(batch_size).clone()


def _least_within(tried: list, counts: tuple[int, ...], sigma: torch.Tensor, tolerance: float, first_k: int):
    """Per cloud, the size and pass count (B,) of the least smoothing among the trials near the least error.

    Args:
        tried: :func:`_trials`' list of (count, k, error (B,), choosing (B,) bool).
        counts: the pass counts tried, ascending.
        sigma: (B,) the noise estimates.
        tolerance: a trial is near the least error when within ``tolerance`` times the error of
            leaving the cloud as it is (:func:`rpca_torch.selection.identity_error`) of it.
        first_k: the size a cloud without any finite error keeps.

    Among the near trials, fewer passes win, then the smaller size; at tolerance 0 this is the
    trial of least error, a tie going the same way.
    """
    in_order = sorted(tried, key=lambda trial: counts.index(trial[0]))  # stable: sizes ascending
    least = torch.full_like(sigma, math.inf)
    for _, _, error, choosing in in_order:
        least = torch.where(choosing & (error < least), error, least)
    bound = least + tolerance * identity_error(sigma)
    sizes = torch.full(sigma.shape, first_k, dtype=torch.long, device=sigma.device)
    passes = torch.full_like(sizes, counts[0])
    open_ = least.isfinite()
    for count, k, error, choosing in in_order:
        take = open_ & choosing & (error <= bound)
        sizes, passes = torch.where(take, k, sizes), torch.where(take, count, passes)
        open_ = open_ & ~take
    return sizes, passes


class _Ladder:
    """One pass count's walk up the candidate sizes (k="auto"), for each cloud (B,) of a batch.

    A cloud settles, and its choice for this count is final, once its error has risen
    AUTO_K_RISES times in a row after a size that beat leaving the cloud as it is by AUTO_K_MARGIN,
    at sizes whose neighbourhoods reach NOISE_RADIUS sigma (a smaller ball is mostly noise, its
    fitted planes too: the error there may dip and rise by chance, and on a dense cloud at high
    noise it did, leaving k at 12 where 96 was 4.9x better); or at once when it is too small to
    filter (error NaN) or has no noise (sigma 0): then the first trial stands.
    """

    def __init__(self, sigma: torch.Tensor) -> None:
        self.sigma = sigma  # (B,)
        self.nothing = AUTO_K_MARGIN * identity_error(sigma)
        self.best = torch.full_like(sigma, math.inf)
        self.rises = torch.zeros(sigma.shape, dtype=torch.long, device=sigma.device)
        self.settled = torch.zeros_like(self.rises, dtype=torch.bool)

    def step(self, error: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        """Take one size's error (B,) and median radius (B,); returns which clouds were still choosing (B,) bool."""
        choosing = ~self.settled
        past_nothing = self.best < self.nothing
        narrow = radius < NOISE_RADIUS * self.sigma
        self.rises = torch.where((error < self.best) | ~past_nothing | narrow, 0, self.rises + 1)
        self.best = torch.minimum(self.best, torch.nan_to_num(error, nan=math.inf))
        self.settled = self.settled | (self.rises >= AUTO_K_RISES) | error.isnan() | (self.sigma == 0)
        return choosing


class _TrialDraw:
    """One recorruption draw of the crops, laid out once for every trial of k="auto".

    Args:
        first: (B, C, D) the filtered half of the draw (y1).
        second: (B, C, D) the other half (y2), the target.
        lengths: (B,) each crop's points.
        counted: (B, C) bool, the rows whose error counts.
        plan: the trials' plan at the widest candidate size and the most passes.

    The first search is made once, as wide as the widest size: its neighbours are sorted, so a
    smaller size's are its first columns.
    """

    def __init__(self, first, second, lengths, counted, plan: DenoisePlan) -> None:
        self.first, self.target, self.counted = first, second, counted
        self.batch = _Batch(first, lengths, plan)
        self.widest = self.batch.neighbourhoods(self.batch.layout.table)

    def errors(self, k: int, counts: list[int]) -> torch.Tensor:
        """The recorrupted error (len(counts), B) of the filter at size k after each pass count.

        The run of c passes is the first c passes of a longer one, and its bias correction's pass
        F(P_c) is pass c + 1 before its step, so one chain of max(counts) (+ 1) passes serves every
        count; each result equals that of :func:`_denoise_padded` with that count (tested).
        """
        batch, plan = self.batch, self.batch.plan
        width = min(k, batch.num_points)
        neighbours = self.widest[:, :width].contiguous()
        current = batch.layout.table
        ahead = batch.filter_pass(current, neighbours)  # F of the current points
        errors = []
        for t in range(max(counts)):
            filtered, normals = ahead
            current = stepped(current, filtered, 1.0 if plan.params.steps is None else plan.params.steps[t])
            if plan.recompute_knn:
                neighbours = batch.neighbourhoods(current, width)
            ahead = batch.filter_pass(current, neighbours) if plan.bias_correction or t + 1 < max(counts) else None
            if t + 1 in counts:
                errors.append(self._error(current, normals, neighbours, ahead))
        return torch.stack(errors)

    def _error(self, current, normals, neighbours, ahead) -> torch.Tensor:
        """The error (B,) of the passes' points ``current`` (B C, D), bias-corrected by ``ahead``: F(current)."""
        batch, plan = self.batch, self.batch.plan
        if plan.bias_correction:
            second, normals = ahead
            auto = plan.bias_correction == "auto"
            corrected = batch.noise_ratio(current, neighbours) < AUTO_BIAS_RATIO if auto else None
            current = _corrected(batch, current, second, corrected)
        points, normals = batch.restore(self.first, current, normals)
        return normal_residual(points, normals, self.target, self.counted)


def _crops(x: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each cloud's crop (:func:`rpca_torch.selection.crop`), padded: points (B, C, D), lengths (B,), counted (B, C)."""
    picked = [crop(x[b, :n]) for b, n in enumerate(lengths.tolist())]
    crop_lengths = torch.as_tensor([len(index) for index, _ in picked], device=x.device)
    width = int(crop_lengths.max()) if len(picked) else 0
    crops = x.new_zeros(len(picked), width, x.shape[-1])
    counted = torch.zeros(len(picked), width, dtype=torch.bool, device=x.device)
    for b, (index, core) in enumerate(picked):
        crops[b, : len(index)] = x[b, index]
        counted[b, : len(index)] = core
    return crops, crop_lengths, counted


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


def _iterate(batch: _Batch, plan: DenoisePlan, settings: tuple | None, log: bool) -> _PassState:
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


def _ratio_stop(batch: _Batch, state: _PassState, last: _PassState, t: int) -> bool:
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


def _log_decisions(cloud_of_row: torch.Tensor, state: _PassState, corrected: torch.Tensor, batch_size: int) -> None:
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
