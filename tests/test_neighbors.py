import numpy as np
import pytest
import torch
from helpers import reference_knn, require_module, unit_sphere

from rpca_torch import knn
from rpca_torch.neighbors import knn_points, resolve_backend


def neighbour_distances(x, idx):
    """Distances (N, k) from each point to its listed neighbours, inf for empty slots."""
    d = (x[idx.clamp(min=0)] - x[:, None]).norm(dim=-1)
    return d.masked_fill(idx < 0, float("inf"))


class TestAgainstReference:
    @pytest.mark.parametrize("dim", [2, 3])
    def test_matches_reference_loop(self, backend, generator, dim):
        x = torch.rand(300, dim, generator=generator, dtype=torch.float64)
        idx = knn(x, 10, backend=backend)
        expected = np.stack(reference_knn(x.numpy(), 10))
        np.testing.assert_array_equal(idx.numpy(), expected)

    def test_float32_agrees_up_to_ties(self, backend, generator):
        x = unit_sphere(3000, generator, torch.float32)
        idx = knn(x, 16, backend=backend)
        ref = knn(x.double(), 16, backend="kdtree")
        d = neighbour_distances(x.double(), idx)
        d_ref = neighbour_distances(x.double(), ref)
        torch.testing.assert_close(d, d_ref, rtol=1e-5, atol=1e-7)
        assert (idx[:, 0] == torch.arange(3000)).all()

    def test_backends_agree_on_padded_batch(self, backend, generator, device):
        if device.type == "cuda" and backend == "kdtree":
            pytest.skip("the kdtree backend is CPU only (TestAuto checks that it refuses CUDA)")
        x = torch.rand(3, 80, 3, generator=generator).to(device)
        lengths = torch.tensor([80, 5, 0], device=device)
        idx = knn(x, 8, lengths=lengths, backend=backend)
        ref = knn(x, 8, lengths=lengths, backend="brute")
        assert idx.device == x.device
        if backend != "grid":
            assert torch.equal(idx, ref)
            return
        # the grid measures distances in its own frame: equal neighbours up to float32 near-ties
        assert torch.equal(idx < 0, ref < 0) and torch.equal(idx[..., 0], ref[..., 0])
        for b in range(2):
            n = int(lengths[b])
            dist = [(x[b, i[b, :n].clamp(min=0)] - x[b, :n, None]).norm(dim=-1) for i in (idx, ref)]
            torch.testing.assert_close(dist[0], dist[1], rtol=0, atol=1e-6)


class TestBatchedKdtree:
    """cKDTree serves a batch with one tree over clouds moved apart; results equal each cloud alone."""

    @pytest.mark.parametrize("scales", [(1.0, 1.0, 1.0), (1.0, 1e-6, 1e3), (0.0, 1.0, 0.0), (0.0, 0.0, 0.0)])
    def test_equals_each_cloud_alone(self, generator, scales):
        x = torch.rand(3, 60, 3, generator=generator, dtype=torch.float64)
        x = x * torch.tensor(scales, dtype=torch.float64)[:, None, None] + torch.tensor(
            [[[5.0, 0, 0]], [[5.0, 0, 0]], [[-3.0, 0, 0]]], dtype=torch.float64
        )
        lengths = torch.tensor([60, 7, 40])
        idx = knn(x, 9, lengths=lengths, backend="kdtree")
        for b, length in enumerate(lengths.tolist()):
            alone = knn(x[b, :length], 9, backend="kdtree")
            same = neighbour_distances(x[b, :length], idx[b, :length]) == neighbour_distances(x[b, :length], alone)
            assert same.all(), (b, scales)

    def test_overlapping_clouds_never_mix(self, generator):
        x = torch.rand(1, 50, 3, generator=generator).expand(4, -1, -1)  # four copies at the same place
        idx = knn(x, 5, lengths=torch.tensor([50, 50, 3, 50]), backend="kdtree")
        assert torch.equal(idx[0], idx[1]) and torch.equal(idx[0], idx[3])
        assert (idx[2, :3, 3:] == -1).all() and (idx[2, :3, :3] < 3).all()


