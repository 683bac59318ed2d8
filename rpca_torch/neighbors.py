"""Exact k-nearest-neighbour search with one signature and three backends.

Conventions shared by every backend (so that they are interchangeable):

* neighbours are sorted by distance and the query point itself comes first,
  even when it has exact duplicates;
* a cloud of L < k points gives each of its points all L points, and the
  remaining k - L slots hold -1, as do the rows of padding;
* indices count from the start of each cloud (padded input) or of the whole
  tensor (packed input with ``batch``).

Backends: ``"brute"`` (pure torch, any device, memory bounded by chunking the
queries), ``"kdtree"`` (scipy's cKDTree on all CPU cores), ``"pykdtree"`` (pykdtree's
OpenMP k-d tree, the same search 1.4-2.6x faster; optional extra ``rpca-torch[fast]``),
``"torch_cluster"`` (torch-cluster's ``knn``, CPU and CUDA; optional extra
``rpca-torch[cluster]``) and ``"grid"`` (:mod:`rpca_torch.grid`). ``"auto"`` picks by device and size, see
:func:`resolve_backend`.
"""

from __future__ import annotations

import importlib.util
from typing import NamedTuple

import numpy as np
import torch

from . import _checks
from ._types import KNN_BACKENDS
from .batching import cloud_frame, compute_dtype, full_lengths, lengths_to_mask, segment_starts, to_padded
from .grid import knn_grid

# Pairwise distances held at once by the brute-force search (elements, not bytes).
BRUTE_CHUNK_ELEMENTS = 1 << 24
# On CPU, the largest cloud size up to which torch-cluster (when installed) is
# the fastest, and up to which brute force beats building a tree; measured by
# benchmarks/knn_backends.py, see docs/knn_backends.md.
CPU_TORCH_CLUSTER_MAX_POINTS = 1024
CPU_BRUTE_MAX_POINTS = 256
# cKDTree queries of fewer results (queries x k) run in one thread: starting the workers costs more
# than they save. On this 2-core CPU, 2048 points at k = 16 once took 3.4 ms in one thread against
# 4.8 ms with both; on another day 4.1 against 3.6 ms, and from 65536 results on the threads won by
# 1.6-1.9x every time (1024-4096 points, k = 8-64).
KDTREE_THREADS_MIN_RESULTS = 65536
# A k-d tree is asked this many results (queries x k) at a time (tree_query).
TREE_QUERY_RESULTS = 1 << 22
# On CUDA without torch-cluster, the cloud size from which the O(N k) grid search replaces the
# O(N^2) brute force. An estimate, not a measurement: no GPU was lent to this project (a GPU run
# of benchmarks/knn_backends.py through .ci/gpu_check.sh measures the crossover).
CUDA_GRID_MIN_POINTS = 200_000


def has_torch_cluster() -> bool:
    """Whether the optional torch-cluster backend is installed."""
    return importlib.util.find_spec("torch_cluster") is not None


def has_pykdtree() -> bool:
    """Whether the optional pykdtree backend is installed."""
    return importlib.util.find_spec("pykdtree") is not None


def resolve_backend(backend: str, device: torch.device, max_points: int) -> str:
    """The backend that ``backend`` means for a batch on ``device`` whose largest cloud has ``max_points``.

    ``"auto"``: on CUDA, torch-cluster when installed, else brute force up to
    CUDA_GRID_MIN_POINTS points and the grid search beyond. On CPU, pykdtree when
    installed for clouds of more than 256 points: the fastest backend at every size
    and layout measured, from single clouds of 256 points to 10^6 and batches of
    256 x 256 (docs/knn_backends.md), with cKDTree's neighbours. Without it, for
    clouds of up to 1024 points torch-cluster when installed (faster than cKDTree
    on batches of small clouds), else brute force up to 256 points; beyond,
    scipy's cKDTree, 2x faster than torch-cluster from 16K points on.
    """
    if backend == "auto":
        if device.type == "cuda":
            if has_torch_cluster():
                return "torch_cluster"
            return "grid" if max_points >= CUDA_GRID_MIN_POINTS else "brute"
        if max_points > CPU_BRUTE_MAX_POINTS and has_pykdtree():
            return "pykdtree"
        if max_points <= CPU_TORCH_CLUSTER_MAX_POINTS and has_torch_cluster():
            return "torch_cluster"
        return "brute" if max_points <= CPU_BRUTE_MAX_POINTS else "kdtree"
    if backend == "pykdtree" and not has_pykdtree():
        raise ImportError("knn backend 'pykdtree' needs the pykdtree package: pip install 'rpca-torch[fast]'")
    if backend == "torch_cluster" and not has_torch_cluster():
        raise ImportError(
            "knn backend 'torch_cluster' needs the torch-cluster package: "
            "pip install --no-build-isolation 'rpca-torch[cluster]'"
        )
    if backend in ("kdtree", "pykdtree") and device.type != "cpu":
        raise ValueError(f"knn backend {backend!r} runs on CPU tensors only, got a tensor on {device}")
    return backend


