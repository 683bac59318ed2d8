"""Sharp edges: how much each method rounds them (issue 12; writes docs/edges.md, edges.json, edges.png).

    python benchmarks/edges.py [--quick]

Shapes with exact sharp edges: the cube of the paper's Figure 5 and a regular octahedron (built
here, 12 and 8 triangles), fandisk and Icosahedron (../shared/data/meshes), each normalised to the
unit sphere, 20K Poisson-disk samples, Gaussian noise of 1 % and 2 % of the radius; and the
Pointfilter CAD clouds (cube_uniform_100K, fandisk_100K, ../shared/data/pointfilter) with their own
noisy versions (sigma 0.5 % of the bounding-box diagonal). The edge set of a mesh: every edge where
two triangles meet at more than 30 degrees (rpca_torch.metrics.sharp_edges); of a Pointfilter
cloud: the clean points that have a clean neighbour within the band whose PCA normal differs from
their own by more than 30 degrees. A point is near an edge when its clean position lies within 3
point spacings (3 x the median nearest-neighbour distance of the clean points) of one.

Metrics, x 1e4 where squared: the mean squared distance to the true surface (the mesh; for a
Pointfilter cloud the tangent plane of the nearest clean point) over all points and over the
near-edge points; the share of near-edge points that end within one noise sigma of the surface;
the mean unoriented normal error (degrees) near edges and on faces, against the true normal at the
clean position and (near edges) at the surface point nearest the output, for the methods that
return normals. The targets table adds two bounds for the clean-position target: the error, at the
clean positions, of the true normal at the surface point nearest each output point (what normals
that agree with the output positions can reach), and that of the true normal at the surface point
nearest each noisy input point (about what even an estimator that knew the surface could reach:
under isotropic Gaussian noise the nearest face is, up to the faces' extent, the likeliest to hold
the clean position, and the expected angle error of a normal between two faces' normals is linear
in where it lies between them, so taking the likelier face's is best).

Methods at the settings that need no ground truth: rpca_torch at the paper's defaults (k = 16),
plain PCA projection (k = 16), preset("auto"), preset("sharp"); CGAL jet_smooth_point_set
(k = 24) and bilateral_smooth_point_set (k = 120, sharpness 25 degrees, 3 runs), PCL
MovingLeastSquares at its tutorial's radius (the settings of benchmarks/quality.py, from the
peers' own examples). The oracle table beside it gives each method with a k the k that minimises
its near-edge error on a second noise draw, scored against the truth.

Writes a doc: docs/edges.md, .json and .png (`make docs`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from _common import DATA, ROOT, method_style
from baselines import PCLWorker, cgal_available, cgal_bilateral_smooth, cgal_jet_smooth
from quality import CGAL_BILATERAL_K, CGAL_JET_K, pca_normals, pcl_tutorial, pointfilter_clouds
from scipy.spatial import cKDTree

from rpca_torch import RPCADenoiser
from rpca_torch.data.mesh import Mesh, load_mesh, normalise_mesh, sample_mesh
from rpca_torch.metrics import distance_to_segments, sharp_edges

BAND_SPACINGS = 3
EDGE_ANGLE = 30.0
K_GRID = (12, 16, 24, 32, 48, 64, 96)
BILATERAL_K_GRID = (24, 48, 120)
PAPER, PCA, AUTO, SHARP = (
    "rpca_torch, paper defaults",
    "plain PCA projection",
    "rpca_torch, preset('auto')",
    "rpca_torch, preset('sharp')",
)
JET, BILATERAL, MLS = (
    "CGAL jet_smooth_point_set",
    "CGAL bilateral_smooth_point_set",
    "PCL MovingLeastSquares (tutorial radius)",
)
# docs/edges.png: per shape, the axis its slab is cut across and the direction, in the other two
# axes, of the corner of the slab's outline that the picture zooms on.
SLICES = {"cube": (0, (1, 1)), "fandisk": (0, (-1, 1))}


def cube_mesh() -> Mesh:
    corners = torch.tensor(
        [[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)], dtype=torch.float64
    )
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = torch.tensor([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], dtype=torch.long)
    return Mesh(corners, faces)


def octahedron_mesh() -> Mesh:
    vertices = torch.tensor(
        [[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]], dtype=torch.float64
    )
    faces = torch.tensor([[a, b, c] for a in (0, 1) for b in (2, 3) for c in (4, 5)], dtype=torch.long)
    return Mesh(vertices, faces)


class Case:
    """One noisy cloud with its truth: clean (N, 3), noisy and validation draws, near (N,) bool,
    the surface distance and the true normals (at the clean points, and nearest any points)."""

    def __init__(
        self,
        shape: str,
        sigma: float,
        clean: np.ndarray,
        noisy: np.ndarray,
        validation: np.ndarray,
        normals: np.ndarray,
        near: np.ndarray,
        spacing: float,
        surface,
    ) -> None:
        self.shape, self.sigma, self.clean, self.noisy, self.validation = shape, sigma, clean, noisy, validation
        self.normals, self.near, self.spacing, self.surface = normals, near, spacing, surface
        # What knowing the surface allows at the clean positions: the true normal nearest each noisy point.
        self.input_bound = float(angle_error(surface(noisy)[1], normals)[near].mean())


def mesh_surface(mesh: Mesh):
    """points (N, 3) -> their distances (N,) to the mesh and the normals (N, 3) of the nearest faces."""
    import point_cloud_utils as pcu

    vertices, faces = mesh.vertices.numpy(), mesh.faces.numpy().astype(np.int32)
    face_normals = np.cross(
        vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    )
    face_normals /= np.linalg.norm(face_normals, axis=1, keepdims=True)

    def surface(points: np.ndarray):
        distance, face, _ = pcu.closest_points_on_mesh(points, vertices, faces)
        return distance, face_normals[face]

    return surface


def cloud_surface(clean: np.ndarray, normals: np.ndarray):
    """The same for a dense clean cloud: the distance to the nearest clean point's tangent plane."""
    tree = cKDTree(clean)

    def surface(points: np.ndarray):
        _, nearest = tree.query(points, workers=-1)
        return np.abs(((points - clean[nearest]) * normals[nearest]).sum(1)), normals[nearest]

    return surface


