"""k="auto": the trials that choose each cloud's neighbourhood size and pass count.

Each trial runs the filter (:mod:`rpca_torch.passes`) on a recorrupted draw of the cloud and is scored by the
estimates of :mod:`rpca_torch.selection`.
"""

from __future__ import annotations

import math

import torch

from .options import OPTION_NAMES, DenoisePlan, noise_per_cloud
from .passes import AUTO_BIAS_RATIO, FilterBatch, bias_corrected_as_planned, stepped
from .selection import (
    NOISE_RADIUS,
    RECORRUPTION_DRAWS,
    crop,
    identity_error,
    median_radii,
    noise_sigma,
    normal_residual,
    recorrupted,
    sided_noise_sigma,
)

# Per cloud, the candidate size (of options.AUTO_K_CANDIDATES, or k_candidates) and pass count (of AUTO_PASSES with
# iterations="auto"; else the given count) of least recorrupted error, or near it (AUTO_TOLERANCE);
# the sizes are tried in ascending order until, for every cloud, the error has risen AUTO_K_RISES times in a row after a
# size that beat leaving the cloud as it is by AUTO_K_MARGIN (a filter that does nothing scores
# identity_error; at sizes too small for the noise the error is flat near it and may rise by chance),
# rises counted only where the median neighbourhood radius reaches selection.NOISE_RADIUS sigma (_Ladder).
AUTO_PASSES = (1, 2)
AUTO_K_RISES = 2
AUTO_K_MARGIN = 0.98
# Of the trials within AUTO_TOLERANCE x that error of the least, the least smoothing wins (_least_within);
# the sharp variant takes the least (SHARP_TOLERANCE = 0). Both calibrated on synthetic shapes only by
# benchmarks/calibrate_tolerance.py (docs/auto_k.md).
AUTO_TOLERANCE = 0.0025
SHARP_TOLERANCE = 0.0


def auto_settings(x: torch.Tensor, lengths: torch.Tensor, plan: DenoisePlan) -> tuple[torch.Tensor, torch.Tensor]:
    """k="auto": each cloud's size and pass count (B,), chosen from its trials by :func:`_least_within`.

    Args:
        x: (B, N, D) the padded batch, detached, in its compute dtype.
        lengths: (B,) real points per cloud.
        plan: the call's plan; each trial runs it with a fixed size and pass count.
    """
    if x.numel() == 0:  # no cloud, or none with a point: nothing to choose
        return torch.full_like(lengths, plan.candidates[0]), torch.full_like(lengths, _pass_counts(plan)[0])
    with torch.no_grad():
        crops, crop_lengths, counted = padded_crops(x, lengths)
    return settings_on_crops(crops, crop_lengths, counted, crop_lengths == lengths, plan)


def settings_on_crops(
    crops: torch.Tensor, crop_lengths: torch.Tensor, counted: torch.Tensor, whole: torch.Tensor, plan: DenoisePlan
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`auto_settings` from each cloud's crop (:func:`padded_crops`), made by the caller.

    Args:
        crops: (B, C, D) each cloud's crop, padded, in its compute dtype.
        crop_lengths: (B,) real points per crop.
        counted: (B, C) bool, the rows whose error counts.
        whole: (B,) bool, the clouds whose crop is the whole cloud (:func:`trial_noise`).
        plan: the call's plan.
    """
    counts = _pass_counts(plan)
    sigma, tried = _trials(crops, crop_lengths, counted, whole, plan, counts)
    tolerance = AUTO_TOLERANCE if plan.sharpness_angle is None else SHARP_TOLERANCE
    return _least_within(tried, counts, sigma, tolerance, plan.candidates[0])


def _pass_counts(plan: DenoisePlan) -> tuple[int, ...]:
    """The pass counts k="auto" tries: AUTO_PASSES with iterations="auto", else the given count."""
    return AUTO_PASSES if plan.iterations == "auto" else (plan.iterations,)


def _trials(crops, crop_lengths, counted, whole, plan: DenoisePlan, counts: tuple[int, ...]) -> tuple:
    """k="auto"'s trials: each cloud's noise estimate sigma (B,) and the trials tried.

    Args:
        crops: (B, C, D) the crops (not empty), as :func:`settings_on_crops` takes them.
        crop_lengths: (B,) real points per crop.
        counted: (B, C) bool, the rows whose error counts.
        whole: (B,) bool, the clouds whose crop is the whole cloud.
        plan: the call's plan.
        counts: the pass counts to try, ascending.

    Returns sigma and a list of (count, k, error (B,), choosing (B,) bool: the clouds for which
    this trial counts), in the order tried. Every trial runs on all clouds at once, on their
    crops; a cloud too small to filter keeps the smallest candidate (and the first pass count).
    Each pass count walks the sizes on its own :class:`_Ladder`; the counts still walking share
    each size's passes (:meth:`_TrialDraw.errors`).
    """
    with torch.no_grad():
        sigma = trial_noise(crops, crop_lengths, plan.options.noise, whole=whole)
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


def trial_noise(
    crops: torch.Tensor, crop_lengths: torch.Tensor, given, whole: torch.Tensor | None = None
) -> torch.Tensor:
    """Each cloud's noise sigma (B,) for the trials: the given ones, or estimated on its crop.

    Args:
        crops: (B, C, D) each cloud's crop (:func:`padded_crops`).
        crop_lengths: (B,) real points per crop.
        given: the ``noise`` option (None: estimate).
        whole: (B,) bool, the clouds whose crop is the whole cloud: estimated by
            :func:`rpca_torch.selection.sided_noise_sigma`; the others, and all for None, by
            :func:`rpca_torch.selection.noise_sigma`. A larger cloud's crop is patches, open pieces
            that the views of the sided estimate see from both sides (on the 50K mesh samples of
            benchmarks/quality.py, sigma^ fell to 0.74 sigma there). RPCANet passes None: its size
            choice with the sided estimate was no better on the 45 whole clouds of that benchmark
            (geometric mean 1.002x, 6 of 45 more than 5 % worse), and its inputs were trained on noise_sigma.
    """
    if given is not None:
        return noise_per_cloud(given, len(crop_lengths), crops)
    sided = [False] * len(crop_lengths) if whole is None else whole.tolist()
    return torch.stack(
        [
            (sided_noise_sigma if side else noise_sigma)(crops[b, :n])
            for b, (n, side) in enumerate(zip(crop_lengths.tolist(), sided, strict=True))
        ]
    )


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
        self.batch = FilterBatch(first, lengths, plan)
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
            current = bias_corrected_as_planned(batch, current, second, corrected)
        points, normals = batch.restore(self.first, current, normals)
        return normal_residual(points, normals, self.target, self.counted)


def padded_crops(x: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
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