class TestConventions:
    def test_self_first_with_many_duplicates(self, backend_on_device):
        backend, device = backend_on_device
        x = torch.zeros(20, 3, device=device)
        x[10:] = 1.0
        idx = knn(x, 4, backend=backend).cpu()
        assert torch.equal(idx[:, 0], torch.arange(20))
        assert (idx[:10] < 10).all() and (idx[10:] >= 10).all()
        assert all(len(set(row.tolist())) == 4 for row in idx)

    def test_small_cloud_fills_with_minus_one(self, backend_on_device):
        backend, device = backend_on_device
        idx = knn(torch.rand(3, 2).to(device), 5, backend=backend).cpu()
        assert idx.shape == (3, 5)
        assert (idx[:, 3:] == -1).all()
        assert all(sorted(row[:3].tolist()) == [0, 1, 2] for row in idx)

    def test_padding_rows_are_minus_one_and_indices_per_cloud(self, backend_on_device, generator):
        backend, device = backend_on_device
        x = torch.rand(2, 10, 3, generator=generator).to(device)
        idx = knn(x, 3, lengths=torch.tensor([10, 6], device=device), backend=backend)
        assert (idx[1, 6:] == -1).all()
        assert idx[1, :6].max() < 6
        assert torch.equal(idx[1, :6], knn(x[1, :6], 3, backend=backend))

    def test_packed_indices_are_global(self, backend_on_device, generator):
        backend, device = backend_on_device
        x = torch.rand(15, 3, generator=generator).to(device)
        batch = torch.tensor([0] * 5 + [2] * 10, device=device)
        idx = knn(x, 4, batch=batch, backend=backend)
        assert torch.equal(idx[:5], knn(x[:5], 4, backend=backend))
        assert torch.equal(idx[5:], knn(x[5:], 4, backend=backend) + 5)

    @pytest.mark.parametrize("shape", [(0, 3), (0, 4, 3), (2, 0, 2)])
    def test_empty(self, backend, shape):
        idx = knn(torch.zeros(shape), 4, backend=backend)
        assert idx.shape == (*shape[:-1], 4) and idx.dtype == torch.long

    def test_half_precision(self, backend, generator):
        x = torch.rand(100, 3, generator=generator)
        idx = knn(x.half(), 6, backend=backend)
        assert idx.shape == (100, 6) and (idx[:, 0] == torch.arange(100)).all()

    def test_brute_chunking_is_exact(self, monkeypatch, generator):
        import rpca_torch.neighbors as nb

        x = torch.rand(2, 500, 3, generator=generator)
        whole = knn(x, 9, backend="brute")
        monkeypatch.setattr(nb, "BRUTE_CHUNK_ELEMENTS", 1000)  # one query at a time
        assert torch.equal(knn(x, 9, backend="brute"), whole)


class TestSpatialOrder:
    def test_permutation_with_padding_last(self, generator):
        from rpca_torch.neighbors import spatial_order

        x = torch.rand(2, 50, 3, generator=generator)
        order = spatial_order(x, torch.tensor([50, 20]))
        assert torch.equal(order.sort(1).values, torch.arange(50).expand(2, -1))
        assert torch.equal(order[1, 20:], torch.arange(20, 50))
        assert (order[1, :20] < 20).all()

    @pytest.mark.parametrize("dim", [2, 3])
    def test_neighbours_in_space_are_neighbours_in_memory(self, generator, dim):
        from rpca_torch.neighbors import spatial_order

        x = torch.rand(1, 4096, dim, generator=generator)
        sorted_x = x[0, spatial_order(x, torch.tensor([4096]))[0]]
        step = (sorted_x[1:] - sorted_x[:-1]).norm(dim=-1).median()
        shuffled = (x[0, 1:] - x[0, :-1]).norm(dim=-1).median()
        assert step < shuffled / 5

    def test_queries_in_any_order_give_the_same_neighbours(self, generator):
        from rpca_torch.neighbors import knn_padded

        x = torch.rand(1, 300, 3, generator=generator)
        lengths = torch.tensor([300])
        assert torch.equal(knn_padded(x, lengths, 8, "kdtree", z_ordered=True), knn_padded(x, lengths, 8, "kdtree"))


