"""``RPCANet``: a small network that corrects the robust-PCA step, on top of its local frame.

Per point p and pass: its neighbourhood (the k nearest, or every d-th of the k d nearest where the
noise is wide against them), the paper's robust weights (eq. 3), the weighted covariance and its
smallest eigenpair (eq. 4-5, :mod:`rpca_torch.linalg`), as in the filter. In that frame each
neighbour j has a height h_j = n . (p_j - p) and a squared tangential distance r_j^2; with the
frame's scale s (the neighbours' RMS distance from p), the cloud's noise estimate sigma
(:func:`rpca_torch.selection.noise_sigma`) and the eigenvalues, a deep set gives each neighbour a
share of the point's move along the normal,

    delta = sum_j (a_j + b_j / k) h_j,

a = softmax over the neighbours of one output of a per-neighbour MLP, b its other output (signed:
negative shares can cancel the curvature's pull, as a quadratic fit does). The MLP sees each
neighbour's h_j^2, r_j^2 and robust weight, its point's frame, and the mean and max over the
neighbours of a first per-neighbour MLP of the same: all even in the heights, so delta is odd in
them and flipping the normal changes nothing. The last layer starts at zero: an untrained net is
the paper's pass with shift and shrinkage prevention on (which moves p by the plain mean height of
its neighbours), no bias correction. Its inputs are invariant to rotations, translations and
scaling, so its output is equivariant to them (exactly for clouds of up to NOISE_QUERIES points,
whose sigma uses every point). The tangent axes are not used: on nearly flat neighbourhoods their
order and signs are arbitrary and the eigen solver's gradient for them has no bound. The pass runs
``iterations`` times with shared weights, neighbourhoods and sigma recomputed each time. Trained at
k = 48, it runs at any k; ``k="auto"`` (the default of :meth:`RPCANet.pretrained`) picks each
cloud's size by the recorruption estimate of :mod:`rpca_torch.selection`.

The shipped weights (``weights/rpcanet.pt``, with the training's record beside them) come from
``benchmarks/train_net.py``; its docstring names the data and the loss, docs/rpcanet.md the results.
"""

from __future__ import annotations

import functools
import logging
from importlib.resources import files
from typing import NamedTuple

import torch
from torch import nn

from . import _checks
from .adaptive import cloud_medians
from .auto import padded_crops, trial_noise
from .batching import compute_dtype, gather_centred, lengths_to_mask, to_padded
from .functional import eager_under_compile
from .linalg import smallest_eigenpair, weighted_mean_cov
from .options import CloudDecision, DenoisePlan, RPCAResult, checked_noise, noise_per_cloud
from .passes import FilterBatch
from .selection import normal_residual, recorrupted
from .stages import robust_weights

_log = logging.getLogger("rpca_torch")

WEIGHTS_FILE = "weights/rpcanet.pt"
NET_K = 48  # the size it was trained at
# k="auto": per cloud, the size of least recorrupted error (rpca_torch.selection, as the filter's
# k="auto"), tried in ascending order until every cloud's error has risen NET_K_RISES times in a row,
# over NET_DRAWS draws. Compared on the quality benchmark's clouds (docs/rpcanet.md): one draw and
# two rises took a median 1.8x preset("auto")'s time per cloud where two draws and every size took
# 3.7x, for a geometric mean of the error 0.80x preset("auto")'s either way; stopping at the first
# rise cost more than it saved (the error is flat at small k on dense clouds; noise stopped it early).
NET_K_CANDIDATES = (16, 24, 32, 48, 64, 96)
NET_K_RISES = 2
NET_DRAWS = 1
NET_ITERATIONS = 3
NET_HIDDEN = 32
# Neighbourhoods at least NET_RADIUS noise sigmas wide, by taking every d-th of the k d nearest, d <= NET_MAX_DILATION.
NET_RADIUS = 3.0
NET_MAX_DILATION = 4
# The widest search a pass makes, k d neighbours a point (its (M, k d) indices are held whole): a
# larger k dilates less (k = 96: d <= 2).
NET_WIDEST = NET_K * NET_MAX_DILATION
# Neighbours per chunk of the per-neighbour networks (2048 points at k = 48, 1024 at k = 96): at 32
# channels about 12 MB per activation. 4096 points at k = 48 were as fast, and twice that at k = 96
# 1.3x slower (200K points, benchmarks' noisy sphere; this machine's timings vary by 30 %).
NET_CHUNK_NEIGHBOURS = 2048 * 48
# Per neighbour: (h/s)^2, r^2/s^2 and count * w (the robust weight, 1 for equal weights); per point:
# lambda_min / s^2, trace / s^2 (the frame's flatness and spread) and sigma / s, clamped (a
# neighbourhood of coincident points has s = 0).
NEIGHBOUR_FEATURES = 3
POINT_FEATURES = 3
MAX_NOISE_TO_SCALE = 10.0


