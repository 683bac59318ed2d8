"""k="auto": the pieces that choose each cloud's neighbourhood size and passes from its own data.

No clean surface is at hand, so the error of a setting is estimated by recorruption (Pang, Zheng,
Quan and Wang, "Recorrupted-to-Recorrupted: Unsupervised Deep Learning for Image Denoising",
CVPR 2021). For Gaussian noise of standard deviation sigma, y1 = y + alpha z and y2 = y - z / alpha
with z ~ N(0, sigma^2 I) carry independent noises, so for any filter f, with n the normals f gives
y1 (a function of y1 alone) and x the clean points,

    E (n . (f(y1) - y2))^2 = E (n . (f(y1) - x))^2 + sigma^2 (1 + 1 / alpha^2):

the mean squared normal residual of the filtered y1 against y2 ranks settings as their error
against the clean points would (for the noise sigma sqrt(1 + alpha^2)). It needs no derivative of
f (whose neighbourhoods make it discontinuous) and no constant fitted to shapes; it needs sigma
(:func:`noise_sigma`), and it assumes the noise is independent from point to point.

:mod:`rpca_torch.auto` runs the candidates; this module holds the estimates.
"""

from __future__ import annotations

import math

import torch

from .adaptive import MAD_TO_SIGMA
from .neighbors import knn_points
from .visibility import outward_signs, visibility_votes

# The sizes tried for the noise estimate, the neighbourhood radius it needs (in noise sigmas) and
# the points it queries per cloud.
NOISE_SIZES = (8, 12, 16, 24, 32, 48, 64, 96, 128)
NOISE_RADIUS = 4.0
NOISE_QUERIES = 4096
# The first search's width; an estimate that needs more searches again, NOISE_SIZES[-1] wide. In
# RPCANet's passes on 6 of the quality benchmark's 5K clouds (PU-Net's, at 1 and 3 %), 88 of 117
# estimates stopped at the first size (8); a 128-wide search of 5000 points took 4.5x a 16-wide one.
NOISE_FIRST_SEARCH = 16
# sided_noise_sigma: the radius its normals' neighbourhoods reach, in sigmas, and its rounds at most; a
# cloud is taken for an open surface, and estimated by noise_sigma, when fewer than SIDE_VOTED_SHARE of its
# points have a visibility vote of at least SIDE_VOTE (closed shapes of benchmarks/quality.py measured whole:
# 0.42-1.00; noisy open planes of 5K and 20K points at 1-3 %: 0.06-0.48).
SIDE_RADIUS = 2.0
SIDE_ROUNDS = 3
SIDE_VOTE = 0.25
SIDE_VOTED_SHARE = 0.25
# Recorruption: alpha, the draws averaged and the seed of the first draw: fixed, so the choice is
# deterministic and the same on every device, and not a small number, which test data is often
# drawn with (a draw equal to the data's own noise would make the two halves dependent).
RECORRUPTION_ALPHA = 0.5
RECORRUPTION_DRAWS = 2
RECORRUPTION_SEED = 2_021_061_937
# Clouds of more points are measured on a crop: CROP_PATCHES patches of CROP_PATCH_POINTS nearest
# points around seed points, the error counted on each patch's nearest quarter only (their
# neighbourhoods, and their neighbours', lie inside the patch).
CROP_PATCHES = 8
CROP_PATCH_POINTS = 4096
CROP_CORE_SHARE = 4


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def noise_sigma(points: torch.Tensor) -> torch.Tensor:
    """The noise's standard deviation (0-dim) of one cloud, from pairs of tangential neighbours.

    Args:
        points: (N, D) one cloud; N >= D + 1 (otherwise 0 is returned).

    For a sample of points, the height along the PCA normal of each point's k nearest of the
    point nearest to it in the tangent plane: the pair's height difference has variance 2 sigma^2
    plus a curvature term that shrinks with their distance, and, unlike a point's distance to its
    own fitted plane, it is not pulled down by the fit. k is the smallest of NOISE_SIZES whose
    median radius is at least NOISE_RADIUS sigma: in smaller balls the neighbours are chosen by
    their heights too (the search prefers points at the query's own height) and sigma comes out
    low, most where the noise exceeds the point spacing. On Poisson-disk samples of the benchmark
    meshes (unit sphere, 10K and 50K points, sigma 1-3 %) it gives 0.87-1.11 sigma; on sparse clouds
    with thin parts it is high (5K points of PU-Net's casting at 2 %: 1.9 sigma):
    :func:`sided_noise_sigma` keeps the pairs to one side.
    """
    return _tangential_pairs(points)[0]


