"""Exact k nearest neighbours in pure torch on any device: a grid of cells, and a hierarchy where it fails.

Points are sorted by (cloud, cell); each query looks first at the 3^D cells around its own, cell by
cell (the points of a cell share their candidates). A point outside that block is farther from the
query than one cell width plus the query's distance to the faces of its own cell (a side of the
block with no cells beyond it does not count), so the k found are exact once the k-th is nearer
than that. A query whose k-th is not gets that k-th distance as a
bound on its true one and is searched within it by the Morton-order hierarchy of rpca_torch/bvh.py,
whose leaves follow the density (a wider ring would take every point of its block, crowds
included); a query with fewer than k in its block (a sparse edge) gets a wider ring first, and one
whose block would outgrow its cloud's occupied cells is searched against the whole cloud by brute
force. The cell width comes from the data: sized so that an occupied cell holds about
CELL_POINTS_PER_NEIGHBOUR * k points of a surface (the occupancy of a first grid rescales it). Where
the density varies steeply (the crowd near a scanner), the points of a cell holding more than
CROWD_FACTOR times that are searched on a finer grid, one per factor of 2 in width, which holds only
the points that can be their neighbours (those within the reach of the crowd's own points), so no
query pays for its crowded cell's every point and no finer grid sorts the whole cloud. Memory is
bounded by GRID_CHUNK_ELEMENTS candidate distances at once (or one query's row). In a batch the
cells are per cloud, so clouds never mix.
"""

from __future__ import annotations

import functools
import math

import torch

from .batching import lengths_to_mask, segment_boxes, segment_starts
from .bvh import MortonTree

# Points an occupied cell should hold, per neighbour sought: with k / 2 per cell, the k-th neighbour
# of a point on a surface lies within about one cell width, inside the first block.
CELL_POINTS_PER_NEIGHBOUR = 0.5
# Candidate distances (queries x candidates) held at once.
GRID_CHUNK_ELEMENTS = 1 << 24
# Cell coordinates (rows x runs x D) of the blocks looked up at once.
BLOCK_LOOKUP_ELEMENTS = 1 << 21
# A first-ring chunk of fewer distances takes cells of any sizes, padded.
SMALL_CHUNK_ELEMENTS = 1 << 18
# The share of a grid's points that its first ring must leave unproven for the hierarchy to search them.
TREE_SHARE = 1 / 128
# A first grid's occupancy rescales the width by (wanted / occupancy)^(1 / SURFACE_DIM): the
# points of a scan lie on a surface, so a cell's count grows with the square of its width.
SURFACE_DIM = 2
# A cell holding more than this many times its wanted points sends them to a finer grid.
CROWD_FACTOR = 8.0
# A finer grid's width stays above this many float steps of its largest coordinate.
RESOLVED_ULPS = 64.0


def knn_grid(x: torch.Tensor, lengths: torch.Tensor, k: int) -> torch.Tensor:
    """The k nearest neighbours of every real point of a padded batch, self first.

    Args:
        x: (B, N, D) padded clouds, each in a frame where its coordinates are O(1).
        lengths: (B,) real points of each cloud.
        k: neighbours per point, at most the largest cloud's size.

    Returns:
        (B, N, k) int64 indices within each cloud, sorted by distance, -1 where a cloud has fewer
        than k points and in padding rows.
    """
    batch_size, num_points, dim = x.shape
    valid = lengths_to_mask(lengths, num_points)
    padded = not bool(valid.all())
    points = x[valid] if padded else x.reshape(-1, dim)  # no copy without padding
    cloud = torch.repeat_interleave(torch.arange(batch_size, device=x.device), lengths)
    grid = _Grid(points, cloud, lengths, k)  # before the table: the sorts' transients and the table never meet
    found = torch.full((len(points), k), -1, dtype=torch.long, device=x.device)
    _search_or_refine(grid, torch.arange(len(points), device=x.device), found)
    if batch_size > 1:  # indices within each cloud
        found = torch.where(found >= 0, found - segment_starts(lengths)[cloud][:, None], -1)
    if not padded:  # the table is already laid out
        return found.view(batch_size, num_points, k)
    idx = torch.full((batch_size, num_points, k), -1, dtype=torch.long, device=x.device)
    idx[valid] = found
    return idx


