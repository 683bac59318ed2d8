"""The filter's options and results.

Every option is declared once (:class:`DenoiseOptions`) and validated once (:class:`DenoisePlan`).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import NamedTuple

import torch

from . import _checks
from ._types import EIGEN_SOLVERS, K_CRITERIA, KNN_BACKENDS, EigenSolver, KCriterion, KnnBackend, Weighting
from .stages import Strength

# Neighbourhoods per chunk: at k = 16 about 40 MB of temporaries, and faster
# than larger chunks, which fall out of the caches (benchmarks/speed.py).
DEFAULT_CHUNK_SIZE = 1 << 16

DEFAULT_K_CANDIDATES = (8, 12, 16, 24, 32, 48)  # k="adaptive"; k="auto" has AUTO_K_CANDIDATES
K_MODES = ("auto", "adaptive")
# The sizes k="auto" tries (rpca_torch.auto says how it chooses among them).
AUTO_K_CANDIDATES = (8, 12, 16, 24, 32, 48, 64, 96)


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
        (:meth:`FilterBatch.noise_levels`: the height differences of tangential neighbour pairs,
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

    def fixed_at(self, k: int, iterations: int) -> DenoisePlan:
        """This plan with k and iterations fixed (a k="auto" choice's final run), every other option kept."""
        given = {name: getattr(self.options, name) for name in OPTION_NAMES}
        return DenoisePlan.validated(**{**given, "k": k, "iterations": iterations, "noise": None, "k_candidates": None})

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
        noise = checked_noise(o.noise, o.k, k_mode)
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
    if isinstance(given, (str, bytes)) or not isinstance(given, Sequence):
        raise TypeError(f"k_candidates must be a sequence of sizes, got {type(given).__name__}")
    candidates = tuple(sorted({_checks.check_int(c, 3, "k_candidates entries") for c in given}))
    if not candidates:
        raise ValueError("k_candidates must hold at least one size")
    _checks.check_choice(k_criterion, K_CRITERIA, "k_criterion")
    return candidates[-1], k, candidates


# The weights' exponent beyond which (floor / d)^alpha underflows for ordinary neighbourhoods;
# RPCADenoiser(learnable=True) clamps its parameter to the same range.
MAX_WEIGHT_EXPONENT = 4.0


def checked_noise(noise, k, k_mode: str) -> float | tuple[float, ...] | None:
    """Check a given noise sigma: None, a number > 0 (as a float) or a sequence of them (a tuple), with k="auto"."""
    if noise is None:
        return None
    if hasattr(noise, "ndim") and hasattr(noise, "tolist") and noise.ndim == 1:  # a 1-D tensor or array
        noise = tuple(noise.tolist())
    many = isinstance(noise, Sequence) and not isinstance(noise, (str, bytes))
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
        if isinstance(steps, (str, bytes)) or not isinstance(steps, Sequence):
            raise TypeError(f"params.steps must be None or a sequence of strengths, got {type(steps).__name__}")
        steps = [_checks.check_strength(s, f"params.steps[{i}]") for i, s in enumerate(steps)]
    return FilterParams(
        _checks.check_strength(params.weight_exponent, "params.weight_exponent", 0.0, MAX_WEIGHT_EXPONENT),
        _checks.check_strength(params.shift, "params.shift"),
        _checks.check_strength(params.shrink, "params.shrink"),
        _checks.check_strength(params.bias, "params.bias"),
        steps,
    )


def noise_per_cloud(given: float | tuple[float, ...], batch_size: int, like: torch.Tensor) -> torch.Tensor:
    """The validated ``noise`` option as one sigma per cloud (B,), in ``like``'s dtype and device."""
    if isinstance(given, tuple) and len(given) != batch_size:
        raise ValueError(f"noise gives {len(given)} sigmas for a batch of {batch_size} clouds: give one per cloud")
    return torch.as_tensor(given, dtype=like.dtype, device=like.device).expand(batch_size).clone()
