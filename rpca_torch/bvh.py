"""Exact k nearest neighbours within a known bound, in pure torch on any device.

A bounding-volume hierarchy over the points in Morton order, searched breadth first for many
queries at once. It serves the grid search (rpca_torch/grid.py) for the queries its rings cannot prove cheaply: next
to a crowd, whose cells a ring takes whole, or at a sparse edge, where rings must grow. Each such
query arrives with k candidates, so the k-th of them bounds its k-th distance, and only the leaves
whose boxes lie within that bound can hold its neighbours. The leaves hold LEAF_POINTS consecutive
points of the Morton order however small their box, so the hierarchy follows the density as no
grid of one width can.
"""

from __future__ import annotations

import torch

from .batching import segment_boxes

# Points per leaf of the hierarchy.
LEAF_POINTS = 16
# Candidate distances (queries x candidates) held at once, and (query, node) pairs per level (or one query's).
BVH_CHUNK_ELEMENTS = 1 << 24


class MortonTree:
    """A complete binary hierarchy of boxes over the points (M, D) sorted by (cloud, Morton code)."""

    def __init__(self, points: torch.Tensor, cloud: torch.Tensor) -> None:
        """The hierarchy of points (M, D) of the clouds cloud (M,); a leaf may straddle two clouds (kept apart)."""
        self.points, self.cloud = points, cloud
        dim, device = points.shape[-1], points.device
        order = torch.sort(_morton_codes(points, cloud), stable=True).indices
        if len(cloud) and bool(cloud[0] != cloud[-1]):  # by cloud, then by code
            order = order[torch.sort(cloud[order], stable=True).indices]
        leaves = 1 << max(0, (len(points) - 1) // LEAF_POINTS).bit_length()
        slots = torch.full((leaves * LEAF_POINTS,), -1, dtype=torch.long, device=device)
        slots[: len(points)] = order
        self.slots = slots.view(leaves, LEAF_POINTS)  # each leaf's points, -1 past the last
        # the leaves' points and clouds in leaf order, so that a leaf's candidates are read at once;
        # past the last point, a point at infinity of no cloud
        real = (self.slots >= 0)[..., None]
        self.leaf_points = torch.where(real, points[self.slots.clamp_min(0)], float("inf"))
        self.leaf_cloud = torch.where(real[..., 0], cloud[self.slots.clamp_min(0)], -1)
        lowest = self.leaf_points.amin(1)
        highest = torch.where(real, self.leaf_points, -float("inf")).amax(1)
        # each node's box and the range of clouds it holds (sorted by cloud, a node holds a run of them);
        # leaves first, the root last; an empty box lies nowhere and holds no cloud
        first = torch.where(real[..., 0], self.leaf_cloud, torch.iinfo(torch.long).max).amin(1)
        self.boxes = [(lowest, highest, first, self.leaf_cloud.amax(1))]
        while len(self.boxes[-1][0]) > 1:
            lowest, highest, first, last = self.boxes[-1]
            pairs = (lowest.view(-1, 2, dim).amin(1), highest.view(-1, 2, dim).amax(1))
            self.boxes.append((*pairs, first.view(-1, 2).amin(1), last.view(-1, 2).amax(1)))
        self.boxes.reverse()

    def nearest(self, queries: torch.Tensor, bound: torch.Tensor, k: int) -> torch.Tensor:
        """The k nearest (Q, k) of the points queries (Q,) (indices into points), self first.

        Only the points of a query's cloud no farther than its bound (Q,) are searched: they must be
        at least k.
        """
        found = torch.empty((len(queries), k), dtype=torch.long, device=queries.device)
        reach = (bound * (1 + 1e-5)).square()  # above the rounding of the distances
        owner = torch.arange(len(queries), device=queries.device)
        self._descend(queries, reach, owner, torch.zeros_like(owner), 1, (0, len(queries)), found)
        return found

    def _descend(
        self,
        queries: torch.Tensor,
        reach: torch.Tensor,
        owner: torch.Tensor,
        node: torch.Tensor,
        depth: int,
        span: tuple[int, int],
        found: torch.Tensor,
    ) -> None:
        """Fills found[span] (S, k) for the queries[span], from their (query, node) pairs (P,) at depth - 1.

        The pairs (owner indexes queries, ascending) descend level by level, kept where the node holds
        points of the query's cloud and its box lies within the query's squared reach (Q,). Where they
        would outgrow BVH_CHUNK_ELEMENTS, the span's queries are halved and go on apart.
        """
        rows = slice(*span)
        points, clouds = self.points[queries[rows]], self.cloud[queries[rows]]
        for level in range(depth, len(self.boxes)):
            if 2 * len(owner) > BVH_CHUNK_ELEMENTS and span[1] - span[0] > 1:
                middle = (span[0] + span[1]) // 2
                cut = int(torch.searchsorted(owner, middle))
                self._descend(queries, reach, owner[:cut], node[:cut], level, (span[0], middle), found)
                self._descend(queries, reach, owner[cut:], node[cut:], level, (middle, span[1]), found)
                return
            lowest, highest, first, last = self.boxes[level]
            owner, node = owner.repeat_interleave(2), torch.stack([2 * node, 2 * node + 1], 1).view(-1)
            point, cloud = points[owner - span[0]], clouds[owner - span[0]]
            gap = point - torch.clamp(point, lowest[node], highest[node])  # to the box's nearest point (inf: empty)
            keep = (torch.linalg.vecdot(gap, gap) <= reach[owner]) & (first[node] <= cloud) & (cloud <= last[node])
            owner, node = owner[keep], node[keep]
        found[rows] = self._nearest_in_leaves(queries[rows], owner - span[0], node, found.shape[1])

    def _nearest_in_leaves(
        self, queries: torch.Tensor, owner: torch.Tensor, leaf: torch.Tensor, k: int
    ) -> torch.Tensor:
        """The k nearest (Q, k) of queries (Q,) among the points of the leaves (P,) of their pairs.

        The pairs' owners (P,) index queries, grouped; queries go by chunks of similar leaf counts.
        """
        device = queries.device
        counts = torch.bincount(owner, minlength=len(queries))
        starts = torch.cumsum(counts, 0) - counts
        by_count = torch.argsort(counts)
        found = torch.empty((len(queries), k), dtype=torch.long, device=device)
        begin = 0
        while begin < len(queries):
            # ascending leaf counts: the chunk's widest row is its last, at most 5/4 of its first
            widths = counts[by_count[begin:]].clamp_min(1) * LEAF_POINTS
            sizes = torch.arange(1, len(widths) + 1, device=device) * widths
            fits = (sizes <= BVH_CHUNK_ELEMENTS) & (widths <= widths[0] * 5 // 4)
            stop = begin + max(1, int(fits.sum()))
            rows = by_count[begin:stop]
            most = max(1, int(counts[rows].max()))
            column = torch.arange(most, device=device)
            mine = column < counts[rows, None]  # (R, L) which of a row's leaf slots are real
            leaves = torch.where(mine, leaf[(starts[rows, None] + column).clamp(max=max(len(leaf) - 1, 0))], -1)
            found[rows] = self._top_k(queries[rows], leaves, k)
            begin = stop
        return found

    def _top_k(self, queries: torch.Tensor, leaves: torch.Tensor, k: int) -> torch.Tensor:
        """The k nearest (R, k) of queries (R,) among the points of their leaves (R, L), -1 none."""
        rows = len(queries)
        slots = torch.where(leaves[..., None] >= 0, self.slots[leaves.clamp_min(0)], -1).view(rows, -1)  # (R, W)
        candidates = self.leaf_points[leaves.clamp_min(0)].view(rows, -1, self.points.shape[-1])
        cloud = self.leaf_cloud[leaves.clamp_min(0)].view(rows, -1)
        # one fused kernel, 4x faster than differencing, squaring and summing (R, W, D) tensors; direct differences
        dist = torch.cdist(self.points[queries, None], candidates, compute_mode="donot_use_mm_for_euclid_dist")[:, 0]
        dist = torch.where((slots >= 0) & (cloud == self.cloud[queries, None]), dist, float("inf"))
        dist = torch.where(slots == queries[:, None], -1.0, dist)  # self first, even among duplicates
        take = min(k, dist.shape[1])
        dist, pick = torch.topk(dist, take, dim=1, largest=False, sorted=True)
        idx = torch.where(torch.isinf(dist), -1, torch.gather(slots, 1, pick))
        return torch.nn.functional.pad(idx, (0, k - take), value=-1)


def _morton_codes(points: torch.Tensor, cloud: torch.Tensor) -> torch.Tensor:
    """(M,) int64 Morton codes of points (M, D) of the clouds cloud (M,).

    Each cloud's box is quantised to 63 // D bits per axis, at most 21.
    """
    dim = points.shape[-1]
    bits = min(21, 63 // dim)
    batch_size = int(cloud.max()) + 1 if len(cloud) else 0
    lowest, highest = segment_boxes(points, cloud, batch_size)
    extent = (highest - lowest).amax(-1, keepdim=True).clamp_min(torch.finfo(points.dtype).tiny)
    cells = ((points - lowest[cloud]) / extent[cloud] * (1 << bits)).long().clamp(0, (1 << bits) - 1)
    # bit i of axis a goes to bit i * D + (D - 1 - a), a byte at a time: spread[v] puts bit j of v at j * D
    byte = torch.arange(256, device=points.device)
    spread = sum(((byte >> j) & 1) << (j * dim) for j in range(8))
    code = torch.zeros(len(points), dtype=torch.long, device=points.device)
    for axis in range(dim):
        for low in range(0, bits, 8):
            code |= spread[(cells[:, axis] >> low) & 255] << (low * dim + dim - 1 - axis)
    return code