class TestAuto:
    def test_auto_on_cpu(self, monkeypatch):
        import rpca_torch.neighbors as nb

        cpu = torch.device("cpu")
        monkeypatch.setattr(nb, "has_torch_cluster", lambda: False)
        monkeypatch.setattr(nb, "has_pykdtree", lambda: False)
        assert resolve_backend("auto", cpu, 100) == "brute"
        assert resolve_backend("auto", cpu, 1000) == "kdtree"
        monkeypatch.setattr(nb, "has_torch_cluster", lambda: True)
        assert resolve_backend("auto", cpu, 1000) == "torch_cluster"
        assert resolve_backend("auto", cpu, 100_000) == "kdtree"
        monkeypatch.setattr(nb, "has_pykdtree", lambda: True)
        assert resolve_backend("auto", cpu, 100_000) == "pykdtree"
        assert resolve_backend("auto", cpu, 1000) == "pykdtree"
        assert resolve_backend("auto", cpu, 100) == "torch_cluster"

    def test_auto_on_cuda_without_running_cuda(self, monkeypatch):
        import rpca_torch.neighbors as nb

        cuda = torch.device("cuda")
        monkeypatch.setattr(nb, "has_torch_cluster", lambda: False)
        assert resolve_backend("auto", cuda, 10) == "brute"
        monkeypatch.setattr(nb, "has_torch_cluster", lambda: True)
        assert resolve_backend("auto", cuda, 10) == "torch_cluster"

    @pytest.mark.parametrize("tree", ["kdtree", "pykdtree"])
    def test_trees_refuse_cuda(self, tree):
        if tree == "pykdtree":
            require_module("pykdtree")
        with pytest.raises(ValueError, match="CPU tensors only"):
            resolve_backend(tree, torch.device("cuda"), 10)

    def test_missing_pykdtree_is_explained(self, monkeypatch):
        import rpca_torch.neighbors as nb

        monkeypatch.setattr(nb, "has_pykdtree", lambda: False)
        with pytest.raises(ImportError, match="rpca-torch\\[fast\\]"):
            resolve_backend("pykdtree", torch.device("cpu"), 10)

    def test_missing_torch_cluster_is_explained(self, monkeypatch):
        import rpca_torch.neighbors as nb

        monkeypatch.setattr(nb, "has_torch_cluster", lambda: False)
        with pytest.raises(ImportError, match="rpca-torch\\[cluster\\]"):
            resolve_backend("torch_cluster", torch.device("cpu"), 10)


class TestErrors:
    def test_bad_k(self):
        with pytest.raises(ValueError, match=">= 1"):
            knn(torch.rand(5, 3), 0)

    def test_bad_backend(self):
        with pytest.raises(ValueError, match="backend must be one of"):
            knn(torch.rand(5, 3), 2, backend="faiss")

    def test_nan(self):
        x = torch.rand(5, 3)
        x[2, 1] = float("nan")
        with pytest.raises(ValueError, match="1 point"):
            knn(x, 2)