def _search_or_refine(grid: _Grid, todo: torch.Tensor, out: torch.Tensor) -> None:
    """Writes the k nearest of the queries todo (Q,), as indices into grid.points, into their rows of out (M, k).

    The queries in crowded cells go to finer grids, each holding only the points near them (see
    :meth:`_Grid.region`), refined again where still crowded (a density without bound, as at a
    scanner's position); the rest are searched here.
    """
    refined = torch.zeros(len(grid.points), dtype=torch.bool, device=todo.device)
    for width, members, reach in grid.finer_levels(todo):
        region = grid.region(members, reach)
        local = torch.full((len(grid.points),), -1, dtype=torch.long, device=todo.device)
        local[region] = torch.arange(len(region), device=todo.device)
        lengths = torch.bincount(grid.cloud[region], minlength=len(grid.lengths))
        near = torch.full((len(region), grid.k), -1, dtype=torch.long, device=todo.device)
        _search_or_refine(_Grid(grid.points[region], grid.cloud[region], lengths, grid.k, width), local[members], near)
        near = near[local[members]]
        out[members] = torch.where(near >= 0, region[near.clamp_min(0)], -1)
        refined[members] = True
    _search_until_proven(grid, todo[~refined[todo]], out)


def _search_until_proven(grid: _Grid, todo: torch.Tensor, out: torch.Tensor) -> None:
    """Writes the k nearest of the queries todo (Q,) into their rows of out (M, k), ring by ring until proven.

    The first ring goes cell by cell (:meth:`_Grid.first_ring`) over the cells holding a query. The
    k-th distance a ring finds bounds the true one, so a query it does not prove is searched within
    that bound: by the hierarchy of rpca_torch/bvh.py, whose leaves follow the density, where the
    first ring leaves many such queries (TREE_SHARE of the grid's points or more: building it costs
    about what that many wider rings do); else by the ring that reaches the bound, query by query,
    which takes every point of its block, crowds included. A query with fewer than k found (a sparse
    edge) gets its ring doubled. Each search writes its rows into out; a row it does not prove holds
    that guess until a later search overwrites it.
    """
    cloud = grid.cloud
    rings = torch.ones(len(grid.points), dtype=torch.long, device=todo.device)
    first = True
    while len(todo):
        wide = grid.block_cells(rings[todo]) > grid.occupied[cloud[todo]]
        if bool(wide.any()):  # a block larger than the cloud's occupied cells: the whole cloud
            out[todo[wide]] = grid.brute(todo[wide])
            todo = todo[~wide]
        if not len(todo):
            break
        kth = grid.first_ring(todo, out)[todo] if first else grid.search(todo, rings[todo], out)
        ring, width = rings[todo], grid.width[cloud[todo]]
        margin, boundary = grid.faces(todo, ring)
        # exact: the k-th lies nearer than the block's boundary (less a relative 1e-5 for the rounding
        # of the cell assignment; a side with no cells beyond it is no boundary), or the block held the
        # whole cloud (one of at most k points)
        small = (grid.lengths[cloud[todo]] <= grid.k).nonzero()[:, 0]
        whole = torch.zeros(len(todo), dtype=torch.bool, device=todo.device)
        whole[small] = (out[todo[small]] >= 0).sum(1) == grid.lengths[cloud[todo[small]]]
        proven = (kth <= boundary * (1 - 1e-5)) & torch.isfinite(kth) | whole
        bounded = ~proven & torch.isfinite(kth)
        if first and int(bounded.sum()) >= TREE_SHARE * len(grid.points):
            rows = todo[bounded]
            out[rows] = MortonTree(grid.points, grid.cloud).nearest(rows, kth[bounded], grid.k)
            proven = proven | bounded
        wanted = torch.ceil((kth - margin) / width).clamp(0, 1 << 20).long()
        wanted = torch.where(torch.isinf(kth), 2 * ring, wanted)
        rings[todo] = torch.maximum(ring + 1, wanted)
        todo, first = todo[~proven], False


