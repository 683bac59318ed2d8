"""Metrics against independent implementations (point-cloud-utils, trimesh) on real data."""

import math

import numpy as np
import pytest
import torch
from helpers import data_path

from rpca_torch.data import circle, gaussian_noise, load_points, sphere
from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.metrics import (
    chamfer_distance,
    distance_to_segments,
    enclosed_measure,
    normal_angle_error,
    point_to_mesh_distance,
    point_triangle_distance_squared,
    sharp_edges,
    shrinkage,
)


@pytest.fixture(scope="module")
def icosahedron():
    return normalise_mesh(load_mesh(data_path("meshes", "Icosahedron.off")))


@pytest.fixture(scope="module")
def fandisk():
    return normalise_mesh(load_mesh(data_path("meshes", "fandisk.obj")))


class TestChamfer:
    def test_against_point_cloud_utils_on_real_clouds(self):
        import point_cloud_utils as pcu

        a, _ = load_points(data_path("punet_mc5k", "cow.xyz"))
        b, _ = load_points(data_path("punet_mc5k", "duck.xyz"))
        _, ab, ba = pcu.chamfer_distance(a.numpy(), b.numpy(), return_index=True)
        expected = ((a - b[ab]) ** 2).sum(1).mean() + ((b - a[ba]) ** 2).sum(1).mean()
        torch.testing.assert_close(chamfer_distance(a, b), expected)

    def test_batched_with_lengths_equals_each_pair(self, generator):
        x = torch.rand(3, 40, 3, generator=generator, dtype=torch.float64)
        y = torch.rand(3, 30, 3, generator=generator, dtype=torch.float64)
        lx, ly = torch.tensor([40, 10, 25]), torch.tensor([30, 30, 5])
        per = chamfer_distance(x, y, lx, ly, batch_reduction=None)
        for b in range(3):
            torch.testing.assert_close(per[b], chamfer_distance(x[b, : lx[b]], y[b, : ly[b]]))
        torch.testing.assert_close(chamfer_distance(x, y, lx, ly), per.mean())

    def test_brute_force_and_gradient(self, generator):
        x = torch.rand(50, 2, generator=generator, dtype=torch.float64, requires_grad=True)
        y = torch.rand(60, 2, generator=generator, dtype=torch.float64)
        d2 = torch.cdist(x, y) ** 2
        expected = d2.amin(1).mean() + d2.amin(0).mean()
        got = chamfer_distance(x, y)
        torch.testing.assert_close(got, expected)
        got.backward()
        (grad,) = torch.autograd.grad(expected, x)
        torch.testing.assert_close(x.grad, grad)

    def test_identical_clouds(self, generator):
        x = torch.rand(20, 3, generator=generator)
        assert chamfer_distance(x, x).item() == 0.0

    def test_bad_input(self):
        with pytest.raises(ValueError, match="same layout"):
            chamfer_distance(torch.rand(5, 3), torch.rand(5, 2))


class TestPointTriangle:
    def test_against_trimesh(self, generator):
        import trimesh

        tri = torch.randn(3000, 3, 3, generator=generator, dtype=torch.float64)
        tri[:200, 2] = tri[:200, 0] + 0.5 * (tri[:200, 1] - tri[:200, 0])  # degenerate: collinear
        tri[200:300, 1] = tri[200:300, 0]  # degenerate: a repeated corner
        p = torch.randn(3000, 3, generator=generator, dtype=torch.float64) * 2
        closest = trimesh.triangles.closest_point(tri.numpy(), p.numpy())
        expected = torch.as_tensor(((closest - p.numpy()) ** 2).sum(1))
        got = point_triangle_distance_squared(p, tri[:, 0], tri[:, 1], tri[:, 2])
        torch.testing.assert_close(got, expected, rtol=1e-9, atol=1e-12)