@pytest.mark.parametrize(
    "scale, dtype",
    [
        (1e-30, torch.float32),
        (1e20, torch.float32),
        (1e35, torch.float32),
        (1e200, torch.float64),
        (1e-300, torch.float64),
    ],
)
def test_extreme_scales_give_the_unscaled_neighbours(backend, scale, dtype):
    """A4: every backend searches each cloud in its unit frame: no -1 in a full cloud, no index N."""
    x = torch.randn(200, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    expected = knn(x, 8, backend="kdtree")
    assert torch.equal(knn(x.to(dtype) * scale, 8, backend=backend), expected)


class TestKnnPoints:
    """knn_points with PyTorch3D's conventions, against an all-pairs loop."""

    @staticmethod
    def reference(p1, p2, l1, l2, K, norm):
        dists = torch.zeros(p1.shape[0], p1.shape[1], K, dtype=p1.dtype)
        idx = torch.zeros(p1.shape[0], p1.shape[1], K, dtype=torch.long)
        for b in range(p1.shape[0]):
            for i in range(l1[b]):
                d = (p2[b, : l2[b]] - p1[b, i]).abs().pow(norm).sum(-1)
                order = torch.argsort(d, stable=True)[:K]
                dists[b, i, : len(order)], idx[b, i, : len(order)] = d[order], order
        return dists, idx

    @pytest.mark.parametrize("dim, norm", [(3, 2), (5, 2), (1, 2), (3, 1)])
    def test_padded_any_dimension_against_a_loop(self, generator, dim, norm):
        p1, p2 = (
            torch.rand(3, 40, dim, generator=generator, dtype=torch.float64),
            torch.rand(3, 30, dim, generator=generator, dtype=torch.float64),
        )
        l1, l2 = torch.tensor([40, 25, 0]), torch.tensor([30, 3, 10])  # the second cloud has fewer than K points
        result = knn_points(p1, p2, l1, l2, norm=norm, K=5, return_nn=True)
        dists, idx = self.reference(p1, p2, l1, l2, 5, norm)
        torch.testing.assert_close(result.dists, dists)
        assert torch.equal(result.idx, idx)
        assert torch.equal(result.knn[0, 0, 0], p2[0, idx[0, 0, 0]]) and (result.knn[1, :, 3:] == 0).all()

    def test_gradients_flow_to_both_sets(self, generator):
        p1 = torch.rand(1, 20, 3, generator=generator, dtype=torch.float64, requires_grad=True)
        p2 = torch.rand(1, 15, 3, generator=generator, dtype=torch.float64, requires_grad=True)
        torch.autograd.gradcheck(lambda a, b: knn_points(a, b, K=2).dists, (p1, p2))

    def test_bad_input(self):
        with pytest.raises(ValueError, match="same B and D"):
            knn_points(torch.rand(1, 5, 3), torch.rand(1, 5, 2))
        with pytest.raises(TypeError, match=r"\(B, P, D\)"):
            knn_points(torch.rand(5, 3), torch.rand(5, 3))


@pytest.mark.parametrize("tree", ["kdtree", "pykdtree"])
@pytest.mark.parametrize("k", [1, 7])
def test_a_tree_asked_in_chunks_answers_as_asked_at_once(tree, k, monkeypatch):
    """tree_query asked 5 results at a time (at k = 7, one query a call) answers as asked at once."""
    import rpca_torch.neighbors as nb

    if tree == "pykdtree":
        require_module("pykdtree")
    points = unit_sphere(300, torch.Generator().manual_seed(5)).numpy()
    queries = points[::3].copy()
    whole = nb.tree_query(points, queries, k, tree)
    monkeypatch.setattr(nb, "TREE_QUERY_RESULTS", 5)
    chunked = nb.tree_query(points, queries, k, tree)
    assert chunked[1].shape == (len(queries), k) and chunked[1].dtype == np.int64
    np.testing.assert_array_equal(chunked[1], whole[1])
    np.testing.assert_array_equal(chunked[0], whole[0])
    want = np.sort(((queries[:, None] - points[None]) ** 2).sum(-1), 1)[:, k - 1] ** 0.5
    np.testing.assert_allclose(chunked[0], want, rtol=1e-12)  # the k-th distance of each query
    rows = np.random.default_rng(0).permutation(len(queries))  # each answer to the row it is sent to
    placed = nb.tree_query(points, queries, k, tree, rows=rows)
    np.testing.assert_array_equal(placed[1][rows], whole[1])
    np.testing.assert_array_equal(placed[0][rows], whole[0])