class _Grid:
    """The real points (M, D) of a batch sorted by (cloud, cell), and the cell lookups of a search."""

    def __init__(
        self,
        points: torch.Tensor,
        cloud: torch.Tensor,
        lengths: torch.Tensor,
        k: int,
        width: torch.Tensor | None = None,
    ) -> None:
        """Cells sized from the data, or of the given width (B,) per cloud."""
        self.points, self.cloud, self.lengths, self.k = points, cloud, lengths, k
        self.dim = points.shape[-1]
        self.lowest, highest = segment_boxes(points, cloud, len(lengths))
        extent = (highest - self.lowest).clamp_min(0).amax(-1)  # (B,)
        # a first width from the cloud's box, then rescaled twice by the occupancy it gives (by as much
        # as the occupancy asks: far outliers make the box, and the first width, many times too large)
        count = lengths.to(points.dtype).clamp_min(1)
        self.cell_points = cell_points = max(1.0, CELL_POINTS_PER_NEIGHBOUR * k)
        if width is not None:
            self.width = width
            self._sort()
            return
        self.width = (extent / (count / cell_points) ** (1 / self.dim)).clamp_min(torch.finfo(points.dtype).tiny)
        self.width = torch.where(extent > 0, self.width, 1.0)
        for _ in range(2):
            self._sort()
            occupancy = count / self.occupied.to(points.dtype)
            self.width = self.width * (cell_points / occupancy).clamp(1e-4, 20.0) ** (1 / SURFACE_DIM)
            self.width = torch.where(extent > 0, self.width, 1.0)
        self._sort()

    def _sort(self) -> None:
        """Cell coordinates of every point, the points' order by (cloud, cell) and each cell's run."""
        cells = torch.floor((self.points - self.lowest[self.cloud]) / self.width[self.cloud, None]).long()
        # the axes by ascending span, so that runs (ring_runs) go along the longest: a flat cloud's ring-1 block
        # is 3 runs of 3 cells, not 9 of one
        self.axes = torch.argsort(cells.amax(0), stable=True)
        cells = cells[:, self.axes]  # in the order of self.axes, as every cell below (see cells_of)
        self.cell_max = cells.amax(0)  # (D,) every cloud's cells lie in [0, cell_max]
        keys, self.order = torch.sort(self._key(self.cloud, cells), stable=True)
        self.unique, self.counts = torch.unique_consecutive(keys, return_counts=True)
        self.starts = segment_starts(self.counts)
        self.occupied = torch.bincount(self.cloud[self.order[self.starts]], minlength=len(self.width))
        self.cell_of = torch.empty_like(self.order)  # each point's occupied cell, in 0 .. U - 1
        self.cell_of[self.order] = torch.repeat_interleave(
            torch.arange(len(self.counts), device=self.order.device), self.counts
        )

    def cells_of(self, rows: torch.Tensor) -> torch.Tensor:
        """The cells (R, D) of the points rows (R,), axes in the order of self.axes (the sort's own arithmetic).

        Computed when asked, not kept: (M, D) int64 would outweigh the rest of the grid.
        """
        return torch.stack([cell for cell, _ in self._along(rows)], -1)

    def _key(self, cloud: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """One int64 per (cloud, cell) for cells (..., D) in [0, cell_max]; -1 for a cell outside."""
        inside = ((cells >= 0) & (cells <= self.cell_max)).all(-1)
        cells = torch.minimum(cells.clamp_min(0), self.cell_max)
        key = cloud
        for axis in range(self.dim):
            key = key * (self.cell_max[axis] + 1) + cells[..., axis]
        return torch.where(inside, key, -1)

    @functools.cached_property
    def sorted_points(self) -> torch.Tensor:
        """The points (M + 1, D) in their sorted order, then one at infinity for padding slots.

        A cell's block reads them in a few runs of neighbouring memory.
        """
        far = torch.full((1, self.dim), float("inf"), dtype=self.points.dtype, device=self.points.device)
        return torch.cat([self.points[self.order], far])

    @functools.cached_property
    def sorted_index(self) -> torch.Tensor:
        """The point (M + 1,) at each sorted position, then -1 for the padding slots."""
        return torch.cat([self.order, self.order.new_full((1,), -1)])

    @functools.cached_property
    def boxes(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The lowest and highest corners (U, D) of the box of each occupied cell's points."""
        return segment_boxes(self.points, self.cell_of, len(self.counts))

    def points_of(self, cells: torch.Tensor) -> torch.Tensor:
        """The points (indices into points) of the occupied cells a mask (U,) selects."""
        return self.order[torch.repeat_interleave(cells, self.counts)]

    def finer_levels(self, todo: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Finer grids for the queries todo (Q,) in crowded cells.

        A cell is crowded when it holds more than CROWD_FACTOR times the points it was sized for;
        one of c points gets its width times (cell_points / c)^(1 / D), rounded down to a power of 2,
        1 / 2^j: a volume's rate, which never leaves a finer cell emptier than wanted on a surface. j
        is capped so that the finer grid's (cloud, cell) keys fit in an int64 and its width still
        resolves the coordinates; a cell whose points all lie at one place (duplicates) is not
        refined, as no grid would split it.

        Returns:
            one (widths (B,) / 2^j, queries (P,), reach (P,)) per j, where reach bounds each query's
            k-th distance: the farthest corner of the box of its cell's points (a crowded cell holds
            more than k points).
        """
        lowest, highest = self.boxes
        crowded = (self.counts > CROWD_FACTOR * self.cell_points) & (lowest < highest).any(-1)
        if not bool(crowded.any()):
            return []
        cells_span = float(len(self.width)) * float(torch.prod(self.cell_max.double() + 1))
        most = int((60 - math.log2(max(cells_span, 1.0))) // self.dim)
        scale = float(self.points.abs().amax())
        resolution = float(self.width.amin() / (RESOLVED_ULPS * torch.finfo(self.points.dtype).eps * scale))
        most = min(most, int(math.log2(max(resolution, 1.0))))
        if most < 1:
            return []
        halvings = torch.ceil(torch.log2(self.counts / self.cell_points) / self.dim).clamp(1, most).long()
        asked = torch.zeros(len(self.points), dtype=torch.bool, device=todo.device)
        asked[todo] = True
        levels = []
        for j in halvings[crowded].unique().tolist():
            members = self.points_of(crowded & (halvings == j))
            members = members[asked[members]]
            cell, point = self.cell_of[members], self.points[members]
            corner = torch.maximum(point - lowest[cell], highest[cell] - point)
            levels.append((self.width / 2**j, members, corner.norm(dim=-1)))
        return [level for level in levels if len(level[1])]

    def region(self, rows: torch.Tensor, reach: torch.Tensor) -> torch.Tensor:
        """The points (S,) that can be among the k nearest of rows (R,), ascending.

        Each row's k-th distance is at most its reach (R,): the region is the box of the rows of each
        cloud widened by their largest reach (times 1 + 1e-5, above its rounding; the comparisons of
        differences below round monotonically, so no neighbour falls outside).
        """
        cloud, batch_size = self.cloud[rows], len(self.lengths)
        zeros = torch.zeros(batch_size, dtype=self.points.dtype, device=rows.device)
        reach = zeros.scatter_reduce(0, cloud, reach * (1 + 1e-5), "amax")[self.cloud, None]
        lowest, highest = segment_boxes(self.points[rows], cloud, batch_size)
        inside = ((self.points - lowest[self.cloud]) >= -reach) & ((highest[self.cloud] - self.points) >= -reach)
        return inside.all(-1).nonzero()[:, 0]

    def _along(self, rows: torch.Tensor):
        """Axis by axis (slots of self.axes): each row's cell (R,) and its place in it (R,), in cell widths.

        The sort's own arithmetic, one axis at a time: no (R, D) temporaries.
        """
        cloud = self.cloud[rows]
        for axis in self.axes.tolist():
            scaled = (self.points[rows, axis] - self.lowest[cloud, axis]) / self.width[cloud]
            cell = torch.floor(scaled)
            yield cell.long(), scaled - cell

    def faces(self, rows: torch.Tensor, rings: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each row's (R,) distance to the nearest face of its cell, and to the boundary of its block of ring r (R,).

        The boundary is r * width + that margin, but where the block reaches the grid's first or last
        cell along an axis, no point lies beyond that side (inf where the block reaches every side).
        """
        margin = torch.full((len(rows),), float("inf"), dtype=self.points.dtype, device=rows.device)
        boundary = torch.full_like(margin, float("inf"))
        for slot, (cell, inside) in enumerate(self._along(rows)):
            margin = torch.minimum(margin, torch.minimum(inside, 1 - inside).clamp_min(0))
            inside = inside.clamp(0, 1)
            below = torch.where(cell - rings > 0, rings + inside, float("inf"))
            above = torch.where(cell + rings < self.cell_max[slot], rings + 1 - inside, float("inf"))
            boundary = torch.minimum(boundary, torch.minimum(below, above))
        width = self.width[self.cloud[rows]]
        return margin * width, boundary * width

    def block_cells(self, rings: torch.Tensor) -> torch.Tensor:
        """Cells (R,) of the block of each ring r (R,) that can be occupied.

        (2r + 1)^D, but fewer along an axis that the grid spans in fewer cells.
        """
        return torch.prod(2 * torch.minimum(rings[:, None], self.cell_max) + 1, dim=1)

    def ring_runs(self, ring: int) -> torch.Tensor:
        """The leading-axis offsets (C, D - 1) of the runs of a ring's block, row-major (the centre run in the middle).

        A run is the block's cells along the last axis at given offsets along the others: their keys,
        and so their points, are consecutive in the sorted order. Each axis goes only as far as the grid
        spans: a flat cloud's block is one cell thick.
        """
        reach = torch.clamp(self.cell_max[:-1], max=ring).tolist()
        steps = [torch.arange(-r, r + 1, device=self.cell_max.device) for r in reach]
        return torch.cartesian_prod(*steps).view(-1, self.dim - 1) if steps else self.cell_max.new_zeros((1, 0))

    def first_ring(self, queries: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """:meth:`search` in the block of ring 1 of the queries (Q,), written into their rows of out (M, k).

        The points of a cell share their candidates, so each cell's are looked up and gathered once,
        and cells of alike numbers of points and of candidates go together (each within 5/4 of the
        chunk's least), so that little of a chunk is padding, but for chunks of fewer than
        SMALL_CHUNK_ELEMENTS distances. A cell whose points times candidates exceed
        GRID_CHUNK_ELEMENTS goes point by point through :meth:`_nearest_in_blocks` instead, which
        chunks by rows. The other rows of out are left as they are.

        Returns:
            the k-th distances (M,) in the points' order, inf but at the queries.
        """
        device = queries.device
        wanted = torch.zeros(len(self.points), dtype=torch.bool, device=device)
        wanted[queries] = True
        asked = torch.zeros(len(self.counts), dtype=torch.bool, device=device)
        asked[self.cell_of[queries]] = True
        cells = asked.nonzero()[:, 0]
        first = self.order[self.starts[cells]]  # a point of each cell
        counts, starts = self._block(self.cloud[first], self.cells_of(first), 1)  # (V, C)
        totals, own = counts.sum(1), self.counts[cells]
        kth = torch.full((len(self.points),), float("inf"), dtype=self.points.dtype, device=device)
        oversized = own * totals > GRID_CHUNK_ELEMENTS
        if bool(oversized.any()):
            asked[cells[~oversized]] = False
            rows = self.points_of(asked)
            rows = rows[wanted[rows]]
            out[rows], kth[rows] = self._nearest_in_blocks(rows, 1)
        # by bucket of own points (factors of 2^(1/4)), then by candidates
        chosen = (~oversized).nonzero()[:, 0]
        chosen = chosen[torch.sort(totals[chosen], stable=True).indices]
        bucket, by_bucket = torch.sort(torch.ceil(4 * torch.log2(own[chosen].to(torch.float32))).long(), stable=True)
        chosen = chosen[by_bucket]
        widths = totals[chosen].clamp_min(1)
        begin = 0
        while begin < len(chosen):
            bucket_end = int(torch.searchsorted(bucket, bucket[begin], right=True))
            limit = int(widths[begin]) * 5 // 4  # candidates ascend within a bucket
            end = begin + int(torch.searchsorted(widths[begin:bucket_end], limit, right=True))
            most = int(own[chosen[begin:end]].max()) * int(widths[end - 1])
            stop = min(end, begin + max(1, GRID_CHUNK_ELEMENTS // most))
            # a small chunk takes the next cells whatever their sizes: padding costs less than a chunk's steps
            window = slice(begin, begin + 4096)
            padded = torch.cummax(own[chosen[window]], 0).values * torch.cummax(widths[window], 0).values
            padded = padded * torch.arange(1, len(padded) + 1, device=device)
            stop = max(stop, begin + int((padded <= min(SMALL_CHUNK_ELEMENTS, GRID_CHUNK_ELEMENTS)).sum()))
            self._first_ring_chunk(cells, chosen[begin:stop], counts, starts, wanted, out, kth)
            begin = stop
        return kth

    def _first_ring_chunk(
        self,
        cells: torch.Tensor,
        chunk: torch.Tensor,
        counts: torch.Tensor,
        starts: torch.Tensor,
        wanted: torch.Tensor,
        out: torch.Tensor,
        kth: torch.Tensor,
    ) -> None:
        """Fills out (M, k) and kth (M,) for the points of the cells cells[chunk] (U,) that wanted (M,) marks.

        Their blocks' counts and starts are counts[chunk] and starts[chunk] (U, C).
        """
        block_counts = counts[chunk]
        positions, slots = self._cell_rows(cells[chunk], block_counts, starts[chunk])
        # direct differences (not |a|^2 + |b|^2 - 2ab), exact as the brute-force search is
        dist = torch.cdist(
            self.sorted_points[positions], self.sorted_points[slots], compute_mode="donot_use_mm_for_euclid_dist"
        )
        # self first, even among duplicates: each cell's own points follow the runs before its block's centre
        # run and, within it, the points before its own cell
        columns = torch.arange(positions.shape[1], device=positions.device)
        centre = block_counts.shape[1] // 2
        before = block_counts[:, :centre].sum(1) + self.starts[cells[chunk]] - starts[chunk][:, centre]
        own = before[:, None] + columns
        rows = torch.arange(len(chunk), device=positions.device)[:, None].expand_as(own)
        dist[rows, columns.expand_as(own), own.clamp(max=dist.shape[-1] - 1)] = -1.0
        found, last = self._nearest(dist, slots[:, None].expand(-1, positions.shape[1], -1))
        queries = self.order[positions]
        real = (columns < self.counts[cells[chunk], None]) & wanted[queries]  # (U, Q)
        out[queries[real]], kth[queries[real]] = found[real], last[real]

    def _block(self, cloud: torch.Tensor, cells: torch.Tensor, ring: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The block of a ring around the rows' (cloud (R,), cell (R, D)), as its runs (:meth:`ring_runs`).

        Rows go BLOCK_LOOKUP_ELEMENTS run coordinates at a time: the first ring looks up every
        occupied cell's block, whose (R, C, D) coordinates would outgrow the neighbour table.

        Returns:
            each run's point count (R, C), 0 where no point is, and first sorted position (R, C), which
            an empty run's readers never use (it may be M, past the last point).
        """
        runs = self.ring_runs(ring)  # (C, D - 1)
        counts = cells.new_empty((len(cells), len(runs)))
        first = torch.empty_like(counts)
        bounds = torch.cat([self.starts, self.starts.new_full((1,), len(self.order))])  # each cell's, then the end
        step = max(1, BLOCK_LOOKUP_ELEMENTS // (len(runs) * self.dim))
        for begin in range(0, len(cells), step):
            rows = slice(begin, begin + step)
            low, high = self._run_keys(cloud[rows], cells[rows], runs, ring)
            first[rows] = bounds[torch.searchsorted(self.unique, low)]
            counts[rows] = torch.where(
                low >= 0, bounds[torch.searchsorted(self.unique, high, right=True)] - first[rows], 0
            )
        return counts, first

    def _run_keys(
        self, cloud: torch.Tensor, cells: torch.Tensor, runs: torch.Tensor, ring: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The keys (R, C) of the first and last cells of each run (C, D - 1) of the rows' blocks; -1 outside."""
        last = self.dim - 1
        lead = cells[:, None, :last] + runs  # (R, C, D - 1)
        along = cells[:, None, last:].expand(-1, lead.shape[1], 1)
        reach = min(ring, int(self.cell_max[last]))
        low = self._key(cloud[:, None], torch.cat([lead, (along - reach).clamp_min(0)], -1))
        high = self._key(cloud[:, None], torch.cat([lead, (along + reach).clamp(max=self.cell_max[last])], -1))
        return low, high

    def _cell_rows(self, cells: torch.Tensor, counts: torch.Tensor, starts: torch.Tensor):
        """The sorted positions of occupied cells' points and candidates, from their blocks' counts and starts (U, C).

        Returns:
            the cells' own points (U, Q), padded by repeating the last, and the candidates (U, W)
            (:meth:`_slots`).
        """
        own = self.starts[cells, None] + torch.arange(int(self.counts[cells].max()), device=cells.device)
        own = torch.minimum(own, (self.starts[cells] + self.counts[cells] - 1)[:, None])
        return own, self._slots(counts, starts)

    def _slots(self, counts: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """The sorted positions (R, W) of the points of the cells given by counts and starts (R, C), row by row.

        A row with fewer points is padded with position M, the point at infinity of :attr:`sorted_points`.
        """
        width = max(int(counts.sum(1).max()), 1)
        ends = torch.cumsum(counts, 1)  # (R, C)
        slot = torch.arange(width, device=counts.device).expand(len(counts), -1).contiguous()
        cell = torch.searchsorted(ends, slot, right=True)  # the cell each slot reads
        inside = cell < counts.shape[1]
        cell = cell.clamp(max=counts.shape[1] - 1)
        position = torch.gather(starts, 1, cell) + slot - torch.gather(ends - counts, 1, cell)
        return torch.where(inside, position, len(self.order))

    def search(self, queries: torch.Tensor, rings: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """The k nearest among the cells within each query's ring r (Q,), written into the queries' rows of out (M, k).

        Returns:
            the k-th distance (Q,), inf where fewer than k were found (their rows padded with -1).
        """
        kth = torch.empty(len(queries), dtype=self.points.dtype, device=queries.device)
        for ring in rings.unique().tolist():
            rows = (rings == ring).nonzero()[:, 0]
            out[queries[rows]], kth[rows] = self._nearest_in_blocks(queries[rows], ring)
        return kth

    def _nearest_in_blocks(self, queries: torch.Tensor, ring: int) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`search` for queries (Q,) sharing one ring.

        Queries go by chunks of similar candidate counts, at most GRID_CHUNK_ELEMENTS distances.
        """
        counts, starts = self._block(self.cloud[queries], self.cells_of(queries), ring)  # (Q, C)
        by_count = torch.argsort(counts.sum(1))
        totals = counts.sum(1)[by_count].clamp_min(1)
        idx = torch.empty((len(queries), self.k), dtype=torch.long, device=queries.device)
        kth = torch.empty(len(queries), dtype=self.points.dtype, device=queries.device)
        begin = 0
        while begin < len(queries):
            # the rows are in ascending candidate count: the chunk's widest is its last
            sizes = torch.arange(1, len(queries) - begin + 1, device=queries.device) * totals[begin:]
            stop = begin + max(1, int((sizes <= GRID_CHUNK_ELEMENTS).sum()))
            rows = by_count[begin:stop]
            idx[rows], kth[rows] = self._top_k(queries[rows], counts[rows], starts[rows])
            begin = stop
        return idx, kth

    def _nearest(self, dist: torch.Tensor, slots: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The k smallest of distances dist (..., W) to the points at sorted positions slots (..., W), self marked -1.

        Returns:
            their points (..., k) (indices into points), sorted, -1 where fewer are real (padding
            slots, at inf), and the k-th distance (...,), inf where fewer.
        """
        take = min(self.k, dist.shape[-1])
        dist, pick = torch.topk(dist, take, dim=-1, largest=False, sorted=True)
        idx = self.sorted_index[torch.gather(slots, -1, pick)]
        kth = dist[..., -1].clamp_min(0) if take == self.k else torch.full_like(dist[..., 0], float("inf"))
        return torch.nn.functional.pad(idx, (0, self.k - take), value=-1), kth

    def _top_k(
        self, queries: torch.Tensor, counts: torch.Tensor, starts: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The k nearest of the candidates in the cells given by counts and starts (Q, C)."""
        slots = self._slots(counts, starts)
        # inf at padding slots; fused as in the first ring (4x faster than differencing, squaring and summing)
        dist = torch.cdist(
            self.points[queries, None], self.sorted_points[slots], compute_mode="donot_use_mm_for_euclid_dist"
        )[:, 0]
        dist = torch.where(
            self.sorted_index[slots] == queries[:, None], -1.0, dist
        )  # self first, even among duplicates
        return self._nearest(dist, slots)

    def brute(self, queries: torch.Tensor) -> torch.Tensor:
        """The k nearest of each query (Q,) among all the points of its cloud: (Q, k)."""
        out = torch.full((len(queries), self.k), -1, dtype=torch.long, device=queries.device)
        for b in self.cloud[queries].unique().tolist():
            mine = self.cloud[queries] == b
            members = (self.cloud == b).nonzero()[:, 0]
            step = max(1, GRID_CHUNK_ELEMENTS // max(1, len(members)))
            rows = queries[mine]
            for begin in range(0, len(rows), step):
                chunk = rows[begin : begin + step]
                dist = torch.cdist(
                    self.points[chunk], self.points[members], compute_mode="donot_use_mm_for_euclid_dist"
                )
                dist = torch.where(members[None] == chunk[:, None], -1.0, dist)
                take = min(self.k, len(members))
                pick = torch.topk(dist, take, dim=1, largest=False, sorted=True).indices
                part = members[pick]
                if take < self.k:
                    part = torch.nn.functional.pad(part, (0, self.k - take), value=-1)
                out[mine.nonzero()[:, 0][begin : begin + step]] = part
        return out
