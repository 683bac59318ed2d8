"""Batching layouts: padded (B, N, D) + lengths and packed (N, D) + batch ids, and each cloud's frame.

The filter itself works on the padded layout; these helpers move between the two.
"""

from __future__ import annotations

import numpy as np
import torch


def segment_starts(counts):
    """The first index of each of S consecutive segments of ``counts`` (S,) items: torch or numpy.

    >>> segment_starts(torch.tensor([2, 0, 3]))
    tensor([0, 2, 2])
    """
    return np.cumsum(counts) - counts if isinstance(counts, np.ndarray) else torch.cumsum(counts, 0) - counts


def segment_boxes(points: torch.Tensor, segment: torch.Tensor, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The lowest and highest corners (S, D) of the box of each segment's points (M, D).

    segment (M,) gives each point's segment in 0 .. count - 1; an empty segment's box is (inf, -inf).
    """
    rows = segment[:, None].expand(-1, points.shape[-1])
    inf = torch.full((count, points.shape[-1]), float("inf"), dtype=points.dtype, device=points.device)
    return inf.scatter_reduce(0, rows, points, "amin"), (-inf).scatter_reduce(0, rows, points, "amax")


def gather_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]``: the rows of table (P, ...) at index (...), shape (*index.shape, ...).

    The same values as advanced indexing, by one ``index_select`` of the flattened index, which
    on a CPU gathers a (32K, 96) neighbourhood of 3-D points in half the time.
    """
    return table.index_select(0, index.reshape(-1)).view(*index.shape, *table.shape[1:])


def gather_centred(points: torch.Tensor, neighbours: torch.Tensor, complete: bool):
    """Each neighbourhood gathered and centred on its plain mean, empty slots masked out.

    Args:
        points: (P, D) table of points.
        neighbours: (M, k) rows of ``points``, -1 for an empty slot (at least one real per row).
        complete: no empty slots anywhere (then no mask is built).

    Returns:
        mask (M, k) bool or None when ``complete``, neighbourhoods (M, k, D) (empty slots hold
        row 0), plain means (M, D) of the real neighbours, and the neighbourhoods minus their
        means (M, k, D), zero in empty slots. The last two are views of coordinate-major
        tensors, (D, M) and (D, M, k): each coordinate, ``centred[..., d]``, is contiguous, so the
        statistics' elementwise arithmetic on it runs at full speed (on a CPU, 6x faster than
        on a stride-D view).
    """
    mask = None if complete else neighbours >= 0
    gathered = gather_rows(points, neighbours if complete else neighbours.clamp(min=0))
    coords = gathered.permute(2, 0, 1).contiguous()  # (D, M, k)
    if complete:
        mean = coords.mean(-1)
        return None, gathered, mean.T, (coords - mean[..., None]).permute(1, 2, 0)
    maskf = mask.to(points.dtype)
    mean = (coords * maskf).sum(-1) / maskf.sum(-1)
    return mask, gathered, mean.T, ((coords - mean[..., None]) * maskf).permute(1, 2, 0)


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype the filter computes in: float16 and bfloat16 in float32, the others in their own."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def full_lengths(x: torch.Tensor) -> torch.Tensor:
    """Lengths (B,) of a padded batch x (B, N, D) whose clouds all have N points."""
    return torch.full((x.shape[0],), x.shape[1], dtype=torch.long, device=x.device)


def lengths_to_mask(lengths: torch.Tensor, num_points: int) -> torch.Tensor:
    """Mask (B, N), True for the first ``lengths[b]`` rows of cloud b.

    >>> lengths_to_mask(torch.tensor([2, 0]), 3)
    tensor([[ True,  True, False],
            [False, False, False]])
    """
    return torch.arange(num_points, device=lengths.device) < lengths[:, None]


def _positions(batch: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Row of each packed point inside its own cloud, (N,)."""
    return torch.arange(batch.numel(), device=batch.device) - segment_starts(counts)[batch]


def packed_to_padded(
    x: torch.Tensor, batch: torch.Tensor, num_clouds: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pad a packed cloud set.

    Args:
        x: (N, D) points of all clouds, cloud after cloud.
        batch: (N,) sorted cloud id of each point.
        num_clouds: B; defaults to ``batch.max() + 1`` (0 for an empty input).

    Returns:
        padded (B, M, D) with M the largest cloud size, zero padding, and lengths (B,).

    >>> padded, lengths = packed_to_padded(torch.arange(6.).view(3, 2), torch.tensor([0, 0, 2]))
    >>> padded.shape, lengths.tolist()
    (torch.Size([3, 2, 2]), [2, 0, 1])
    """
    if num_clouds is None:
        num_clouds = int(batch.max()) + 1 if batch.numel() else 0
    counts = torch.bincount(batch, minlength=num_clouds)
    width = int(counts.max()) if num_clouds else 0
    padded = x.new_zeros(num_clouds, width, x.shape[-1])
    padded = padded.index_put((batch, _positions(batch, counts)), x)
    return padded, counts


def to_padded(x: torch.Tensor, lengths: torch.Tensor | None, batch: torch.Tensor | None):
    """Any validated layout as a padded batch, with the map back.

    Any validated layout as a padded batch: (padded (B, N, D), lengths (B,), restore), where
    ``restore`` maps a padded result (B, N, ...) back to x's layout.

    Args:
        x: (N, D) one cloud, (B, N, D) padded, or (N, D) packed with ``batch`` (N,).
        lengths: (B,) for the padded layout, or None (all N).
        batch: (N,) sorted cloud ids for the packed layout, or None.
    """
    if batch is not None:
        padded, counts = packed_to_padded(x, batch)
        return padded, counts, lambda out: padded_to_packed(out, batch)
    if x.dim() == 2:
        return x[None], full_lengths(x[None]), lambda out: out[0]
    return x, full_lengths(x) if lengths is None else lengths, lambda out: out


def padded_to_packed(padded: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`packed_to_padded`: (B, M, D) -> (N, D) in the order given by ``batch`` (N,)."""
    counts = torch.bincount(batch, minlength=padded.shape[0])
    return padded[batch, _positions(batch, counts)]


def cloud_frame(x: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre (B, 1, D) and radius (B, 1, 1) of each cloud's active points (B, N, D).

    The filter runs on (x - centre) / radius: float32 then keeps its precision
    far from the origin and squared distances neither underflow nor overflow.
    The centre is the bounding box's, lowest / 2 + highest / 2, and the radius
    its largest half-width, so neither overflows for any finite coordinates
    (a sum of coordinates would, near the dtype's largest value).
    The filter commutes with translation and scaling, so these are constants
    for autograd.
    """
    inside = active[..., None]
    lowest = torch.where(inside, x, torch.inf).amin(1, keepdim=True)
    highest = torch.where(inside, x, -torch.inf).amax(1, keepdim=True)
    present = torch.isfinite(lowest)  # clouds without active points
    centre = torch.where(present, lowest / 2 + highest / 2, 0.0)
    radius = torch.where(present, highest / 2 - lowest / 2, 0.0).amax(-1, keepdim=True)
    return centre, torch.where(radius > 0, radius, 1.0)
