"""Denoising quality: Chamfer distance, exact point-to-mesh distance, normal error, shrinkage.

Definitions follow PyTorch3D's, as the point-cloud denoising literature uses
them: squared distances, averaged over points (and over faces for the
mesh-to-points term). Nearest-neighbour correspondences are searched without
gradients; the distances themselves are differentiable in the points.
"""

from __future__ import annotations

import importlib.util
from typing import NamedTuple

import numpy as np
import torch

from . import _checks
from .batching import full_lengths, segment_starts
from .neighbors import knn_points


def chamfer_distance(
    x: torch.Tensor,
    y: torch.Tensor,
    x_lengths: torch.Tensor | None = None,
    y_lengths: torch.Tensor | None = None,
    batch_reduction: str | None = "mean",
    point_reduction: str = "mean",
) -> torch.Tensor:
    """The Chamfer distance, with PyTorch3D's arguments.

    Squared nearest-neighbour distances x -> y plus y -> x: PyTorch3D's ``chamfer_distance``
    (its names and reductions; it returns the distance alone, not PyTorch3D's (distance, normals) pair).

    Args:
        x: (N, D) or (B, N, D) points.
        y: (M, D) or (B, M, D), the same D and layout.
        x_lengths: (B,) real points per padded cloud of x.
        y_lengths: (B,) real points per padded cloud of y.
        batch_reduction: "mean" or "sum" over the clouds, or None for (B,).
        point_reduction: "mean" or "sum" over each cloud's points, each direction.

    Returns:
        a scalar (also for one (N, D) cloud), or (B,) with batch_reduction=None; differentiable
        in x and y. A direction from or to an empty cloud counts 0.

    >>> chamfer_distance(torch.tensor([[0.0, 0.0]]), torch.tensor([[3.0, 4.0]]))
    tensor(50.)
    """
    _checks.check_points(x, "x")
    _checks.check_points(y, "y")
    if x.dim() != y.dim() or x.shape[-1] != y.shape[-1]:
        raise ValueError(f"x and y must have the same layout and D, got {tuple(x.shape)} and {tuple(y.shape)}")
    _checks.check_choice(batch_reduction, ("mean", "sum", None), "batch_reduction")
    _checks.check_choice(point_reduction, ("mean", "sum"), "point_reduction")
    single = x.dim() == 2
    x, y = (x[None], y[None]) if single else (x, y)
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"x and y must hold the same number of clouds, got {x.shape[0]} and {y.shape[0]}")
    x_lengths = _checks.check_lengths(x_lengths, x) if x_lengths is not None else full_lengths(x)
    y_lengths = _checks.check_lengths(y_lengths, y) if y_lengths is not None else full_lengths(y)
    per_cloud = _one_way(x, y, x_lengths, y_lengths, point_reduction) + _one_way(
        y, x, y_lengths, x_lengths, point_reduction
    )
    if single:
        return per_cloud[0]
    if batch_reduction is None:
        return per_cloud
    return per_cloud.sum() if batch_reduction == "sum" else per_cloud.mean()


def _one_way(
    a: torch.Tensor, b: torch.Tensor, a_lengths: torch.Tensor, b_lengths: torch.Tensor, reduction: str
) -> torch.Tensor:
    """Per cloud (B,), the sum or mean over a's real points (B, N, D) of the squared distance to the nearest of b."""
    nearest = knn_points(a, b, a_lengths, b_lengths, K=1).dists[..., 0]  # (B, N), 0 on padding
    total = nearest.sum(-1)
    return total if reduction == "sum" else total / a_lengths.clamp(min=1).to(total.dtype)