def _tangential_pairs(points: torch.Tensor):
    """:func:`noise_sigma` (0-dim) of points (N, D), the size it settled at (0: too few points), and its search.

    The search of its queries is returned where it reached the widest size (a :class:`rpca_torch.neighbors.KNN`,
    as :func:`sided_noise_sigma` asks for), else None.
    """
    count, dim = points.shape
    if count <= dim:
        return points.new_zeros(()), 0, None
    queries = _noise_queries(points)
    widest = min(NOISE_SIZES[-1], count)
    searched = 0
    for size in [s for s in NOISE_SIZES if s < widest] + [widest]:
        if size > searched:  # most clouds stop at the first sizes: search wide only when they do not
            searched = min(NOISE_FIRST_SEARCH, widest) if searched == 0 else widest
            found = knn_points(points[queries][None], points[None], K=searched, return_nn=True)
            offsets = found.knn[0] - points[queries][:, None]  # (S, K, D); slot 0 the query itself
            radius = found.dists[0].sqrt()
        sigma = _pair_sigma(offsets[:, :size])
        if radius[:, size - 1].median() >= NOISE_RADIUS * sigma:
            break
    return sigma, size, found if searched == widest else None


def _noise_queries(points: torch.Tensor) -> torch.Tensor:
    """The (S,) rows of points (N, D) the noise estimates measure: NOISE_QUERIES of them, drawn from a fixed seed."""
    return torch.randperm(len(points), generator=_generator(RECORRUPTION_SEED))[:NOISE_QUERIES].to(points.device)


def _pair_sigma(local: torch.Tensor, same_side: torch.Tensor | None = None) -> torch.Tensor:
    """Sigma (0-dim) from each query's pair of tangential neighbours (:func:`noise_sigma`).

    Args:
        local: (S, K, D) each query's K nearest, relative to it; slot 0 the query itself.
        same_side: (S, K) bool, the neighbours that may fit the plane and pair with the query
            (slot 0 True); None: all.
    """
    if same_side is None:
        centred = local - local.mean(1, keepdim=True)
    else:
        keep = same_side.to(local.dtype)[..., None]
        centred = (local - (local * keep).sum(1, keepdim=True) / keep.sum(1, keepdim=True)) * keep
    normal = torch.linalg.eigh(centred.transpose(1, 2) @ centred).eigenvectors[..., 0]  # (S, D)
    height = (local * normal[:, None]).sum(-1)  # (S, K)
    tangential = (local.square().sum(-1) - height.square()).clamp_min(0)
    if same_side is not None:
        tangential = tangential.masked_fill(~same_side, math.inf)
    tangential[:, 0] = math.inf
    pair = height.gather(1, tangential.argmin(1, keepdim=True))
    return MAD_TO_SIGMA * pair.abs().median() / math.sqrt(2)


def sided_noise_sigma(points: torch.Tensor) -> torch.Tensor:
    """:func:`noise_sigma` (0-dim) of one cloud with each pair kept to one side of a thin part.

    Args:
        points: (N, D) one cloud, D = 2 or 3 (other D: :func:`noise_sigma`); N >= D + 1.

    Where the noise ball of :func:`noise_sigma` reaches across a thin part (a wall, a leg, a chair's
    slat), the plane is fitted to both sides and many pairs join a point to the other side, so sigma
    comes out high, and k="auto" then smooths the part away. Here each point has a normal turned
    outward by :func:`rpca_torch.visibility.visibility_signs`, which gives a thin part's two sides
    opposite normals; at :func:`noise_sigma`'s neighbourhood size, only the neighbours whose normal
    agrees with the query's fit its plane and may pair with it. The normals come from the smallest
    of NOISE_SIZES whose median radius reaches SIDE_RADIUS sigma (in smaller balls they are mostly
    noise), sigma being the last estimate, for up to SIDE_ROUNDS rounds or until that size repeats.
    On the quality benchmark's 30 PU-Net clouds (5K points, 1-3 %) sigma^ / sigma spans 0.79-1.40
    (noise_sigma: 0.82-1.91; casting at 2 %: 1.40 against 1.91, chair at 1 %: 1.09 against 1.40); on
    its 15 mesh samples of 10K points 0.84-1.08 (0.85-1.13). Where the views see a surface from both
    sides the signs follow the noise and the estimate runs low (noisy open planes: 0.66-0.80; the open
    patches of a larger cloud's crop: down to 0.74, against noise_sigma's 0.85-0.98 and 0.88), so a
    cloud with fewer than SIDE_VOTED_SHARE of its points voted SIDE_VOTE or more gets noise_sigma, and
    k="auto" uses this estimate on whole clouds only.
    """
    dim = points.shape[-1]
    plain, size, found = _tangential_pairs(points)
    if dim not in (2, 3) or size == 0 or float(plain) == 0:
        return plain
    sigma = plain
    queries = _noise_queries(points)
    widest = min(NOISE_SIZES[-1], len(points))
    if found is None:  # noise_sigma stopped within its first search
        found = knn_points(points[queries][None], points[None], K=widest, return_nn=True)
    local = found.knn[0] - points[queries][:, None]  # (S, widest, D)
    radii = found.dists[0].sqrt().median(0).values  # (widest,)
    sizes = [s for s in NOISE_SIZES if s < widest] + [widest]
    last_size = None
    for _ in range(SIDE_ROUNDS):
        reaching = [s for s in sizes if radii[s - 1] >= SIDE_RADIUS * sigma]
        normal_size = reaching[0] if reaching else sizes[-1]
        if normal_size == last_size:
            break
        last_size = normal_size
        normals, voted = _outward_normals(points, normal_size)
        if voted < SIDE_VOTED_SHARE:  # an open surface, seen from both sides
            return plain
        same_side = (normals[found.idx[0]] * normals[queries][:, None]).sum(-1) > 0  # (S, widest)
        sigma = _pair_sigma(local[:, :size], same_side[:, :size])
    return sigma