class TestPointToMesh:
    def test_point_term_against_point_cloud_utils(self, fandisk, generator):
        import point_cloud_utils as pcu

        points, _ = sample_mesh(fandisk, 20_000, method="uniform", seed=1)
        noisy = gaussian_noise(points, 0.02, generator)
        d = point_to_mesh_distance(noisy, fandisk.vertices, fandisk.faces)
        dist, _, _ = pcu.closest_points_on_mesh(
            noisy.numpy(), fandisk.vertices.numpy(), fandisk.faces.numpy().astype(np.int32)
        )
        torch.testing.assert_close(d.point_to_face, torch.as_tensor(np.mean(dist**2)), rtol=1e-6, atol=0)

    def test_face_term_against_trimesh_all_pairs(self, icosahedron, generator):
        import trimesh

        points, _ = sample_mesh(icosahedron, 400, method="uniform", seed=2)
        noisy = gaussian_noise(points, 0.05, generator)
        d = point_to_mesh_distance(noisy, icosahedron.vertices, icosahedron.faces)
        tri = icosahedron.vertices[icosahedron.faces].numpy()
        faces, pts = np.repeat(tri, len(noisy), 0), np.tile(noisy.numpy(), (len(tri), 1))
        closest = trimesh.triangles.closest_point(faces, pts)
        pair = ((closest - pts) ** 2).sum(1).reshape(len(tri), len(noisy))
        torch.testing.assert_close(d.face_to_point, torch.as_tensor(pair.min(1).mean()), rtol=1e-9, atol=0)
        torch.testing.assert_close(d.point_to_face, torch.as_tensor(pair.min(0).mean()), rtol=1e-9, atol=0)
        torch.testing.assert_close(d.total, d.point_to_face + d.face_to_point)

    def test_both_point_searches_agree_and_give_gradients(self, fandisk, generator, monkeypatch):
        """point-cloud-utils' tree and the widening search find the same distances; both differentiable."""
        import importlib.util

        points, _ = sample_mesh(fandisk, 3000, method="uniform", seed=5)
        noisy = gaussian_noise(points, 0.02, generator).requires_grad_()
        fast = point_to_mesh_distance(noisy, fandisk.vertices, fandisk.faces).point_to_face
        find_spec = importlib.util.find_spec
        monkeypatch.setattr(
            importlib.util, "find_spec", lambda name, *a: None if name == "point_cloud_utils" else find_spec(name, *a)
        )
        slow = point_to_mesh_distance(noisy, fandisk.vertices, fandisk.faces).point_to_face
        torch.testing.assert_close(fast, slow, rtol=1e-12, atol=0)
        (g_fast,), (g_slow,) = torch.autograd.grad(fast, noisy), torch.autograd.grad(slow, noisy)
        torch.testing.assert_close(g_fast, g_slow, rtol=1e-9, atol=1e-15)

    def test_points_on_the_surface(self, icosahedron):
        points, _ = sample_mesh(icosahedron, 2000, method="uniform", seed=3)
        assert point_to_mesh_distance(points, icosahedron.vertices, icosahedron.faces).point_to_face < 1e-20

    def test_memory_is_bounded(self, generator):
        """A 50K-point cloud against a 100K-face mesh in a few hundred MB (measured by torch's CPU allocator
        peak would need a profiler; here: it completes, in chunks of chunk_pairs)."""
        mesh = normalise_mesh(load_mesh(data_path("meshes", "stanford-bunny.obj")))
        points, _ = sample_mesh(mesh, 50_000, method="uniform", seed=4)
        d = point_to_mesh_distance(gaussian_noise(points, 0.01, generator), mesh.vertices, mesh.faces)
        assert 0 < d.point_to_face < 3 * 0.01**2


class TestNormalsAndShrinkage:
    def test_normal_angle(self, generator):
        n = torch.randn(100, 3, generator=generator, dtype=torch.float64)
        n = n / n.norm(dim=-1, keepdim=True)
        assert normal_angle_error(n, -n).abs().max() < 1e-6  # unoriented
        rotated = torch.stack([n[:, 1], -n[:, 0], n[:, 2]], -1)  # 90 degrees about z
        expected = torch.rad2deg(torch.arccos((n * rotated).sum(-1).abs()))
        torch.testing.assert_close(normal_angle_error(n, rotated), expected)
        assert normal_angle_error(
            torch.tensor([1.0, 0.0]), torch.tensor([1.0, 1.0]) / math.sqrt(2)
        ).item() == pytest.approx(45.0)

    def test_enclosed_measures(self):
        ring = circle(20_000, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        assert enclosed_measure(ring.points) == pytest.approx(math.pi, rel=1e-4)
        ball = sphere(20_000, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        assert enclosed_measure(ball.points) == pytest.approx(4 / 3 * math.pi, rel=2e-3)
        assert shrinkage(0.9 * ring.points, ring.points) == pytest.approx(0.19, rel=1e-6)


class TestSharpEdges:
    def test_a_box_has_its_twelve_edges_and_no_diagonal(self):
        import trimesh

        box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
        edges = sharp_edges(torch.as_tensor(box.vertices), torch.as_tensor(box.faces))
        assert edges.shape == (12, 2, 3)
        # every edge runs along one axis between two corners, so exactly one coordinate changes
        assert torch.equal((edges[:, 0] != edges[:, 1]).sum(-1), torch.ones(12, dtype=torch.long))
        assert torch.equal(edges.abs(), torch.ones_like(edges))

    def test_split_vertices_are_merged_and_flat_folds_ignored(self):
        """Two squares folded by 20 degrees: no sharp edge at 30, one at 10; vertices duplicated per face."""
        fold = np.radians(20.0)
        quad = [
            [0, 0, 0],
            [1, 0, 0],
            [1, 1, 0],
            [0, 1, 0],
            [0, 0, 0],
            [0, 1, 0],
            [-np.cos(fold), 1, np.sin(fold)],
            [-np.cos(fold), 0, np.sin(fold)],
        ]
        vertices = torch.tensor(quad, dtype=torch.float64)
        faces = torch.tensor([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
        assert sharp_edges(vertices, faces, angle=30.0).shape == (0, 2, 3)
        crease = sharp_edges(vertices, faces, angle=10.0)
        assert crease.shape == (1, 2, 3)
        assert sorted(crease[0].tolist()) == [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]

    def test_distance_to_segments_against_a_dense_sampling(self, generator):
        segments = torch.randn(7, 2, 3, generator=generator, dtype=torch.float64)
        points = torch.randn(300, 3, generator=generator, dtype=torch.float64)
        t = torch.linspace(0, 1, 20001, dtype=torch.float64)
        dense = (segments[:, :1] + t[None, :, None] * (segments[:, 1:] - segments[:, :1])).reshape(-1, 3)
        expected = torch.cdist(points, dense).amin(1)
        got = distance_to_segments(points, segments, chunk_pairs=50)  # several chunks
        assert (got <= expected + 1e-12).all() and (expected - got).max() < 1e-3
        assert torch.isinf(distance_to_segments(points, segments[:0])).all()
