"""The grid search (knn backend "grid") against cKDTree: the same neighbours, up to the order of
exact distance ties, on real and on hostile clouds, through every path (first ring, wider rings,
the brute-force fallback) and any chunking."""

import numpy as np
import pytest
import torch
from helpers import data_path, noisy_unit_sphere
from scipy.spatial import cKDTree

import rpca_torch.grid as grid
from rpca_torch import knn
from rpca_torch.data import scenes


def assert_same_as_kdtree(x: torch.Tensor, k: int, device: torch.device) -> None:
    idx = knn(x.to(device), k, backend="grid").cpu()
    kk = min(k, len(x))
    reference = cKDTree(x.double().numpy()).query(x.double().numpy(), kk)[0].reshape(len(x), kk)
    assert torch.equal(idx[:, 0], torch.arange(len(x)))  # the point itself first
    assert (idx[:, kk:] == -1).all() and (idx[:, :kk] >= 0).all()
    found = (x[idx[:, :kk]].double() - x[:, None].double()).norm(dim=-1).numpy()
    scale = float(x.abs().max())
    np.testing.assert_allclose(np.sort(found, 1), np.sort(reference, 1), rtol=0, atol=1e-6 * scale)


def ground_scan(n: int) -> torch.Tensor:
    """(n, 3) a sensor's ground scan (rpca_torch.data.scenes): density falling steeply with the range."""
    return torch.from_numpy(scenes.ground_scan(n, seed=n)).float()


def test_the_ground_scan_crowds_at_the_sensor_or_from_its_minimum_range():
    ranges = np.linalg.norm(scenes.ground_scan(30_000)[:, :2], axis=1)
    assert 0.3 < np.mean(ranges < 0.5) < 0.37  # a third within 1 % of the 50 m range
    ranges = np.linalg.norm(scenes.ground_scan(30_000, min_range=0.5)[:, :2], axis=1)
    assert ranges.min() >= 0.5 and 0.3 < np.mean(ranges < 1.0) < 0.37


@pytest.mark.parametrize("k", [1, 16, 64])
def test_noisy_sphere(k, device):
    assert_same_as_kdtree(noisy_unit_sphere(5000, 0.01)[1], k, device)


def test_real_clouds(device):
    noisy = torch.from_numpy(np.load(data_path("pointfilter", "fandisk_100K_0.005.npy"))).float()[:30_000]
    assert_same_as_kdtree(noisy, 16, device)
    punet = np.loadtxt(data_path("punet_mc5k", "chair.xyz"))[:, :3]
    assert_same_as_kdtree(torch.from_numpy(punet).float(), 16, device)


def test_strongly_non_uniform_and_far_outliers(generator, device):
    assert_same_as_kdtree(ground_scan(8000), 16, device)
    sphere = noisy_unit_sphere(3000, 0.01)[1]
    assert_same_as_kdtree(torch.cat([sphere, torch.tensor([[40.0, 40, 40], [-30.0, 0, 5]])]), 16, device)


@pytest.mark.parametrize("spans", [(0.05, 1.0, 3.0), (3.0, 0.05, 1.0), (1.0, 3.0, 0.05), (0.0, 2.0, 1.0)])
def test_any_axis_may_be_the_flat_or_the_long_one(spans, generator, device):
    # the cells' runs go along the axis of most cells, whichever it is
    box = torch.rand(6000, 3, generator=generator) * torch.tensor(spans)
    assert_same_as_kdtree(box, 16, device)
    assert grid._Grid(box, torch.zeros(6000, dtype=torch.long), torch.tensor([6000]), 16).axes.tolist() == sorted(
        range(3), key=lambda axis: spans[axis]
    )


def test_a_block_side_with_no_cells_beyond_it_is_no_boundary(generator):
    n = 20_000
    plane = torch.cat([torch.rand(n, 2, generator=generator), torch.zeros(n, 1)], 1)  # one cell thick
    cells = grid._Grid(plane, torch.zeros(n, dtype=torch.long), torch.tensor([n]), 16)
    rows, rings = torch.arange(n), torch.ones(n, dtype=torch.long)
    margin, boundary = cells.faces(rows, rings)
    assert (margin == 0).all()  # z = 0 lies on every cell's lowest face
    flat, long = cells.axes[0], cells.axes[1:]
    assert int(cells.cell_max[0]) == 0 and int(flat) == 2
    cell = cells.cells_of(rows)[:, 1:]
    inside = (plane[:, long] - cells.lowest[0, long]) / cells.width - cell
    expected = (1 + torch.minimum(inside, 1 - inside).amin(1)) * cells.width  # along x and y only
    interior = ((cell >= 2) & (cell <= cells.cell_max[1:] - 2)).all(1)
    torch.testing.assert_close(boundary[interior], expected[interior], rtol=1e-5, atol=0)
    assert (boundary >= expected * (1 - 1e-5)).all() and bool(torch.isfinite(boundary).all())
    assert_same_as_kdtree(plane, 16, torch.device("cpu"))