def _outward_normals(points: torch.Tensor, size: int) -> tuple[torch.Tensor, float]:
    """Normals (N, D) of points (N, D), D = 2 or 3, by plain PCA of their ``size`` nearest, turned outward.

    Also the share of the points whose vote (:func:`rpca_torch.visibility.visibility_votes`) is at least
    SIDE_VOTE in size: where it is low the views saw the surface from both sides.
    """
    idx = knn_points(points[None], points[None], K=size).idx[0]  # (N, size), itself first
    local = points[idx] - points[idx].mean(1, keepdim=True)
    normals = torch.linalg.eigh(local.transpose(1, 2) @ local).eigenvectors[..., 0]
    vote = visibility_votes(points, normals, idx)
    signs = outward_signs(normals, idx, vote)
    return normals * signs.to(normals.dtype)[:, None], float((vote.abs() >= SIDE_VOTE).double().mean())


def median_radii(points: torch.Tensor, sizes: tuple[int, ...]) -> torch.Tensor:
    """Per size (len(sizes),), the median over NOISE_QUERIES sampled points of the distance to their k-th nearest.

    Args:
        points: (N, D) one cloud; a size above N is measured at N (0 for an empty cloud).
        sizes: the neighbourhood sizes k, ascending, each counting the point itself.
    """
    count = len(points)
    if count == 0:
        return points.new_zeros(len(sizes))
    queries = _noise_queries(points)
    widest = min(sizes[-1], count)
    radius = knn_points(points[queries][None], points[None], K=widest).dists[0].sqrt()  # (Q, widest)
    return torch.stack([radius[:, min(k, widest) - 1].median() for k in sizes])


def crop(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where to measure a cloud's error: the rows of its crop and which of them count.

    Args:
        points: (N, D) one cloud.

    Returns:
        index (C,) of the crop's points in ``points`` (every point for clouds of up to
        CROP_PATCHES x CROP_PATCH_POINTS points) and core (C,) bool, the points whose error counts.
    """
    count = len(points)
    if count <= CROP_PATCHES * CROP_PATCH_POINTS:
        every = torch.arange(count, device=points.device)
        return every, torch.ones(count, dtype=torch.bool, device=points.device)
    seeds = torch.randperm(count, generator=_generator(RECORRUPTION_SEED))[:CROP_PATCHES].to(points.device)
    patches = knn_points(points[seeds][None], points[None], K=CROP_PATCH_POINTS).idx[0]  # (P, PP)
    index, inverse = torch.unique(patches.reshape(-1), return_inverse=True)
    core = torch.zeros(len(index), dtype=torch.bool, device=points.device)
    core[inverse.view(patches.shape)[:, : CROP_PATCH_POINTS // CROP_CORE_SHARE].reshape(-1)] = True
    return index, core


def recorrupted(
    x: torch.Tensor, lengths: torch.Tensor, sigma: torch.Tensor, draw: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The pair (y1, y2), each (B, N, D), of one recorruption draw of the padded batch x (B, N, D).

    Args:
        x: (B, N, D) padded clouds; rows past a cloud's length stay as they are.
        lengths: (B,) real points per cloud.
        sigma: (B,) each cloud's noise.
        draw: which draw; each cloud's numbers depend on it and on the cloud's length only (not on
            the batch around it), drawn on the CPU in float64 and then moved: the same on every device.
    """
    z = torch.zeros_like(x)
    for b, count in enumerate(lengths.tolist()):
        normal = torch.randn(count, x.shape[-1], generator=_generator(RECORRUPTION_SEED + draw), dtype=torch.float64)
        z[b, :count] = normal.to(x.device, x.dtype) * sigma[b]
    return x + RECORRUPTION_ALPHA * z, x - z / RECORRUPTION_ALPHA


def identity_error(sigma: torch.Tensor) -> torch.Tensor:
    """The expected recorrupted error (same shape as sigma) of a filter that leaves the cloud as it is.

    n . (y1 - y2) = (alpha + 1 / alpha) n . z for any unit n, so (alpha + 1 / alpha)^2 sigma^2.
    """
    return (RECORRUPTION_ALPHA + 1 / RECORRUPTION_ALPHA) ** 2 * sigma.square()


def normal_residual(points: torch.Tensor, normals: torch.Tensor, target: torch.Tensor, counted: torch.Tensor):
    """Per cloud (B,), the mean of (n . (p - t))^2 over its counted rows; NaN for a cloud without any.

    Args:
        points: (B, N, D) filtered points (f(y1)).
        normals: (B, N, D) their normals.
        target: (B, N, D) the other half of the draw (y2).
        counted: (B, N) bool, the rows whose error counts.
    """
    squared = ((points - target) * normals).sum(-1).square()
    total = torch.where(counted, squared, 0.0).sum(1)
    return total / counted.sum(1)