def spacing_of(clean: np.ndarray) -> float:
    return float(np.median(cKDTree(clean).query(clean, k=2)[0][:, 1]))


def mesh_cases(quick: bool):
    meshes = (
        {"cube": cube_mesh()}
        if quick
        else {
            "cube": cube_mesh(),
            "octahedron": octahedron_mesh(),
            **{name.split(".")[0]: load_mesh(DATA / "meshes" / name) for name in ("fandisk.obj", "Icosahedron.off")},
        }
    )
    for shape, mesh in meshes.items():
        mesh = normalise_mesh(mesh)
        clean, normals = (t.numpy() for t in sample_mesh(mesh, 20_000, method="poisson", seed=0))
        spacing = spacing_of(clean)
        near = (
            distance_to_segments(torch.as_tensor(clean), sharp_edges(mesh.vertices, mesh.faces, EDGE_ANGLE)).numpy()
            < BAND_SPACINGS * spacing
        )
        for sigma in (0.01,) if quick else (0.01, 0.02):
            noisy, validation = (
                clean + sigma * np.random.default_rng(seed).standard_normal(clean.shape) for seed in (1, 2)
            )
            yield Case(shape, sigma, clean, noisy, validation, normals, near, spacing, mesh_surface(mesh))


def pointfilter_cases():
    for name, clean, noisy, sigma in pointfilter_clouds():
        normals = pca_normals(clean)
        spacing = spacing_of(clean)
        tree = cKDTree(clean)
        near = np.zeros(len(clean), dtype=bool)
        for i, nb in enumerate(tree.query_ball_point(clean, BAND_SPACINGS * spacing, workers=-1)):
            near[i] = np.abs(normals[nb] @ normals[i]).min() < np.cos(np.radians(EDGE_ANGLE))
        validation = clean + sigma * np.random.default_rng(2).standard_normal(clean.shape)
        yield Case(
            f"Pointfilter {name}",
            sigma,
            clean,
            noisy,
            validation,
            normals,
            near,
            spacing,
            cloud_surface(clean, normals),
        )


