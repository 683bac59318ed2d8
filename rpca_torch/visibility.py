"""Outward signs for the normals of a closed surface, from where each point can be seen.

``orient_normals(method="visibility")``. The outside of a closed object is what can be seen from far
away. Each cloud is looked at along VIEWS directions spread evenly over the sphere (the circle in 2-D)
through orthographic depth images; a point is seen along a direction d when no point of its pixel or
of the pixels around it lies more than the depth tolerance in front of it. Its vote is
v_i = n_i . (the mean of the directions it is seen along), 0 if none: positive when n_i faces its
viewers. The votes are the priors of signs that also agree over the kNN graph: a few sweeps of
s_i <- sign(sum_j (n_i . n_j) s_j + (k - 1) v_i) from the votes' own signs (iterated conditional modes),
so points no view sees (in a cavity) and the few with a wrong vote follow their neighbours. Across a
thin part, a leg or an ear, the two sides' normals are opposite and the graph alone (``"mst"``,
``"spectral"``) would flip one side; the views see the two sides from opposite directions.
Multi-source propagation from visibility-voted sources is the idea of Liu et al., "Mendable
consistent orientation of point clouds"; the votes, the graph term and the sweeps here are ours.

Measured on the shared meshes at 1 % noise (docs/normals.md); the constants were set on the cow,
fandisk and bunny at 10K and 50K points of that benchmark, the others not looked at, and the mean
outward fraction over its 10 rows stayed within 0.9874-0.9882 for 4 or 8 spreads, pixels of 0.25 or
0.5, and 32 or 128 views. An open surface is seen from both sides, so its votes cancel: on a noisy
terrain sheet this left 57 % of the normals up and 43 % down (a one-off run); orient it by a viewpoint.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

VIEWS = 64
# pixel side over the median distance to the k-th neighbour (about 0.8 point spacings on a surface)
PIXEL_SCALE = 0.35
# depth tolerance over the median spread of the neighbourhoods along their normals (the noise)
DEPTH_SPREADS = 6.0
# an image of more than this many pixels per point gets coarser pixels (a long thin cloud)
MAX_PIXELS_PER_POINT = 16
# share of the points left out of each end of the image box on each axis (far outliers), and the box's margin
OUTLIER_SHARE = 1e-3
BOX_MARGIN = 0.05
# at most; they stop once no point's field opposes its sign (0-14 sweeps turned points on the 10 clouds of
# benchmarks/normals.py)
SWEEPS = 50


def visibility_signs(points: torch.Tensor, normals: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """The signs (L,) that turn one cloud's normals outward, by the module's rule.

    Args:
        points: (L, D) the cloud, D = 2 or 3.
        normals: (L, D) its unit normals, any signs.
        idx: (L, k) each point's k nearest, itself first, as :func:`rpca_torch.knn` gives them (-1: none).

    Returns:
        (L,) +1 or -1, float64.
    """
    normals = normals.double()
    return outward_signs(normals, idx, visibility_votes(points, normals, idx))


def outward_signs(normals: torch.Tensor, idx: torch.Tensor, vote: torch.Tensor) -> torch.Tensor:
    """:func:`visibility_signs` from the votes (L,) of :func:`visibility_votes`, for normals (L, D) and idx (L, k)."""
    return _swept(normals.double(), idx[:, 1:], vote)


def visibility_votes(points: torch.Tensor, normals: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """The votes (L,), float64: v_i = n_i . (the mean of the directions point i is seen along).

    Arguments as :func:`visibility_signs`'. Large on a closed surface (on a noisy sphere the median of
    |v| is 0.78), near 0 on an open one, which the views see from both sides (a noisy plane: 0.09).
    """
    points, normals = points.double(), normals.double()
    valid = idx >= 0
    neighbours = points[idx.clamp(min=0)]  # (L, k, D)
    kth = (neighbours[:, -1] - points).norm(dim=-1)[valid[:, -1]]
    pixel = PIXEL_SCALE * float(kth.median()) if kth.numel() else 0.0
    tolerance = DEPTH_SPREADS * _spread(neighbours, valid, normals)
    seen_sum, seen_count = _views(points, pixel, max(tolerance, pixel))
    return (normals * seen_sum).sum(-1) / seen_count.clamp(min=1)


def _spread(neighbours: torch.Tensor, valid: torch.Tensor, normals: torch.Tensor) -> float:
    """Median over points of the std of their neighbours (L, k, D) along their normals (L, D)."""
    count = valid.sum(-1, keepdim=True).clamp(min=1)
    centre = (neighbours * valid[..., None]).sum(1) / count
    height = ((neighbours - centre[:, None]) * normals[:, None]).sum(-1) * valid
    return float((height.square().sum(-1) / count[:, 0]).sqrt().median())


def view_directions(count: int, dim: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """(count, dim) unit directions spread evenly: a Fibonacci sphere for dim 3, equal angles for dim 2."""
    step = torch.arange(count, dtype=dtype) + 0.5
    if dim == 2:
        angle = 2 * math.pi * step / count
        return torch.stack([angle.cos(), angle.sin()], 1)
    z = 1 - 2 * step / count
    ring = (1 - z * z).sqrt()
    angle = math.pi * (3 - math.sqrt(5)) * step
    return torch.stack([ring * angle.cos(), ring * angle.sin(), z], 1)


def _image_axes(direction: torch.Tensor) -> torch.Tensor:
    """(D - 1, D) unit axes of the image plane across direction (D,)."""
    if len(direction) == 2:
        return torch.stack([-direction[1], direction[0]])[None]
    helper = torch.zeros_like(direction)
    helper[direction.abs().argmin()] = 1.0
    first = torch.linalg.cross(direction, helper)
    first = first / first.norm()
    return torch.stack([first, torch.linalg.cross(direction, first)])


def _views(points: torch.Tensor, pixel: float, tolerance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Sum (L, D) of the directions each point of points (L, D) is seen along, and their count (L,).

    The images span the box of the points without the OUTLIER_SHARE most extreme at either end of
    each axis, widened by BOX_MARGIN of its width: a few far outliers neither stretch the pixels nor
    hide anything, and a point outside that box counts as seen along every direction.
    """
    length, dim = points.shape
    low, high = _robust_box(points)
    inside = ((points >= low) & (points <= high)).all(-1)
    imaged = points[inside]
    directions = view_directions(VIEWS, dim).to(points.device)
    seen_sum, seen_count = torch.zeros_like(points), torch.zeros(length, dtype=points.dtype, device=points.device)
    for direction in directions:
        seen = torch.ones(length, dtype=points.dtype, device=points.device)
        seen[inside] = _seen_along(imaged, direction, pixel, tolerance)
        seen_sum += seen[:, None] * direction
        seen_count += seen
    return seen_sum, seen_count