class RPCANet(nn.Module):
    """A learned correction of the robust-PCA pass, applied ``iterations`` times with shared weights.

    Args:
        k: neighbourhood size (>= 3), the point itself included, or "auto": per cloud, the one of
            NET_K_CANDIDATES whose output has the least recorrupted error (:mod:`rpca_torch.selection`;
            the choice runs the net on each cloud's crop, with added noise, once per size tried, and
            is made without gradients).
        iterations: passes (>= 1), neighbourhoods recomputed before each.
        hidden: channels of the per-neighbour networks (4,546 parameters at 32).
        max_dilation: the widest dilation d of a neighbourhood (1: always the k nearest).
        return_normals: ``forward`` returns ``RPCAResult(points, normals)``, the normals of the last
            pass's robust frames (sign arbitrary, as the filter's).
        noise: with k="auto", the noise's standard deviation in the input's units where it is known:
            one for every cloud, or one per cloud of a batch (a sequence, or a 1-D tensor or array).
            The size choice scores its trials with it instead of estimating it (as the filter's
            ``noise``: docs/auto_k.md); the net's own inputs still use its estimate of each pass.

    Shape:
        - x: (N, 3), (B, N, 3) with optional ``lengths`` (B,), or packed (N, 3) with ``batch`` (N,).
        - output: same shape, dtype and device as x. Clouds of fewer than 3 points and padding rows
          are returned unchanged.

    Gradients flow to x and to the parameters through the neighbourhood statistics, the eigen
    solve and the networks; neighbourhoods and sigma are constants.

    Example:
        >>> net = RPCANet.pretrained()
        >>> net(torch.rand(2, 200, 3)).shape
        torch.Size([2, 200, 3])
    """

    def __init__(
        self,
        k: int | str = NET_K,
        iterations: int = NET_ITERATIONS,
        hidden: int = NET_HIDDEN,
        max_dilation: int = NET_MAX_DILATION,
        return_normals: bool = False,
        noise: float | tuple[float, ...] | None = None,
    ) -> None:
        super().__init__()
        self.k = _checks.check_choice(k, ("auto",), "k") if isinstance(k, str) else _checks.check_int(k, 3, "k")
        self.noise = checked_noise(noise, self.k, "auto" if self.k == "auto" else "fixed")
        self.iterations = _checks.check_int(iterations, 1, "iterations")
        self.hidden = _checks.check_int(hidden, 1, "hidden")
        self.max_dilation = _checks.check_int(max_dilation, 1, "max_dilation")
        self.return_normals = _checks.check_switch(return_normals, "return_normals")
        self.encoder = _NeighbourMLP(NEIGHBOUR_FEATURES, POINT_FEATURES, hidden, hidden)
        self.head = _NeighbourMLP(hidden, 2 * hidden + POINT_FEATURES, hidden, 2)
        nn.init.zeros_(self.head.rest.weight)  # start as the paper's pass: equal shares, no signed part
        nn.init.zeros_(self.head.rest.bias)

    @classmethod
    def pretrained(
        cls, k: int | str = "auto", return_normals: bool = False, noise: float | tuple[float, ...] | None = None
    ) -> RPCANet:
        """The net with the weights shipped in the package, in eval mode, at neighbourhood size ``k``.

        The weights were trained at k = NET_K (``benchmarks/train_net.py``); ``k``, ``return_normals``
        and ``noise`` as in the constructor.
        """
        saved = _shipped_weights()
        net = cls(**{**saved["config"], "k": k}, return_normals=return_normals, noise=noise)
        net.load_state_dict(saved["state_dict"])
        return net.eval()

    def forward(
        self, x: torch.Tensor, lengths: torch.Tensor | None = None, batch: torch.Tensor | None = None
    ) -> torch.Tensor | RPCAResult:
        """Denoised x, in x's layout (see the class docstring); with ``return_normals``, and its normals."""
        _checks.check_points(x)
        if x.shape[-1] != 3:
            raise ValueError(f"RPCANet denoises 3-D points (last dimension 3), got last dimension {x.shape[-1]}")
        lengths = _checks.check_lengths(lengths, x)
        batch = _checks.check_batch(batch, x)
        padded, lengths, restore = to_padded(x, lengths, batch)
        _checks.check_finite(padded.detach(), lengths_to_mask(lengths, padded.shape[1]))
        if padded.numel() == 0:
            return RPCAResult(x.clone(), torch.zeros_like(x)) if self.return_normals else x.clone()
        sizes = None
        if self.k == "auto":
            sizes = self._chosen_sizes(padded.detach().to(compute_dtype(padded.dtype)), lengths)
        passes = self._denoise_padded(padded, lengths, sizes)
        if _log.isEnabledFor(logging.INFO):
            noise = passes.noise if self.noise is None else noise_per_cloud(self.noise, len(lengths), passes.noise)
            self._log_decisions(lengths, sizes, noise)
        points, normals = restore(passes.points), restore(passes.normals)
        return RPCAResult(points, normals) if self.return_normals else points

    def _log_decisions(self, lengths: torch.Tensor, sizes: torch.Tensor | None, noise: torch.Tensor) -> None:
        """One INFO record per filtered cloud, as the filter's: its :class:`CloudDecision` (no bias correction).

        lengths (B,) points per cloud, sizes (B,) the chosen sizes (None: fixed k), noise (B,) the given
        sigmas (``noise``), else the first pass's estimates, in the input's units.
        """
        for cloud, count in enumerate(lengths.tolist()):
            if count >= 3:
                size = int(sizes[cloud]) if sizes is not None else None
                decision = CloudDecision(cloud, len(lengths), size, self.iterations, float(noise[cloud]), None, False)
                _log.info("%s", decision.describe(), extra={"decision": decision})

    def _denoise_padded(
        self,
        x: torch.Tensor,
        lengths: torch.Tensor,
        sizes: torch.Tensor | None,
        first_sigma: torch.Tensor | None = None,
    ) -> _Passes:
        """The passes on a validated padded batch x (B, N, 3).

        lengths (B,) real points per cloud; sizes (B,) each cloud's neighbourhood size (None: ``self.k``);
        first_sigma (B,) the first pass's noise estimates, if known (:func:`_unit_noise_levels` of x).
        """
        work = FilterBatch(x, lengths, DenoisePlan.validated(k=self.k if sizes is None else int(sizes.max())))
        current = work.layout.table  # (B N, 3) in each cloud's unit frame
        rows = work.layout.rows
        normals = torch.zeros_like(current)
        first_sigma = work.unit_noise_levels(current) if first_sigma is None else first_sigma
        for iteration in range(self.iterations):
            sigma = work.unit_noise_levels(current) if iteration else first_sigma  # (B,)
            neighbours = self._neighbourhoods(work, current, sigma, sizes)  # (M, k)
            sigma = sigma[work.cloud_of_row]
            moved, row_normals = self._pass(current, neighbours, rows, sigma)
            current = work.on_rows(current, moved)
            normals = work.on_rows(normals, row_normals)
        return _Passes(*work.restore(x, current, normals), first_sigma * work.layout.scale.view(-1))

    @eager_under_compile  # torch.compile sees one opaque call, not a graph per size tried
    def _chosen_sizes(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """k="auto": each cloud's size (B,) of least recorrupted error, for x (B, N, 3) with lengths (B,).

        Every size runs on all clouds' crops at once; a cloud settles once its error has risen
        NET_K_RISES times in a row; a cloud too small to filter, or without noise, keeps the first size.
        """
        with torch.no_grad():
            crops, crop_lengths, counted = padded_crops(x, lengths)
            sigma = trial_noise(crops, crop_lengths, self.noise)
            draws = [recorrupted(crops, crop_lengths, sigma, draw) for draw in range(NET_DRAWS)]
            draw_sigmas = [_unit_noise_levels(first, crop_lengths) for first, _ in draws]  # the same for every size
            least = torch.full_like(sigma, torch.inf)
            sizes = torch.full(sigma.shape, NET_K_CANDIDATES[0], dtype=torch.long, device=x.device)
            rises = torch.zeros_like(sizes)
            settled = torch.zeros_like(sizes, dtype=torch.bool)  # a settled cloud's size is final, as if alone
            for k in NET_K_CANDIDATES:
                trial = torch.full_like(sizes, k)
                error = torch.full_like(least, torch.nan)
                active = (~settled).nonzero()[:, 0]  # only the clouds still choosing run this size
                error[active] = torch.stack(
                    [
                        normal_residual(
                            *self._denoise_padded(
                                first[active], crop_lengths[active], trial[active], first_sigma[active]
                            )[:2],
                            second[active],
                            counted[active],
                        )
                        for (first, second), first_sigma in zip(draws, draw_sigmas, strict=True)
                    ]
                ).mean(0)
                better = (error < least) & ~settled
                least, sizes = torch.where(better, error, least), torch.where(better, trial, sizes)
                rises = torch.where(better, 0, rises + 1)
                settled |= (rises >= NET_K_RISES) | error.isnan() | (sigma == 0)
                if bool(settled.all()):
                    break
            return sizes

    def _neighbourhoods(
        self, work: FilterBatch, current: torch.Tensor, sigma: torch.Tensor, sizes: torch.Tensor | None
    ) -> torch.Tensor:
        """(M, k) neighbours of the filtered rows of ``current`` (B N, 3): every d-th of the k d nearest.

        k is each cloud's size (sizes (B,); None: ``self.k``; rows of smaller clouds end in -1). d per
        cloud: the least integer, at most ``max_dilation`` and NET_WIDEST / k, for which the
        neighbourhood's radius, about sqrt(d) times the cloud's median distance to the k-th nearest,
        reaches NET_RADIUS sigma (B,).
        """
        size = torch.full_like(work.layout.active_lengths, self.k) if sizes is None else sizes  # (B,)
        width = int(size.max())
        nearest = work.sized(work.neighbourhoods(current, width), sizes)
        if self.max_dilation == 1:
            return nearest
        with torch.no_grad():
            last_slot = (nearest >= 0).sum(1, keepdim=True) - 1  # k - 1, or less in a cloud of fewer points
            farthest = nearest.gather(1, last_slot)[:, 0]
            reach = (current[farthest] - current[work.layout.rows]).norm(dim=-1)
            reach = cloud_medians(reach, work.cloud_of_row, work.batch_size)
            wanted = (NET_RADIUS * sigma / reach.clamp_min(torch.finfo(current.dtype).tiny)).square().ceil()
            limit = (NET_WIDEST // size).clamp(1, self.max_dilation)
            dilation = torch.minimum(wanted.clamp(1, self.max_dilation).long(), limit)  # (B,)
            if bool((dilation == 1).all()):
                return nearest
            del nearest, farthest, reach  # the wide search takes their place (at 10^6 points, ~1 GB)
            search = int((size * dilation).max())
            wide = work.neighbourhoods(current, search)
            slots = torch.arange(width, device=current.device) * dilation[work.cloud_of_row, None]  # (M, k)
            return work.sized(wide.gather(1, slots.clamp_(max=search - 1)), sizes)

    def _pass(self, table, neighbours, rows, sigma) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_step` on all M rows, NET_CHUNK_NEIGHBOURS neighbours at a time: moved points and normals (M, 3)."""
        if len(rows) == 0:  # no cloud of 3 points or more
            return table[rows], table[rows]
        size = max(1, NET_CHUNK_NEIGHBOURS // neighbours.shape[1])
        chunks = [
            self._step(table, neighbours[i : i + size], rows[i : i + size], sigma[i : i + size])
            for i in range(0, len(rows), size)
        ]
        return torch.cat([c[0] for c in chunks]), torch.cat([c[1] for c in chunks])

    def _step(
        self, table: torch.Tensor, neighbours: torch.Tensor, rows: torch.Tensor, sigma: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One pass on m rows: their moved points (m, 3) and normals (m, 3).

        Args:
            table: (P, 3) every point.
            neighbours: (m, k) rows of ``table``, -1 for an empty slot; slot 0 the point itself.
            rows: (m,) the points' own rows of ``table``.
            sigma: (m,) the noise sigma of each point's cloud.
        """
        point = table[rows]
        frame = _local_frame(table, neighbours, point, sigma)
        dtype = self.head.rest.weight.dtype  # the networks run in their parameters' dtype
        even = torch.stack([frame.height.square(), frame.radial, frame.weight], -1).to(dtype)  # (m, k, 3)
        context = frame.context.to(dtype)
        encoded = self.encoder(even, context)  # (m, k, H)
        mask = frame.mask[..., None]
        complete = bool(frame.mask.all())  # no empty slot: the maxima and the softmax need no mask (same values)
        most = encoded if complete else encoded.masked_fill(~mask, -torch.inf)
        pooled = torch.cat([(encoded * mask).sum(1) / mask.sum(1), most.amax(1), context], -1)
        logits, signed = self.head(encoded, pooled).to(table.dtype).unbind(-1)  # (m, k) each
        logits = logits if complete else logits.masked_fill(~frame.mask, -torch.inf)
        share = torch.softmax(logits, -1) + signed * frame.mask / mask.sum(1)
        delta = (share * frame.height).sum(-1) * frame.scale
        return point + delta[:, None] * frame.normal, frame.normal


@functools.cache
def _shipped_weights() -> dict:
    """The shipped weights file's config and state_dict, read once per process (load_state_dict copies them)."""
    with files("rpca_torch").joinpath(WEIGHTS_FILE).open("rb") as f:
        return torch.load(f, map_location="cpu", weights_only=True)


def _unit_noise_levels(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Each cloud's noise estimate (B,) in its unit frame, as a first pass on x (B, N, 3), lengths (B,), sees it."""
    work = FilterBatch(x, lengths, DenoisePlan.validated(k=NET_K))
    return work.unit_noise_levels(work.layout.table)


class _Passes(NamedTuple):
    """What :meth:`RPCANet._denoise_padded` returns."""

    points: torch.Tensor  # (B, N, 3)
    normals: torch.Tensor  # (B, N, 3) of the last pass's frames
    noise: torch.Tensor  # (B,) the first pass's noise estimate, in the input's units


class _NeighbourMLP(nn.Module):
    """relu(A f_j + B c + bias) then a linear layer, on each neighbour's features f (m, k, F) and its point's c (m, C).

    The first layer is split so that its point part is computed once per point, not per neighbour.
    """

    def __init__(self, features: int, context: int, hidden: int, out: int) -> None:
        super().__init__()
        self.neighbour = nn.Linear(features, hidden)
        self.point = nn.Linear(context, hidden, bias=False)
        self.rest = nn.Linear(hidden, out)

    def forward(self, features: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        return self.rest(torch.relu(self.neighbour(features) + self.point(context)[:, None]))


class _Frame(NamedTuple):
    """The robust local frame of m points, in units of its scale (neighbours' RMS distance from the point)."""

    mask: torch.Tensor  # (m, k) real neighbours
    normal: torch.Tensor  # (m, 3) eigenvector of the weighted covariance's smallest eigenvalue
    height: torch.Tensor  # (m, k) n . (p_j - p) / scale
    radial: torch.Tensor  # (m, k) |tangential part of p_j - p|^2 / scale^2
    weight: torch.Tensor  # (m, k) count * w_j, the robust weights (eq. 3), 1 where all are equal
    context: torch.Tensor  # (m, 3) lambda_min / scale^2, trace / scale^2, sigma / scale (clamped)
    scale: torch.Tensor  # (m,)


def _local_frame(table: torch.Tensor, neighbours: torch.Tensor, point: torch.Tensor, sigma: torch.Tensor) -> _Frame:
    """The frame of points (m, 3) with neighbours (m, k) in table (P, 3) and their clouds' sigma (m,)."""
    mask, gathered, _, centred = gather_centred(table, neighbours, complete=False)
    maskf = mask.to(table.dtype)
    count = maskf.sum(-1, keepdim=True)  # (m, 1)
    weights = robust_weights(centred, mask, "inverse")
    offsets = (gathered - point[:, None]) * maskf[..., None]  # (m, k, 3)
    distance2 = offsets.square().sum(-1)
    spread = (distance2.sum(-1, keepdim=True) / count).clamp_min(torch.finfo(table.dtype).tiny)  # scale^2
    _, cov = weighted_mean_cov(offsets, weights)
    value, normal = smallest_eigenpair(cov)
    height = (offsets * normal[:, None]).sum(-1)
    radial = (distance2 - height.square()).clamp_min(0.0) / spread
    scale = spread.sqrt()
    trace = cov.diagonal(dim1=-2, dim2=-1).sum(-1, keepdim=True)
    noise = (sigma[:, None] / scale).clamp(max=MAX_NOISE_TO_SCALE)
    context = torch.cat([value[:, None] / spread, trace / spread, noise], -1)
    return _Frame(mask, normal, height / scale, radial, weights * count, context, scale[:, 0])