def ours(make):
    """A method from ``make(k)`` -> RPCADenoiser (k None: the module's own rule)."""

    def run(points: np.ndarray, k=None):
        module = make(k)
        module.return_normals = True
        with torch.no_grad():
            res = module(torch.as_tensor(points, dtype=torch.float32))
        return res.points.double().numpy(), res.normals.double().numpy()

    return run


def peer(fn):
    return lambda points, k: (fn(points, k), None)


def methods(pcl: PCLWorker) -> dict:
    """name -> (run(points, k), the no-ground-truth k (None: the method's own rule), the oracle's k grid)."""
    table = {
        PAPER: (ours(lambda k: RPCADenoiser(k=k)), 16, K_GRID),
        PCA: (ours(lambda k: RPCADenoiser(k=k, weighting="uniform", shift=False, bias_correction=False)), 16, K_GRID),
        AUTO: (ours(lambda k: RPCADenoiser.preset("auto", **({} if k is None else {"k": k}))), None, K_GRID),
        SHARP: (ours(lambda k: RPCADenoiser.preset("sharp", **({} if k is None else {"k": k}))), None, K_GRID),
    }
    if cgal_available():
        table[JET] = (peer(cgal_jet_smooth), CGAL_JET_K, K_GRID)
        table[BILATERAL] = (peer(cgal_bilateral_smooth), CGAL_BILATERAL_K, BILATERAL_K_GRID)
    if pcl.available:
        mls = pcl_tutorial(pcl)
        table[MLS] = (lambda points, k: (mls(points, k), None), None, ())
    return table


def angle_error(estimated: np.ndarray, true: np.ndarray) -> np.ndarray:
    cos = np.abs((estimated * true).sum(1)) / np.maximum(
        np.linalg.norm(estimated, axis=1) * np.linalg.norm(true, axis=1), 1e-30
    )
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def score(case: Case, out: np.ndarray, estimated) -> dict:
    distance, nearest_normals = case.surface(out)
    row = dict(all=float(np.mean(distance**2)) * 1e4)
    if len(out) == len(case.clean):  # PCL may drop points: then there is no per-point correspondence
        near = case.near
        row.update(edge=float(np.mean(distance[near] ** 2)) * 1e4, within=float(np.mean(distance[near] <= case.sigma)))
        # What the output positions allow at the clean position: the true normal where each output point projects.
        row.update(
            normal_edge_bound=float(angle_error(nearest_normals, case.normals)[near].mean()),
            normal_edge_input_bound=case.input_bound,
        )
        if estimated is not None:
            at_clean = angle_error(estimated, case.normals)
            row.update(
                normal_edge=float(at_clean[near].mean()),
                normal_face=float(at_clean[~near].mean()),
                normal_edge_nearest=float(angle_error(estimated, nearest_normals)[near].mean()),
            )
    return row