def _robust_box(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower and upper corners (D,) of the box of points (L, D) that :func:`_views` images."""
    length = len(points)
    cut = int(OUTLIER_SHARE * length)
    low, high = points.kthvalue(cut + 1, dim=0).values, points.kthvalue(length - cut, dim=0).values
    margin = BOX_MARGIN * (high - low)
    return low - margin, high + margin


def _seen_along(points: torch.Tensor, direction: torch.Tensor, pixel: float, tolerance: float) -> torch.Tensor:
    """(L,) whether each point of points (L, D) is seen from far along direction (D,), as a float."""
    depth = points @ direction  # larger is nearer the viewer
    across = points @ _image_axes(direction).T  # (L, D - 1)
    across = across - across.amin(0)
    extent = across.amax(0)
    coarsest = (float(extent.prod()) / (MAX_PIXELS_PER_POINT * len(points))) ** (1 / len(extent))
    side = max(pixel, coarsest)
    if side <= 0:  # every point on one line along the direction: the nearest is seen
        return (depth >= depth.max() - tolerance).to(points.dtype)
    cell = (across / side).long()  # (L, D - 1)
    shape = (cell.amax(0) + 1).tolist()
    flat = cell[:, 0] * shape[1] + cell[:, 1] if len(shape) == 2 else cell[:, 0]
    image = torch.full((math.prod(shape),), -torch.inf, dtype=points.dtype, device=points.device)
    image = image.scatter_reduce(0, flat, depth, "amax").view(1, 1, *shape)
    pool = F.max_pool2d if len(shape) == 2 else F.max_pool1d
    front = pool(image, 3, 1, 1).view(-1)  # the nearest depth over each pixel and its neighbours
    return (depth >= front[flat] - tolerance).to(points.dtype)


def _swept(normals: torch.Tensor, others: torch.Tensor, vote: torch.Tensor) -> torch.Tensor:
    """Signs (L,) from the votes (L,) and the agreement of normals (L, D) over the graph others (L, k - 1).

    Each sweep turns the points whose field opposes their sign, except those with an opposed neighbour
    more strongly opposed (or as strongly, and first in order): turned all at once, two neighbours could
    swap signs for ever, while the most strongly opposed point always turns.
    """
    valid = others >= 0
    others = others.clamp(min=0)
    agreement = (normals[:, None] * normals[others]).sum(-1) * valid  # (L, k - 1)
    prior = others.shape[1] * vote
    signs = torch.where(vote >= 0, 1.0, -1.0).to(normals.dtype)
    order = torch.arange(len(signs), device=signs.device)
    for _ in range(SWEEPS):
        opposition = -((agreement * signs[others]).sum(-1) + prior) * signs  # > 0: the field opposes the sign
        opposed = opposition > 0
        if not bool(opposed.any()):
            break
        stronger = (opposition[others] > opposition[:, None]) | (
            (opposition[others] == opposition[:, None]) & (others < order[:, None])
        )
        turned = opposed & ~(opposed[others] & valid & stronger).any(-1)
        signs = torch.where(turned, -signs, signs)
    return signs