def point_triangle_distance_squared(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Exact squared distance (...) from points p (..., 3) to triangles (a, b, c), each (..., 3).

    The nearest point is the projection onto the plane when it falls inside the
    triangle, else the nearest point of one of its three edges; degenerate
    (zero-area) triangles reduce to their edges.

    >>> tri = [torch.tensor([0.0, 0, 0]), torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1, 0])]
    >>> point_triangle_distance_squared(torch.tensor([0.2, 0.2, 2.0]), *tri).item()
    4.0
    """
    edges = torch.stack(
        [_segment_distance_squared(p, a, b), _segment_distance_squared(p, b, c), _segment_distance_squared(p, c, a)], -1
    ).amin(-1)
    normal = torch.linalg.cross(b - a, c - a)
    area2 = normal.square().sum(-1)  # (2 * area)^2
    height = ((p - a) * normal).sum(-1)
    foot = p - (height / torch.where(area2 > 0, area2, 1.0))[..., None] * normal
    inside = area2 > 0
    for u, v in ((a, b), (b, c), (c, a)):  # the foot lies on the inner side of every edge
        inside = inside & ((torch.linalg.cross(v - u, foot - u) * normal).sum(-1) >= 0)
    plane = height.square() / torch.where(area2 > 0, area2, 1.0)
    return torch.where(inside, torch.minimum(plane, edges), edges)


def _segment_distance_squared(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ab = b - a
    length2 = ab.square().sum(-1)
    t = (((p - a) * ab).sum(-1) / torch.where(length2 > 0, length2, 1.0)).clamp(0.0, 1.0)
    return (p - a - t[..., None] * ab).square().sum(-1)


class MeshDistance(NamedTuple):
    """Terms of :func:`point_to_mesh_distance` (squared distances)."""

    point_to_face: torch.Tensor  # mean over points of the squared distance to the nearest triangle
    face_to_point: torch.Tensor  # mean over triangles of the squared distance to the nearest point
    total: torch.Tensor  # their sum: PyTorch3D's point_mesh_face_distance


def point_to_mesh_distance(
    points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor, chunk_pairs: int = 1 << 22
) -> MeshDistance:
    """Exact squared point-to-triangle distances between a cloud and a triangle mesh.

    Args:
        points: (N, 3) the cloud.
        vertices: (V, 3) the mesh's vertices.
        faces: (F, 3) int64 vertex indices of its triangles.
        chunk_pairs: point-triangle pairs evaluated at once (about 100 bytes each).

    Returns:
        :class:`MeshDistance`: mean point -> surface, mean triangle -> points, sum.

    Exact, yet not N x F: each point's nearest triangle is found by point-cloud-utils' AABB tree
    where installed. Otherwise its candidates are the triangles whose bounding spheres' centres
    come nearest, and the search widens until no other triangle can be closer (none is nearer
    than its centre minus its radius; triangles are searched in groups of similar size so that
    this bound stays tight). Likewise for each triangle's nearest point.
    """
    _checks.check_points(points, "points")
    if points.dim() != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}")
    if faces.dim() != 2 or faces.shape[-1] != 3 or faces.is_floating_point():
        raise ValueError(f"faces must be an integer tensor of shape (F, 3), got {tuple(faces.shape)} {faces.dtype}")
    if len(points) == 0 or len(faces) == 0:
        raise ValueError("point_to_mesh_distance needs at least one point and one face")
    corners = vertices.to(points.dtype)[faces]  # (F, 3, 3)
    centres = corners.mean(1)
    radii = (corners - centres[:, None]).norm(dim=-1).amax(-1)
    to_face = _nearest_face_squared(points, vertices, faces, corners, centres, radii, chunk_pairs)
    to_point = _nearest_squared(points, corners, centres, radii, chunk_pairs, point_is_query=False)
    return MeshDistance(to_face.mean(), to_point.mean(), to_face.mean() + to_point.mean())


def _nearest_face_squared(points, vertices, faces, corners, centres, radii, chunk_pairs) -> torch.Tensor:
    """Per point, the exact squared distance to the nearest triangle.

    The search is point-cloud-utils' AABB tree where installed (15x faster than the widening search: 0.12 s against 1.8
    s for 50K points and 69K faces, the same distances to 1e-17), the distance itself this module's, so that it is
    differentiable in the points.
    """
    if importlib.util.find_spec("point_cloud_utils") is None:
        return _nearest_squared(points, corners, centres, radii, chunk_pairs, point_is_query=True)
    import point_cloud_utils as pcu

    _, face, _ = pcu.closest_points_on_mesh(
        points.detach().cpu().double().numpy(),
        vertices.detach().cpu().double().numpy(),
        faces.cpu().numpy().astype(np.int32),
    )
    return _distances(points, corners[torch.as_tensor(face, dtype=torch.long, device=points.device)])


def _nearest_squared(points, corners, centres, radii, chunk_pairs, point_is_query: bool) -> torch.Tensor:
    """Per point (point_is_query) or per triangle, the exact squared distance to the nearest of the other set."""
    if not point_is_query:  # a point is no nearer to triangle t than to its centre minus radius t
        return _widening_search(
            centres, points, radii, lambda q, c: _distances(points[c], corners[q][:, None]), chunk_pairs
        )
    best = torch.full((len(points),), float("inf"), dtype=points.dtype, device=points.device)
    # Triangles in groups of similar size, radii within a factor 2: no triangle of a group is
    # nearer than its centre minus the group's largest radius.
    group = torch.log2(radii.amax() / radii).floor().clamp(0, 8).nan_to_num(8).long()
    for g in group.unique().tolist():
        members = (group == g).nonzero()[:, 0]
        found = _widening_search(
            points,
            centres[members],
            radii[members].amax(),
            lambda q, c, members=members: _distances(points[q][:, None], corners[members[c]]),
            chunk_pairs,
        )
        best = torch.minimum(best, found)
    return best


def _widening_search(queries, tree_points, slack, distances, chunk_pairs) -> torch.Tensor:
    """Min over the objects behind tree_points (T, 3) of distances(query ids, candidate ids) for each query.

    Candidates are the k nearest tree points, k doubling for the queries whose
    result is not yet proven: an object not among them lies at least as far as
    the k-th tree point minus ``slack`` (a scalar, or one value per query).
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(tree_points.detach().cpu().double().numpy())
    queries_np = queries.detach().cpu().double().numpy()
    slack = torch.as_tensor(slack, dtype=queries.dtype, device=queries.device).expand(len(queries))
    result = torch.full((len(queries),), float("inf"), dtype=queries.dtype, device=queries.device)
    open_ids = torch.arange(len(queries), device=queries.device)
    k = min(16, len(tree_points))
    while len(open_ids):
        dist, cand = tree.query(queries_np[open_ids.cpu().numpy()], k=k, workers=-1)
        cand = torch.as_tensor(cand.reshape(len(open_ids), k), device=queries.device)
        rows = max(1, chunk_pairs // k)
        exact = torch.cat(
            [distances(open_ids[s : s + rows], cand[s : s + rows]).amin(-1) for s in range(0, len(open_ids), rows)]
        )
        result[open_ids] = exact
        bound = torch.as_tensor(dist.reshape(len(open_ids), k)[:, -1], dtype=queries.dtype, device=queries.device)
        bound = (bound - slack[open_ids]).clamp(min=0)
        settled = (k == len(tree_points)) | (exact <= bound.square())
        open_ids = open_ids[~settled]
        k = min(2 * k, len(tree_points))
    return result


def _distances(p: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """Squared distances between points p (..., 3) and triangles tri (..., 3, 3), broadcast."""
    return point_triangle_distance_squared(p, tri[..., 0, :], tri[..., 1, :], tri[..., 2, :])


def sharp_edges(vertices: torch.Tensor, faces: torch.Tensor, angle: float = 30.0) -> torch.Tensor:
    """The segments (E, 2, 3) where two triangles meet at a dihedral angle above ``angle`` degrees.

    Args:
        vertices: (V, 3). Vertices at the same position are merged first (mesh files often split
            them along creases).
        faces: (F, 3) vertex indices; an edge of one triangle, or of more than two, is not counted.
        angle: the smallest dihedral angle, in degrees, of an edge counted as sharp.
    """
    positions, merged = torch.unique(vertices, dim=0, return_inverse=True)
    tri = merged[faces]  # (F, 3)
    a, b, c = (positions[tri[:, i]] for i in range(3))
    normal = torch.linalg.cross(b - a, c - a)
    normal = normal / normal.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(normal.dtype).tiny)
    edges = torch.cat([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]).sort(1).values  # (3F, 2)
    owner = torch.arange(len(tri), device=tri.device).repeat(3)
    unique, which, count = torch.unique(edges, dim=0, return_inverse=True, return_counts=True)
    order = torch.argsort(which, stable=True)
    first = segment_starts(count)  # each unique edge's first slot in ``order``
    pair = count == 2
    left, right = owner[order[first[pair]]], owner[order[first[pair] + 1]]
    bent = (normal[left] * normal[right]).sum(-1) < np.cos(np.radians(angle))
    return positions[unique[pair][bent]]


def distance_to_segments(points: torch.Tensor, segments: torch.Tensor, chunk_pairs: int = 1 << 22) -> torch.Tensor:
    """Distance (N,) from each point (N, 3) to the nearest of the segments (E, 2, 3); inf if E = 0."""
    if len(segments) == 0:
        return points.new_full((len(points),), float("inf"))
    step = max(1, chunk_pairs // len(segments))
    return torch.cat(
        [
            _segment_distance_squared(points[i : i + step, None], segments[None, :, 0], segments[None, :, 1])
            .amin(1)
            .sqrt()
            for i in range(0, len(points), step)
        ]
    )


def normal_angle_error(n_est: torch.Tensor, n_true: torch.Tensor) -> torch.Tensor:
    """Unoriented angle in degrees (...) between normals (..., D); accurate near 0 (atan2, not arccos).

    >>> normal_angle_error(torch.tensor([0.0, 0.0, -1.0]), torch.tensor([0.0, 1.0, 1.0])).item()
    45.0
    """
    dot = (n_est * n_true).sum(-1).abs()
    if n_est.shape[-1] == 3:
        cross = torch.linalg.cross(n_est, n_true).norm(dim=-1)
    else:
        cross = (n_est[..., 0] * n_true[..., 1] - n_est[..., 1] * n_true[..., 0]).abs()
    return torch.rad2deg(torch.atan2(cross, dot))


def enclosed_measure(points: torch.Tensor) -> float:
    """Area (D = 2) or volume (D = 3) of the convex hull of points (N, D).

    For the paper's shapes (the region between the parabola and its chord, a
    circle, a sphere, a cube) this is the enclosed area or volume.
    """
    from scipy.spatial import ConvexHull

    return float(ConvexHull(points.detach().cpu().double().numpy()).volume)


def shrinkage(points: torch.Tensor, reference: torch.Tensor) -> float:
    """The paper's shrinkage measure: the relative error of the enclosed area or volume.

    The paper's shrinkage measure: relative error |A(points) - A(reference)| / A(reference),
    A the enclosed area or volume (:func:`enclosed_measure`).
    """
    true = enclosed_measure(reference)
    return abs(enclosed_measure(points) - true) / true