def oracle_k(case: Case, run, grid) -> int:
    """The k of ``grid`` with the least near-edge error on the validation draw (needs the truth)."""
    return min(grid, key=lambda k: score(case, *run(case.validation, k)).get("edge", np.inf))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the cube only, 1 %% noise, no oracle table")
    parser.add_argument("--figure-only", action="store_true", help="redraw docs/edges.png only (a minute)")
    parser.add_argument(
        "--render-only", action="store_true", help="rewrite docs/edges.md from the rows of its .json, running nothing"
    )
    parser.add_argument(
        "--rerun",
        nargs="+",
        metavar="METHOD",
        help="run only these methods' no-ground-truth rows again, keeping every other row from OUTPUT's .json",
    )
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "edges.md")
    args = parser.parse_args()
    pcl = PCLWorker()
    table = methods(pcl)
    cases = list(mesh_cases(args.quick)) + ([] if args.quick or args.figure_only else list(pointfilter_cases()))
    if args.render_only:
        rows, seconds = json.loads(args.output.with_suffix(".json").read_text()), None
    elif args.rerun:
        rows, seconds = rerun_rows(json.loads(args.output.with_suffix(".json").read_text()), cases, table, args.rerun)
        args.output.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    elif not args.figure_only:
        start = time.perf_counter()
        rows = [row for case in cases for row in case_rows(case, table, oracle=not args.quick, started=start)]
        seconds = time.perf_counter() - start
        args.output.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    if not args.figure_only:
        args.output.write_text(render(rows, cases, args, seconds))
        print(args.output.read_text())
    pcl.close()
    if args.render_only:
        return
    plot([c for c in cases if c.shape in SLICES and c.sigma == 0.01], table, args.output.with_suffix(".png"))


def rerun_rows(rows: list, cases: list, table: dict, names: list) -> tuple[list, None]:
    """``rows`` with the no-ground-truth rows of the methods ``names`` run again on every case, in place."""
    unknown = set(names) - set(table)
    if unknown:
        raise SystemExit(f"--rerun: no method {sorted(unknown)}; the methods are {list(table)}")
    fresh = {}
    start = time.perf_counter()
    for case in cases:
        for name in names:
            run, default_k, _ = table[name]
            began = time.perf_counter()
            out = run(case.noisy, default_k)
            seconds = time.perf_counter() - began
            fresh[(case.shape, case.sigma, name)] = dict(
                shape=case.shape,
                sigma=case.sigma,
                method=name,
                table="defaults",
                k=default_k,
                seconds=seconds,
                **score(case, *out),
            )
        print(f"{case.shape} {case.sigma:.2%} done at {time.perf_counter() - start:.0f} s", flush=True)
    replaced = [fresh.get((r["shape"], r["sigma"], r["method"]), r) if r["table"] == "defaults" else r for r in rows]
    return replaced, None


def case_rows(case: Case, table: dict, oracle: bool, started: float) -> list:
    """The rows of every method on ``case``: at its no-ground-truth setting and, with ``oracle``, at its oracle k."""

    def row(name, run, which, k):
        start = time.perf_counter()
        out = run(case.noisy, k)
        seconds = time.perf_counter() - start
        return dict(
            shape=case.shape, sigma=case.sigma, method=name, table=which, k=k, seconds=seconds, **score(case, *out)
        )

    rows = []
    for name, (run, default_k, grid) in table.items():
        rows.append(row(name, run, "defaults", default_k))
        if oracle and grid:
            rows.append(row(name, run, "oracle", oracle_k(case, run, grid)))
    print(f"{case.shape} {case.sigma:.2%} done at {time.perf_counter() - started:.0f} s", flush=True)
    return rows