def test_duplicates_2d_and_tiny_clouds(generator, device):
    sphere = noisy_unit_sphere(500, 0.01)[1]
    assert_same_as_kdtree(torch.cat([sphere, torch.zeros(300, 3), sphere[:50]]), 16, device)
    assert_same_as_kdtree(torch.rand(2000, 2, generator=generator), 8, device)
    assert_same_as_kdtree(torch.rand(7, 3, generator=generator), 16, device)


def test_every_path_and_any_chunking_give_the_same(monkeypatch, generator):
    """Tiny cells send most queries to wider rings or the hierarchy and some to the brute-force
    fallback; tiny chunks split every step; the unproven go all to the hierarchy or all to wider
    rings; the neighbours do not change."""
    x = ground_scan(3000)
    expected = knn(x, 12, backend="kdtree")
    for cell_points, chunk, share in (
        (0.01, 1 << 24, 0.0),
        (0.01, 1 << 24, 2.0),
        (0.5, 500, 0.0),
        (20.0, 1 << 24, 2.0),
    ):
        monkeypatch.setattr(grid, "CELL_POINTS_PER_NEIGHBOUR", cell_points)
        monkeypatch.setattr(grid, "GRID_CHUNK_ELEMENTS", chunk)
        monkeypatch.setattr(grid, "TREE_SHARE", share)
        found = knn(x, 12, backend="grid")
        distances = [(x[i].double() - x[:, None].double()).norm(dim=-1).sort(1).values for i in (found, expected)]
        # equal up to float32 rounding: a near-tie at the k-th place may be broken either way
        torch.testing.assert_close(
            *distances, rtol=0, atol=1e-6 * float(x.abs().max()), msg=str((cell_points, chunk, share))
        )


def test_distances_stay_within_the_chunk_where_points_crowd(monkeypatch):
    """Near a scanner a cell holds far more points times candidates than a chunk: no block of
    distances outgrows GRID_CHUNK_ELEMENTS (or one query's row), and the neighbours stay exact."""
    x = ground_scan(3000)
    expected = knn(x, 12, backend="kdtree")
    monkeypatch.setattr(grid, "GRID_CHUNK_ELEMENTS", 2000)
    blocks, nearest = [], grid._Grid._nearest

    def recorded(self, dist, candidates):
        blocks.append(dist.shape)
        return nearest(self, dist, candidates)

    monkeypatch.setattr(grid._Grid, "_nearest", recorded)
    found = knn(x, 12, backend="grid")
    assert max(shape.numel() for shape in blocks) > 0
    assert all(shape.numel() <= max(2000, shape[-1]) for shape in blocks), max(blocks, key=lambda s: s.numel())
    distances = [(x[i].double() - x[:, None].double()).norm(dim=-1).sort(1).values for i in (found, expected)]
    torch.testing.assert_close(*distances, rtol=0, atol=1e-6 * float(x.abs().max()))


def recorded_grids(monkeypatch) -> list[tuple[int, int]]:
    """(points, queries) of every search on a grid, in the order they end (finer grids first)."""
    searches, search = [], grid._search_until_proven

    def recorded(on, todo, out):
        searches.append((len(on.points), len(todo)))
        search(on, todo, out)

    monkeypatch.setattr(grid, "_search_until_proven", recorded)
    return searches


def test_finer_grids_hold_only_the_points_near_their_crowd(monkeypatch):
    """A dense blob on a sparse sphere: the finer grids sort the blob and its surroundings, not the
    whole cloud, and the neighbours stay exact."""
    sphere = noisy_unit_sphere(20_000, 0.0)[1]
    blob = torch.randn(5000, 3, generator=torch.Generator().manual_seed(1)) * 0.01 + sphere[0]
    x = torch.cat([sphere, blob])
    searches = recorded_grids(monkeypatch)
    assert_same_as_kdtree(x, 16, torch.device("cpu"))
    finer, first = searches[:-1], searches[-1]
    assert first[0] == len(x) and finer and sum(queries for _, queries in finer) >= 4000
    assert all(points < len(blob) + 500 for points, _ in finer), finer


def test_far_outliers_leave_the_first_grid_sized_for_the_surface(monkeypatch):
    """Ten points 100 radii out make the box 100 times larger; the first grid's width still comes out
    right for the sphere, so few of its points need a finer grid."""
    x = noisy_unit_sphere(20_000, 0.01)[1]
    x[-10:] *= 100.0
    searches = recorded_grids(monkeypatch)
    assert_same_as_kdtree(x, 16, torch.device("cpu"))
    assert sum(queries for _, queries in searches[:-1]) < 0.05 * len(x), searches


def test_a_padded_batch_equals_each_cloud_alone(generator, device):
    clouds = [noisy_unit_sphere(n, 0.01, seed=n)[1] for n in (2000, 300, 5)]
    padded = torch.zeros(3, 2000, 3)
    for b, c in enumerate(clouds):
        padded[b, : len(c)] = c
    idx = knn(padded.to(device), 10, lengths=torch.tensor([2000, 300, 5], device=device), backend="grid").cpu()
    for b, c in enumerate(clouds):
        alone = knn(c, 10, backend="grid")
        assert torch.equal(idx[b, : len(c)], alone) and (idx[b, len(c) :] == -1).all()