def knn(
    x: torch.Tensor,
    k: int,
    lengths: torch.Tensor | None = None,
    batch: torch.Tensor | None = None,
    backend: str = "auto",
) -> torch.Tensor:
    """Indices of the k nearest neighbours of every point, the point itself first.

    Args:
        x: (N, D) one cloud, (B, N, D) a padded batch, or (N, D) packed clouds
            with ``batch``. D is 2 or 3.
        k: number of neighbours, >= 1, the point itself included.
        lengths: (B,) number of real points in each padded cloud.
        batch: (N,) sorted cloud id of each point of a packed input.
        backend: "auto", "brute", "kdtree", "pykdtree", "torch_cluster" or "grid" (:mod:`rpca_torch.grid`).

    Returns:
        (N, k) or (B, N, k) int64 indices, sorted by distance; -1 in the slots
        a small cloud cannot fill and in padding rows. Padded indices count
        within each cloud, packed ones within the whole of ``x``.

    >>> x = torch.tensor([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    >>> knn(x, 2)
    tensor([[0, 1],
            [1, 0],
            [2, 1]])
    """
    _checks.check_points(x)
    k = _checks.check_int(k, 1, "k")
    _checks.check_choice(backend, KNN_BACKENDS, "backend")
    lengths = _checks.check_lengths(lengths, x)
    batch = _checks.check_batch(batch, x)
    padded, lengths, restore = to_padded(x.detach(), lengths, batch)
    valid = lengths_to_mask(lengths, padded.shape[1])
    _checks.check_finite(padded, valid)
    if padded.numel():  # each cloud in its own unit frame: distances neither overflow nor underflow
        centre, radius = cloud_frame(padded.to(compute_dtype(padded.dtype)), valid)
        padded = torch.where(valid[..., None], (padded - centre) / radius, 0.0)
    idx = knn_padded(padded, lengths, k, backend)
    if batch is not None:  # packed indices count within the whole of x
        idx = torch.where(idx >= 0, idx + segment_starts(lengths)[:, None, None], idx)
    return restore(idx)


def knn_padded(x: torch.Tensor, lengths: torch.Tensor, k: int, backend: str, z_ordered: bool = False) -> torch.Tensor:
    """:func:`knn` on a validated padded batch x (B, N, D) with lengths (B,): (B, N, k) indices.

    ``z_ordered``: the clouds are already sorted by :func:`spatial_order`.
    """
    num_points = x.shape[1]
    max_len = int(lengths.max()) if lengths.numel() else 0
    backend = resolve_backend(backend, x.device, max_len)
    width = min(k, max_len)
    if width == 0:
        return torch.full((*x.shape[:2], k), -1, dtype=torch.long, device=x.device)
    x = x.to(compute_dtype(x.dtype))
    if backend == "brute":
        idx = _knn_brute(x, lengths, width)
    elif backend in ("kdtree", "pykdtree"):
        idx = _knn_kdtree(x, lengths, width, z_ordered, backend)
    elif backend == "grid":
        idx = knn_grid(x, lengths, width)
    else:
        idx = _knn_torch_cluster(x, lengths, width)
    if backend == "torch_cluster" and x.device.type != "cpu":
        idx = _sort_by_distance(x, idx)  # the CPU search returns sorted rows; the CUDA order is not documented
    if backend not in ("brute", "grid"):  # those two put the point itself first already
        idx = self_first(idx)
    if width < k:
        idx = torch.nn.functional.pad(idx, (0, k - width), value=-1)
    if bool((lengths < num_points).any()):
        idx = idx.masked_fill(~lengths_to_mask(lengths, num_points)[..., None], -1)
    return idx