DESIGN = (
    """## preset("sharp"): what it does and where its ideas come from

`RPCADenoiser.preset("sharp")` is `k="auto"` (the recorruption estimate of docs/auto_k.md), `iterations=2` and
`sharpness_angle=20`. Each pass keeps the paper's robust fit (steps 1-3: the 1/d weights, the weighted
covariance, the smallest eigenvector) and its bias correction (step 6); steps 4-5, which project p onto one
plane through the plain mean of a neighbourhood that may straddle an edge, give way to:

1. Bilateral filtering of the normals, 4 rounds over the pass's neighbourhood: n_i <- the unit sum of
   w_ij s_ij n_j (s_ij orients n_j like n_i). The normal kernel psi = exp(-((1 - |n_i . n_j|) / (1 - cos 20 deg))^2)
   is the one in CGAL's `bilateral_smooth_point_set` (Huang et al., "Edge-aware point set resampling",
   2013), made sign-blind because our normals are unoriented; CGAL has a spatial Gaussian too, we weight
   the k nearest alike. Filtering the normals before moving the points is the two-step scheme of bilateral
   normal filtering for meshes (Zheng et al. 2011).
2. p <- p + sum_j w_ij ((p_j - p) . n_j) n_j / sum_j w_ij over the 64 nearest neighbours: each neighbour's
   own tangent plane pulls p onto it, the projection of Jones et al.'s feature-preserving mesh smoothing
   (2003). CGAL moves p by the weighted mean of the same offsets along p's own updated normal instead. With
   every n_j = n_i and w = 1 this is exactly the paper's eq. 6-9 (p projected onto the plane through the
   plain mean), so the variant is the paper's step with each neighbour keeping its own plane, and only the
   neighbours on p's side of an edge counting.
3. The weight w_ij = psi_ij rho_ij adds a residual kernel rho = exp(-((p_j - p) . n_j)^2 / (20^2 v_i)):
   planes that miss p by far more than the noise count little, the residual weight of robust implicit MLS
   (Oztireli et al. 2009). The noise variance v_i is the smallest residual variance (smallest eigenvalue)
   of the robust fits within 3 rings of neighbours of p, the most planar fit nearby: on a noiseless
   piecewise-planar cloud it is 0 everywhere, only planes exactly through p count, and the cloud comes
   back unchanged, edges and corners included (tests/test_sharp.py; with p's own fit's variance instead,
   points near an edge moved by up to 0.9 spacings).

Two passes matter: the second filters normals estimated on already-smoothed points (one pass at 2 % noise
is worse than preset('auto') on every shape we tried). The constants (20 degrees, 4 rounds, 64 planes, 20
sigmas over 3 rings, 2 passes) were set on 20K samples of the cube, the octahedron, fandisk, Icosahedron and the
bunny at 1, 2 and 3 % noise. 64 planes replaced 32 after the quality benchmark showed 32 losing to preset('auto') at
3 % on its 50K meshes (on the 20K set, 64 gives 16 % less error overall, up to 50 % more on the bunny and
Icosahedron at 1 %); the 3 rings and 20 sigmas replaced p's own fit and 10 sigmas to make the noiseless
cube and octahedron fixed points, for 1 % more error overall and 3 % less near edges on that set. The
Pointfilter and PU-Net clouds were not looked at for any of them.

The normals returned are re-estimated on the output points, once their positions are final: robust fits
(steps 1-3) of each point's 32 nearest; each point takes, of the fits of its 96 nearest, the one of least
v_j + 0.5 ((p - c_j) . n_j)^2 (the fit's residual variance plus p's squared distance to its plane), near an
edge a neighbour's fit lying wholly on p's face: the shifted-neighbourhood idea of Cao et al. ("Normal
estimation via shifted neighborhood for point cloud", J. Comput. Appl. Math. 2018), with that score of ours;
then the 4 rounds of bilateral filtering over the 32 nearest (normal kernel only). On the noisy input the
same choice favours planes tilted through the noise: used for the normals of every pass's position update
it gave 2.1 to 5.3 times the P2S over all points on the 20K cube, octahedron and fandisk (1.0 to 1.7 on
Icosahedron); in the passes after the first only, 0.50-0.97 times near the edges of the cube, octahedron and
Icosahedron but 1.0-1.15 on fandisk, and 1.1-1.4 times over all points on 10K bunny and cow samples at 3 %.
So it runs on the output only, and k="auto"'s trials still score with the last pass's normals (the points
are unchanged by it). Fits of 16, 24, 32, 48 and 64 points and 64, 96 or
128 candidates were tried on the four 20K mesh shapes at 1 and 2 %: larger is better on their flat faces and
worse on curved surfaces; 32 and 96 were kept. On the bunny (20K, not in this table) the normals err 12.9
degrees against the surface point nearest the output at 1 % noise (15.5 at 2 %), against 11.5 (15.4) for the
last pass's filtered normals that preset('sharp') returned before.
""".splitlines()
    + [""]
)

