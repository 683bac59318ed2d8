"""The robust-PCA filter: the full method (:func:`rpca_denoise`) and the size k="auto" gives (:func:`auto_k`).

One pass is :func:`rpca_torch.passes.rpca_pass`; the options are :class:`rpca_torch.options.DenoiseOptions`.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import torch

from . import _checks
from .auto import auto_settings
from .batching import compute_dtype, lengths_to_mask, to_padded
from .interop import is_pointclouds
from .options import DenoisePlan, RPCAResult
from .passes import AUTO_BIAS_RATIO, FilterBatch, bias_corrected_as_planned, iterate_passes, log_decisions


def eager_under_compile(function):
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
@eager_under_compile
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
    return auto_settings(padded.detach().to(compute_dtype(padded.dtype)), lengths, plan)[0]


def _denoise_padded(
    x: torch.Tensor, lengths: torch.Tensor, plan: DenoisePlan, final: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """The filter on a validated padded batch x (B, N, D): points and normals (B, N, D).

    final: the call's own result: one INFO record per cloud (where INFO is enabled), and with
    ``sharpness_angle`` the normals re-estimated on the output (:meth:`FilterBatch.output_normals`).
    False for k="auto"'s trial runs, which score with the last pass's normals.
    """
    if x.numel() == 0:
        return x.clone(), torch.zeros_like(x)
    settings = auto_settings(x.detach().to(compute_dtype(x.dtype)), lengths, plan) if plan.k_mode == "auto" else None
    batch = FilterBatch(x, lengths, plan)
    state = iterate_passes(batch, plan, settings, final)
    corrected = (
        torch.full_like(state.running, bool(plan.bias_correction))
        if plan.bias_correction != "auto"
        else state.ratio < AUTO_BIAS_RATIO
    )
    if state.noise is not None:
        log_decisions(batch.cloud_of_row, state, corrected, batch.batch_size)
    current, normals = state.current, state.normals
    if plan.bias_correction:
        second, normals = batch.filter_pass(current, batch.sized(state.neighbours, state.sizes))
        current = bias_corrected_as_planned(batch, current, second, corrected)
    if final and plan.sharpness_angle is not None:
        normals = batch.output_normals(current)
    if final and plan.spread:
        current = batch.spread(current, normals)
    return batch.restore(x, current, normals)