def spatial_order(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Permutation (B, N) that sorts each cloud of x (B, N, D) along a Z-order (Morton) curve.

    The first ``lengths[b]`` rows of cloud b are sorted; padding rows stay
    behind them in their order. Points close in space end up close in memory,
    which makes tree queries and neighbourhood gathers 3x faster on large
    clouds (benchmarks/speed.py).
    """
    valid = lengths_to_mask(lengths, x.shape[1])[..., None]
    lowest = torch.where(valid, x, float("inf")).amin(1, keepdim=True)
    span = (torch.where(valid, x, -float("inf")).amax(1, keepdim=True) - lowest).amax(-1, keepdim=True)
    span = torch.where(span > 0, span, 1.0)
    cells = ((x - lowest) / span * _MORTON_CELLS).clamp(0, _MORTON_CELLS).long()
    code = _interleave(cells)
    code = code.masked_fill(~valid[..., 0], torch.iinfo(torch.int64).max)
    return torch.argsort(code, dim=1, stable=True)


_MORTON_CELLS = (1 << 21) - 1


def _interleave(cells: torch.Tensor) -> torch.Tensor:
    """Morton codes (...,) of integer cells (..., D), D in {2, 3}, 21 bits per axis."""
    if cells.shape[-1] == 2:
        shifts = [
            (16, 0x0000FFFF0000FFFF),
            (8, 0x00FF00FF00FF00FF),
            (4, 0x0F0F0F0F0F0F0F0F),
            (2, 0x3333333333333333),
            (1, 0x5555555555555555),
        ]
    else:
        shifts = [
            (32, 0x1F00000000FFFF),
            (16, 0x1F0000FF0000FF),
            (8, 0x100F00F00F00F00F),
            (4, 0x10C30C30C30C30C3),
            (2, 0x1249249249249249),
        ]
    spread = cells
    for shift, mask in shifts:
        spread = (spread | (spread << shift)) & mask
    code = spread[..., 0]
    for axis in range(1, cells.shape[-1]):
        code = code | (spread[..., axis] << axis)
    return code


def _knn_brute(x: torch.Tensor, lengths: torch.Tensor, k: int) -> torch.Tensor:
    """Exact search by chunks of queries; distances computed directly, not through |a|^2 + |b|^2 - 2ab."""
    batch_size, num_points, _ = x.shape
    x = x - x.mean(1, keepdim=True)  # small coordinates keep the direct differences exact
    outside = ~lengths_to_mask(lengths, num_points)[:, None, :]  # (B, 1, N)
    chunk = max(1, BRUTE_CHUNK_ELEMENTS // max(1, batch_size * num_points))
    out = []
    for start in range(0, num_points, chunk):
        queries = x[:, start : start + chunk]
        dist = torch.cdist(queries, x, compute_mode="donot_use_mm_for_euclid_dist")  # (B, c, N)
        dist = dist.masked_fill(outside, float("inf"))
        rows = torch.arange(start, start + queries.shape[1], device=x.device)
        dist[:, torch.arange(rows.numel(), device=x.device), rows] = -1.0  # self first, even among duplicates
        dist, idx = torch.topk(dist, k, dim=-1, largest=False, sorted=True)
        out.append(idx.masked_fill(torch.isinf(dist), -1))
    return torch.cat(out, 1)


def _knn_kdtree(x: torch.Tensor, lengths: torch.Tensor, k: int, z_ordered: bool, library: str) -> torch.Tensor:
    """Neighbours of a batch of clouds from one k-d tree (``library``: "kdtree", scipy's, or "pykdtree").

    One tree over all clouds, moved apart along the first axis further than any is wide,
    so that each point's own cloud comes first; neighbours from other clouds are dropped.
    """
    batch_size, num_points, _ = x.shape
    lengths_np = lengths.cpu().numpy()
    valid = lengths_to_mask(lengths.cpu(), num_points).numpy()
    points = x.detach().cpu().double().numpy()[valid]  # (M, D), cloud after cloud
    cloud = np.repeat(np.arange(batch_size), lengths_np)
    starts = segment_starts(lengths_np)
    if batch_size > 1:
        offsets = _separating_offsets(points, cloud, batch_size)
        if offsets is None:  # clouds of very different sizes: the shifts would cost the small ones precision
            return torch.cat(
                [_knn_kdtree(x[b : b + 1], lengths[b : b + 1], k, z_ordered, library) for b in range(batch_size)]
            )
        points = points + offsets[:, None] * np.eye(points.shape[1])[0]
    # Queries run in Z-order: 3x faster on large clouds than in random order.
    queries = None if z_ordered else (spatial_order(x.detach().cpu(), lengths.cpu()).numpy() + starts[:, None])[valid]
    asked = points if queries is None else points[queries]
    packed = tree_query(points, asked, min(k, len(points)), library, rows=queries)[1]  # (M, k), in points' order
    if batch_size > 1:  # to indices within each cloud; only a cloud of fewer than k points reaches into others
        packed -= starts[cloud][:, None]
        own_length = lengths_np[cloud]
        short = own_length < packed.shape[1]
        if short.any():
            local = packed[short]
            packed[short] = np.where((local < 0) | (local >= own_length[short, None]), -1, local)
    if packed.shape[1] < k:
        packed = np.pad(packed, ((0, 0), (0, k - packed.shape[1])), constant_values=-1)
    if (lengths_np == num_points).all():  # no padding: packed is already (B, N, k) row-major
        return torch.from_numpy(packed).view(batch_size, num_points, k).to(x.device)
    idx = np.full((batch_size, num_points, k), -1, dtype=np.int64)
    idx[valid] = packed
    return torch.from_numpy(idx).to(x.device)


def tree_query(
    points: np.ndarray, queries: np.ndarray, k: int, library: str, rows: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest of points (M, D) float64 to each query (Q, D), nearest first, from a k-d tree.

    Args:
        points: (M, D) float64, C-contiguous.
        queries: (Q, D) float64, C-contiguous.
        k: neighbours per query, 1 to M.
        library: "kdtree" (scipy's cKDTree) or "pykdtree".
        rows: (Q,) int64, a permutation of 0 .. Q - 1: the row of the results that each query's
            answer fills (default: its own), so that queries asked in another order need no second
            (Q, k) array.

    Returns:
        each query's k-th distance (Q,) float64 and the indices (Q, k) int64.

    The tree is built once and asked TREE_QUERY_RESULTS results at a time, so the libraries' own
    results (all k distances as float64, pykdtree's indices as uint32) never exceed one chunk's.
    """
    if library == "pykdtree":
        from pykdtree.kdtree import KDTree

        tree = KDTree(points, leafsize=16)

        def ask(chunk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return tree.query(chunk, k=k)
    else:
        from scipy.spatial import cKDTree

        tree = cKDTree(points)
        workers = -1 if len(queries) * k >= KDTREE_THREADS_MIN_RESULTS else 1

        def ask(chunk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return tree.query(chunk, k=k, workers=workers)

    kth = np.empty(len(queries), dtype=np.float64)
    idx = np.empty((len(queries), k), dtype=np.int64)
    step = max(1, TREE_QUERY_RESULTS // k)
    for begin in range(0, len(queries), step):
        dist, found = ask(queries[begin : begin + step])
        filled = slice(begin, begin + len(dist)) if rows is None else rows[begin : begin + len(dist)]
        kth[filled] = dist.reshape(len(dist), k)[:, -1]
        idx[filled] = found.reshape(len(dist), k)
    return kth, idx


def _separating_offsets(points: np.ndarray, cloud: np.ndarray, batch_size: int) -> np.ndarray | None:
    """Shifts that place the clouds one after another along the first axis.

    Shift (M,) along the first axis for each point, placing the clouds one after another
    with gaps larger than the widest cloud's diameter; None if the clouds' diameters differ by
    more than 1000x (the largest gap would cost the smallest cloud too much precision) or all
    clouds are single repeated points (no scale to size a gap by).
    """
    counts = np.bincount(cloud, minlength=batch_size)
    present = counts > 0
    starts = segment_starts(counts)[present]
    lowest = np.zeros((batch_size, points.shape[1]))
    extent = np.zeros((batch_size, points.shape[1]))
    lowest[present] = np.minimum.reduceat(points, starts)  # clouds are contiguous in points
    extent[present] = np.maximum.reduceat(points, starts) - lowest[present]
    diameter = np.linalg.norm(extent, axis=1)
    largest = diameter.max()
    if largest == 0 or diameter[diameter > 0].min() < 1e-3 * largest:
        return None
    gap = 2.0 * largest
    widths = extent[:, 0] + gap
    begin = segment_starts(widths)
    return (begin - lowest[:, 0])[cloud]


def _knn_torch_cluster(x: torch.Tensor, lengths: torch.Tensor, k: int) -> torch.Tensor:
    import torch_cluster

    batch_size, num_points, _ = x.shape
    valid = lengths_to_mask(lengths, num_points)
    points = x[valid]  # (M, D) packed real points
    cloud = torch.repeat_interleave(torch.arange(batch_size, device=x.device), lengths)
    edges = torch_cluster.knn(points, points, k, cloud, cloud, num_workers=torch.get_num_threads())
    query, found = edges[0], edges[1]
    if bool((query[1:] < query[:-1]).any()):  # both CPU and CUDA kernels return rows grouped by query
        order = torch.argsort(query, stable=True)
        query, found = query[order], found[order]
    counts = torch.bincount(query, minlength=points.shape[0])
    slot = torch.arange(query.numel(), device=x.device) - segment_starts(counts)[query]
    starts = segment_starts(lengths)
    packed = torch.full((points.shape[0], k), -1, dtype=torch.long, device=x.device)
    packed[query, slot] = found - starts[cloud[found]]
    idx = torch.full((batch_size, num_points, k), -1, dtype=torch.long, device=x.device)
    idx[valid] = packed
    return idx


def _sort_by_distance(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Sort each row of idx (B, N, k) by distance to its query point; empty slots (-1) last."""
    batch_size, num_points, k = idx.shape
    neighbours = torch.gather(x, 1, idx.clamp(min=0).view(batch_size, -1, 1).expand(-1, -1, x.shape[-1]))
    dist = (neighbours.view(batch_size, num_points, k, -1) - x[:, :, None]).square().sum(-1)
    order = torch.sort(dist.masked_fill(idx < 0, float("inf")), dim=-1, stable=True).indices
    return torch.gather(idx, -1, order)


def self_first(idx: torch.Tensor, self_idx: torch.Tensor | None = None) -> torch.Tensor:
    """Move the query point to the front of its distance-sorted row of idx (..., N, k).

    self_idx (..., N): each row's own index; by default its position 0..N-1.
    Only a point with exact duplicates can lack it there. When it has k or more
    the search may even return others in its place; then the last of them (at
    distance 0 too) gives way.
    """
    if self_idx is None:
        self_idx = torch.arange(idx.shape[-2], device=idx.device).expand(idx.shape[:-1])
    wrong = idx[..., 0] != self_idx
    if not bool(wrong.any()):
        return idx
    rows, own = idx[wrong], self_idx[wrong][:, None]  # (R, k), (R, 1)
    has_self = (rows == own).any(-1, keepdim=True)
    rows = torch.cat([rows[:, :-1], torch.where(has_self, rows[:, -1:], own)], -1)
    order = torch.argsort((rows != own).to(torch.int8), dim=-1, stable=True)
    idx = idx.clone()
    idx[wrong] = torch.gather(rows, -1, order)
    return idx


class KNN(NamedTuple):
    """:func:`knn_points`' result, PyTorch3D's ``_KNN``: dists (B, P1, K), idx (B, P1, K), knn (B, P1, K, D) or None."""

    dists: torch.Tensor
    idx: torch.Tensor
    knn: torch.Tensor | None


def knn_points(
    p1: torch.Tensor,
    p2: torch.Tensor,
    lengths1: torch.Tensor | None = None,
    lengths2: torch.Tensor | None = None,
    norm: int = 2,
    K: int = 1,
    return_nn: bool = False,
) -> KNN:
    """The K nearest points of p2 to each point of p1, with PyTorch3D's ``knn_points`` conventions.

    Args:
        p1: (B, P1, D) queries; any D >= 1.
        p2: (B, P2, D) reference points.
        lengths1: (B,) real points per padded cloud of p1 (None: all).
        lengths2: (B,) real points per padded cloud of p2 (None: all).
        norm: 2 (squared Euclidean distances) or 1 (L1 distances).
        K: neighbours per query, >= 1.
        return_nn: also gather the neighbours' coordinates.

    Returns:
        :class:`KNN` (dists, idx, knn), sorted by distance; dists and idx are 0 where p2's cloud
        has fewer than K points and in p1's padding rows, as in PyTorch3D. dists are
        differentiable in p1 and p2 (the search is not). Unlike :func:`knn`, the query set is not
        the reference set and no point is put first.

    >>> r = knn_points(torch.tensor([[[0.0, 0.0]]]), torch.tensor([[[3.0, 4.0], [1.0, 0.0]]]), K=2)
    >>> r.dists.tolist(), r.idx.tolist()
    ([[[1.0, 25.0]]], [[[1, 0]]])
    """
    for name, t in (("p1", p1), ("p2", p2)):
        if not isinstance(t, torch.Tensor) or not t.is_floating_point() or t.dim() != 3:
            raise TypeError(
                f"{name} must be a floating (B, P, D) tensor, got {type(t).__name__} {getattr(t, 'shape', '')}"
            )
    if p1.shape[0] != p2.shape[0] or p1.shape[2] != p2.shape[2]:
        raise ValueError(f"p1 and p2 must have the same B and D, got {tuple(p1.shape)} and {tuple(p2.shape)}")
    K = _checks.check_int(K, 1, "K")
    _checks.check_choice(norm, (1, 2), "norm")
    lengths1 = full_lengths(p1) if lengths1 is None else _checks.check_lengths(lengths1, p1)
    lengths2 = full_lengths(p2) if lengths2 is None else _checks.check_lengths(lengths2, p2)
    batch_size, rows = p1.shape[:2]
    idx = torch.zeros(batch_size, rows, K, dtype=torch.long, device=p1.device)
    found = torch.zeros(batch_size, rows, K, dtype=torch.bool, device=p1.device)
    for b, (l1, l2) in enumerate(zip(lengths1.tolist(), lengths2.tolist(), strict=True)):
        kk = min(K, l2)
        if l1 and kk:
            idx[b, :l1, :kk] = _nearest_of(p1[b, :l1].detach(), p2[b, :l2].detach(), kk, norm)
            found[b, :l1, :kk] = True
    neighbours = torch.gather(p2, 1, idx.view(batch_size, -1, 1).expand(-1, -1, p2.shape[2])).view(*idx.shape, -1)
    difference = neighbours - p1[:, :, None]
    dists = difference.square().sum(-1) if norm == 2 else difference.abs().sum(-1)
    dists = torch.where(found, dists, 0.0)
    return KNN(dists, idx, neighbours * found[..., None] if return_nn else None)


def _nearest_of(queries: torch.Tensor, points: torch.Tensor, k: int, norm: int) -> torch.Tensor:
    """The k nearest points of a set to each query.

    Indices (Q, k) of the k nearest of points (P, D) to each query (Q, D), by distance: scipy's
    cKDTree on the CPU, chunked exact distances elsewhere.
    """
    if queries.device.type == "cpu":
        from scipy.spatial import cKDTree

        found = cKDTree(points.double().numpy()).query(queries.double().numpy(), k=k, p=norm, workers=-1)[1]
        return torch.from_numpy(found.reshape(len(queries), k)).long()
    chunk = max(1, BRUTE_CHUNK_ELEMENTS // len(points))
    return torch.cat(
        [
            torch.cdist(queries[s : s + chunk], points, p=float(norm)).topk(k, dim=-1, largest=False).indices
            for s in range(0, len(queries), chunk)
        ]
    )