COLUMNS = (
    "| method | noise | k | P2S all | P2S near edges | near edges within sigma | normal error near edges | near "
    "edges, at the nearest surface point "
    "| on faces | time (s) |"
)


def render(rows, cases, args, seconds) -> str:
    cmd = "python benchmarks/edges.py" + (" --quick" if args.quick else "")
    took = f"{seconds / 60:.0f} min" if seconds is not None else "rows of its runs (--render-only, --rerun)"
    lines = [
        f"# Sharp edges (`{cmd}`, {took} on {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__})",
        "",
        "P2S: mean squared distance to the true surface x 1e4, over all points and over those whose clean position is "
        "within "
        f"{BAND_SPACINGS} point spacings of a sharp edge (faces meeting at more than {EDGE_ANGLE:.0f} degrees); "
        "within sigma: the "
        "share of those near-edge points that end within one noise sigma of the surface; normal error: mean "
        "unoriented angle "
        "(degrees) against the true normal at the clean position (near edges, on faces) and at the surface point "
        "nearest the "
        "output (near edges). Each method first at the settings that need no ground truth (k: '-' where the method "
        "sets its "
        "own), then, marked oracle, at the k that minimises its near-edge error on a second noise draw, scored "
        "against the "
        "truth; time: the wall seconds of that call in this run (CGAL bilateral: its jet normals and 3 runs). "
        "See the docstring of benchmarks/edges.py.",
        "",
    ]
    lines += targets(rows) + DESIGN
    for case in dict((c.shape, c) for c in cases).values():
        lines += [
            f"## {case.shape} ({int(case.near.sum())} of {len(case.clean)} points near an edge; spacing "
            f"{case.spacing:.4f})",
            "",
            COLUMNS,
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in (r for r in rows if r["shape"] == case.shape):
            lines.append(table_row(r))
        lines.append("")
    return "\n".join(lines)


def table_row(r: dict) -> str:
    def number(key, digits=3):
        return f"{r[key]:.{digits}f}" if key in r else "-"

    name = r["method"] + (" (oracle)" if r["table"] == "oracle" else "")
    return (
        f"| {name} | {r['sigma']:.2%} | {r['k'] if r['k'] is not None else '-'} | {number('all')} | {number('edge')} "
        f"| {number('within', 2)} | "
        f"{number('normal_edge', 1)} | {number('normal_edge_nearest', 1)} | {number('normal_face', 1)} "
        f"| {number('seconds', 1)} |"
    )


def targets(rows) -> list:
    """Issue 12's targets, computed from the rows (an empty list for a run without the oracle)."""
    if not any(r["table"] == "oracle" for r in rows):
        return []

    def get(case, method, table="defaults"):
        return next(
            (r for r in rows if (r["shape"], r["sigma"]) == case and r["method"] == method and r["table"] == table),
            None,
        )

    cases = list(dict.fromkeys((r["shape"], r["sigma"]) for r in rows))
    lines = ["## Targets (issue 12)", "", "| target | met in | worst case |", "|---|---:|---|"]
    checks = [
        (
            "near-edge P2S of preset('sharp') <= 0.6 x CGAL bilateral's (its example's settings)",
            "edge",
            BILATERAL,
            "defaults",
            0.6,
        ),
        ("near-edge P2S of preset('sharp') <= 0.6 x CGAL jet's at its oracle k", "edge", JET, "oracle", 0.6),
        ("P2S over all points of preset('sharp') <= 1.05 x preset('auto')'s", "all", AUTO, "defaults", 1.05),
        (
            "near-edge normal error of preset('sharp') <= 0.5 x plain PCA's (at the clean position)",
            "normal_edge",
            PCA,
            "defaults",
            0.5,
        ),
        ("the same at the surface point nearest the output", "normal_edge_nearest", PCA, "defaults", 0.5),
        (
            "bound of the clean-position target: the true normal at the surface point nearest the output, "
            "against plain PCA's estimate",
            ("normal_edge_bound", "normal_edge"),
            PCA,
            "defaults",
            0.5,
        ),
        (
            "bound of the clean-position target for an estimator that knows the surface: the true normal at the "
            "surface point nearest the noisy input, against plain PCA's estimate",
            ("normal_edge_input_bound", "normal_edge"),
            PCA,
            "defaults",
            0.5,
        ),
    ]
    for text, keys, other, table, bound in checks:
        ours, theirs = (keys, keys) if isinstance(keys, str) else keys
        ratios = [
            (get(c, SHARP)[ours] / get(c, other, table)[theirs], c)
            for c in cases
            if get(c, other, table) is not None and theirs in get(c, other, table)
        ]
        if ratios:
            worst, (shape, sigma) = max(ratios)
            met = sum(ratio <= bound for ratio, _ in ratios)
            lines.append(f"| {text} | {met} of {len(ratios)} | {worst:.2f} x ({shape}, {sigma:.2%}) |")
    return lines + [""]


def plot(cases: list, table: dict, path: Path) -> None:
    """For each case of SLICES: a slab through two of its edges, the clean positions grey and each
    shown method's outputs of the same points on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = ("noisy input", PAPER, SHARP, BILATERAL)
    fig, axes = plt.subplots(len(cases), len(shown), figsize=(3.2 * len(shown), 3.3 * len(cases)), squeeze=False)
    for row, case in enumerate(cases):
        rows_in, window, (u, v) = slab(case.clean, *SLICES[case.shape])
        for col, name in enumerate(shown):
            ax = axes[row, col]
            ax.scatter(case.clean[rows_in, u], case.clean[rows_in, v], s=3, c="#9ecae1", linewidths=0)
            if name == "noisy input" or name in table:
                out = case.noisy if name == "noisy input" else table[name][0](case.noisy, table[name][1])[0]
                colour = (
                    "#909090" if name == "noisy input" else method_style(name)["color"]
                )  # the noise a shade darker than its plot line
                ax.scatter(out[rows_in, u], out[rows_in, v], s=6, c=colour, linewidths=0)
            ax.set_xlim(window[0]), ax.set_ylim(window[1])
            ax.set_aspect("equal"), ax.set_xticks([]), ax.set_yticks([])
            ax.set_title(
                f"{case.shape}: {name.replace('rpca_torch, ', '').replace('_smooth_point_set', '')}", fontsize=8
            )
    fig.suptitle(
        "1 % noise: a slab 2 spacings thick across an edge; light blue: the clean positions of the same points",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def slab(clean: np.ndarray, axis: int, direction):
    """The points (N,) bool of a slab 2 spacings thick across ``axis`` through the middle, a window
    (two (low, high)) at the corner of the slab's outline farthest along ``direction`` in the other
    two axes, and those axes."""
    u, v = [a for a in range(3) if a != axis]
    spacing = spacing_of(clean)
    rows_in = np.abs(clean[:, axis] - np.median(clean[:, axis])) < spacing
    inside = clean[rows_in]
    corner = inside[np.argmax(direction[0] * inside[:, u] + direction[1] * inside[:, v])]
    side, inner = 0.24, 0.8  # the window's side; the share of it on the shape's side of the corner
    low_u, low_v = (corner[u] - inner * side, corner[v] - inner * side)
    window_u = (low_u, low_u + side) if direction[0] > 0 else (corner[u] - (1 - inner) * side, corner[u] + inner * side)
    window_v = (low_v, low_v + side) if direction[1] > 0 else (corner[v] - (1 - inner) * side, corner[v] + inner * side)
    return rows_in, (window_u, window_v), (u, v)


if __name__ == "__main__":
    main()
