"""The Morton-order hierarchy (rpca_torch.bvh) against a brute-force reference: the same k nearest
within any bound that holds k points, clouds kept apart where leaves straddle them, any chunking."""

import pytest
import torch

import rpca_torch.bvh as bvh


def brute_kth(points: torch.Tensor, cloud: torch.Tensor, k: int) -> torch.Tensor:
    """(M,) each point's k-th distance (itself first) within its cloud, in float64."""
    dist = torch.cdist(points.double(), points.double())
    dist = torch.where(cloud[:, None] == cloud[None], dist, float("inf"))
    return dist.topk(k, dim=1, largest=False).values[:, -1]


def assert_exact(points: torch.Tensor, cloud: torch.Tensor, queries: torch.Tensor, found: torch.Tensor, k: int):
    assert torch.equal(found[:, 0], queries)  # the point itself first
    assert (found >= 0).all() and (cloud[found] == cloud[queries, None]).all()
    dist = (points[found].double() - points[queries, None].double()).norm(dim=-1)
    assert (dist.diff(dim=1) >= -1e-6).all()  # sorted by distance
    torch.testing.assert_close(dist[:, -1], brute_kth(points, cloud, k)[queries], rtol=0, atol=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_the_k_nearest_within_a_loose_bound(dim, generator, device):
    points = torch.rand(3000, dim, generator=generator)
    cloud = torch.zeros(3000, dtype=torch.long)
    queries = torch.randperm(3000, generator=generator)[:500]
    bound = brute_kth(points, cloud, 12)[queries].float() * torch.empty(500).uniform_(1.0, 3.0, generator=generator)
    found = bvh.MortonTree(points.to(device), cloud.to(device)).nearest(queries.to(device), bound.to(device), 12)
    assert_exact(points, cloud, queries, found.cpu(), 12)


def test_clouds_stay_apart_where_a_leaf_holds_two(generator):
    """Three overlapping clouds of sizes that are no multiple of a leaf: every leaf boundary
    straddles clouds, whose points lie in the same place."""
    points = torch.rand(3 * 333, 3, generator=generator)
    cloud = torch.arange(3).repeat_interleave(333)
    queries = torch.arange(len(points))
    bound = brute_kth(points, cloud, 8).float() * 1.5
    assert_exact(points, cloud, queries, bvh.MortonTree(points, cloud).nearest(queries, bound, 8), 8)


def test_duplicates_tiny_clouds_and_any_chunking(monkeypatch, generator):
    points = torch.cat([torch.zeros(40, 3), torch.rand(9, 3, generator=generator)])
    cloud = torch.zeros(len(points), dtype=torch.long)
    queries = torch.arange(len(points))
    bound = brute_kth(points, cloud, 5).float() + 1e-3
    expected = bvh.MortonTree(points, cloud).nearest(queries, bound, 5)
    assert_exact(points, cloud, queries, expected, 5)
    monkeypatch.setattr(bvh, "BVH_CHUNK_ELEMENTS", 40)
    found = bvh.MortonTree(points, cloud).nearest(queries, bound, 5)
    assert torch.equal(found[:, 0], queries)
    torch.testing.assert_close(
        (points[found] - points[:, None]).norm(dim=-1), (points[expected] - points[:, None]).norm(dim=-1)
    )


def test_the_descent_holds_at_most_a_chunk_of_pairs(monkeypatch, generator):
    """Bounds that take in the whole cloud: unsplit, 1000 queries would carry 1000 x 512 (query, leaf)
    pairs; split, each part's descent stays within the chunk and the neighbours stay exact."""
    points = torch.rand(8192, 3, generator=generator)
    cloud = torch.zeros(len(points), dtype=torch.long)
    queries = torch.randperm(len(points), generator=generator)[:1000]
    bound = torch.full((len(queries),), 2.0)  # the cube's diagonal is 1.73
    pairs = []
    descend = bvh.MortonTree._nearest_in_leaves

    def counting(self, rows, owner, leaf, k):
        pairs.append(len(owner))
        return descend(self, rows, owner, leaf, k)

    monkeypatch.setattr(bvh.MortonTree, "_nearest_in_leaves", counting)
    monkeypatch.setattr(bvh, "BVH_CHUNK_ELEMENTS", 4096)
    found = bvh.MortonTree(points, cloud).nearest(queries, bound, 6)
    assert_exact(points, cloud, queries, found, 6)
    assert max(pairs) <= 4096 and sum(pairs) == len(queries) * 512


@pytest.mark.parametrize("dim", [1, 2, 3, 5])
def test_morton_codes_interleave_the_bits_of_every_axis(dim, generator):
    points = torch.rand(500, dim, generator=generator)
    bits = min(21, 63 // dim)
    lowest, extent = points.amin(0), (points.amax(0) - points.amin(0)).amax()
    cells = ((points - lowest) / extent * (1 << bits)).long().clamp(0, (1 << bits) - 1)
    expected = torch.zeros(500, dtype=torch.long)
    for bit in range(bits - 1, -1, -1):
        for axis in range(dim):
            expected = (expected << 1) | ((cells[:, axis] >> bit) & 1)
    assert torch.equal(bvh._morton_codes(points, torch.zeros(500, dtype=torch.long)), expected)
