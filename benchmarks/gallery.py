"""A gallery of real shapes before and after: docs/gallery.md and its pictures.

    python benchmarks/gallery.py [--output-dir docs]

Shapes (../shared/data): the Stanford bunny and fandisk (meshes; 20K Poisson-disk points), PU-Net's
`chair` (5K points, thin parts: a case where preset("auto") is weak) and Pointfilter's
`fandisk_100K` (a CAD cloud, every 4th point: 25K). Each is normalised to the unit sphere
(bounding-box centre, farthest point at 1) and gets Gaussian noise of sigma = 2 % of that radius
(fixed seed; for Pointfilter too, not its own 0.5 % version, so that one colour scale fits all).
Methods, none with a parameter chosen against the truth: the noisy input, rpca_torch at the paper's
defaults (k = 16), preset("auto"), and CGAL jet_smooth_point_set at k = 24 (its example's value);
the close-up of fandisk's edge adds preset("sharp"). Colour: each point's distance to the true
surface (the mesh; for the clouds, the tangent plane of the nearest clean point, PU-Net's given
normals or PCA normals of the clean Pointfilter cloud), one scale for every picture. Same camera
for every panel of a shape. A panel's title gives its mean squared distance x 1e4.

Writes a doc: docs/gallery.md and gallery_*.png (`make docs`; about a minute).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from _common import DATA, ROOT
from baselines import cgal_available, cgal_jet_smooth
from edges import cloud_surface, mesh_surface
from quality import CGAL_JET_K, pca_normals, pointfilter_clouds, unit_frame

from rpca_torch import RPCADenoiser
from rpca_torch.data import load_points
from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
from rpca_torch.render import draw_cloud, framing, point_size

SIGMA = 0.02
SCALE = (0.0, 2.5 * SIGMA)  # the colour scale of every picture: distance to the surface
# name -> the camera: elevation and azimuth in degrees, and which axis of the file points up.
VIEWS = {
    "bunny": (15.0, 20.0, "y"),
    "fandisk": (25.0, 150.0, "z"),
    "chair": (20.0, 210.0, "y"),
    "Pointfilter fandisk_100K": (25.0, 150.0, "z"),
}
UP = {"z": [0, 1, 2], "y": [2, 0, 1]}  # column order that puts the up axis last (a rotation: no mirror)
# fandisk's close-up: a slab this thick across the middle of its longest sharp edge, out to this
# distance from the edge.
CLOSE_UP_SLAB, CLOSE_UP_RADIUS = 0.06, 0.25


def shapes():
    """Yield (name, view, clean (N, 3), surface: points -> distances (N,))."""
    views = VIEWS
    for name, file in (("bunny", "stanford-bunny.obj"), ("fandisk", "fandisk.obj")):
        mesh = normalise_mesh(load_mesh(DATA / "meshes" / file))
        clean = sample_mesh(mesh, 20_000, method="poisson", seed=0)[0].numpy()
        yield name, views[name], clean, _distances(mesh_surface(mesh))
    points, normals = load_points(DATA / "punet_mc5k" / "chair.xyz")
    centre, scale = unit_frame(points.numpy())
    clean = (points.numpy() - centre) / scale
    normals = normals.numpy() / np.linalg.norm(normals.numpy(), axis=1, keepdims=True)
    yield "chair", views["chair"], clean, _distances(cloud_surface(clean, normals))
    for cloud, clean, _, _ in pointfilter_clouds():
        if cloud == "fandisk_100K":
            clean = clean[::4]
            yield (
                f"Pointfilter {cloud}",
                views[f"Pointfilter {cloud}"],
                clean,
                _distances(cloud_surface(clean, pca_normals(clean))),
            )


def _distances(surface):
    return lambda points: surface(points)[0]


def methods() -> dict:
    """name -> points (N, 3) -> denoised (N, 3)."""

    def ours(module):
        def run(points):
            with torch.no_grad():
                return module(torch.as_tensor(points, dtype=torch.float32)).double().numpy()

        return run

    table = {
        "noisy input": None,
        "paper defaults (k = 16)": ours(RPCADenoiser()),
        "preset('auto')": ours(RPCADenoiser.preset("auto")),
    }
    if cgal_available():
        table[f"CGAL jet (k = {CGAL_JET_K})"] = lambda points: cgal_jet_smooth(points, CGAL_JET_K)
    return table


def figure(panels, view, path: Path, title: str, size: float) -> None:
    """One row of panels [(name, points (N, 3), distances (N,))], framed alike, one colour bar;
    view: (elevation, azimuth, up axis)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    elevation, azimuth, up = view
    panels = [(name, points[:, UP[up]], distances) for name, points, distances in panels]
    every = np.concatenate([p for _, p, _ in panels])
    centre, extent = framing(every, (elevation, azimuth))
    fig, axes = plt.subplots(
        1, len(panels), figsize=(3.3 * len(panels) + 0.8, 3.6), layout="constrained", squeeze=False
    )
    for ax, (name, points, distances) in zip(axes[0], panels, strict=True):
        drawn = draw_cloud(ax, points, distances, SCALE, (elevation, azimuth), size=size, centre=centre, extent=extent)
        ax.set_title(f"{name}\nmean squared distance {1e4 * np.mean(distances**2):.2f} x 1e-4", fontsize=9)
    bar = fig.colorbar(drawn, ax=axes[0].tolist(), shrink=0.85, pad=0.01)
    bar.set_label("distance to the true surface (unit-sphere radius = 1)", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def close_up(clean: np.ndarray, outputs: dict, surface, path: Path) -> None:
    """fandisk's longest sharp edge up close, seen along the edge: the points whose clean position
    lies in a slab across its middle (CLOSE_UP_SLAB thick, CLOSE_UP_RADIUS around the edge), each
    method's outputs of those points."""
    from rpca_torch.metrics import sharp_edges

    mesh = normalise_mesh(load_mesh(DATA / "meshes" / "fandisk.obj"))
    edges = sharp_edges(mesh.vertices, mesh.faces).numpy()
    start, end = edges[np.argmax(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1))]
    along = (end - start) / np.linalg.norm(end - start)
    offset = clean - (start + end) / 2
    across = offset - np.outer(offset @ along, along)
    inside = (np.abs(offset @ along) < CLOSE_UP_SLAB / 2) & (np.linalg.norm(across, axis=1) < CLOSE_UP_RADIUS)
    view = (
        float(np.degrees(np.arcsin(along[2]))),
        float(np.degrees(np.arctan2(along[1], along[0]))),
        "z",
    )  # looking along the edge
    panels = [(name, points[inside], surface(points[inside])) for name, points in outputs.items()]
    figure(
        panels,
        view,
        path,
        f"fandisk, 2 % noise, seen along its longest sharp edge: a slab {CLOSE_UP_SLAB} thick across its middle",
        9.0,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output-dir", type=Path, default=ROOT / "docs")
    args = parser.parse_args()
    start = time.perf_counter()
    table, sections, scores = methods(), [], []
    for index, (name, view, clean, surface) in enumerate(shapes()):
        noisy = clean + SIGMA * np.random.default_rng(index + 1).standard_normal(clean.shape)
        outputs = {method: noisy if run is None else run(noisy) for method, run in table.items()}
        file = f"gallery_{name.split()[-1].replace('_100K', '_pointfilter').lower()}.png"
        panels = [(method, points, surface(points)) for method, points in outputs.items()]
        scores.append((name, {method: 1e4 * float(np.mean(d**2)) for method, _, d in panels}))
        figure(
            panels,
            view,
            args.output_dir / file,
            f"{name}, {len(clean):,} points, noise sigma = 2 % of the radius",
            point_size(len(clean)) * 2.5,
        )
        sections.append((name, file))
        if name == "fandisk":
            sharp = RPCADenoiser.preset("sharp")
            with torch.no_grad():
                outputs["preset('sharp')"] = sharp(torch.as_tensor(noisy, dtype=torch.float32)).double().numpy()
            close_up(clean, outputs, surface, args.output_dir / "gallery_fandisk_edge.png")
            sections.append(("fandisk, a sharp edge up close (preset('sharp') added)", "gallery_fandisk_edge.png"))
        print(f"{name}: done at {time.perf_counter() - start:.0f} s", flush=True)
    pictures = [f"## {title}\n\n![{title}]({file})\n" for title, file in sections]
    names = list(table)
    summary = [
        f"| shape | {' | '.join(names)} |",
        "|---|" + "---:|" * len(names),
        *(f"| {shape} | " + " | ".join(f"{row[m]:.2f}" for m in names) + " |" for shape, row in scores),
    ]
    doc = [
        f"# Gallery (`python benchmarks/gallery.py`, {time.perf_counter() - start:.0f} s)",
        "",
        __doc__.split("\n\n")[2],
        "",
        "Mean squared distance to the true surface x 1e4 (the panels' titles):",
        "",
        *summary,
        "",
        *pictures,
    ]
    (args.output_dir / "gallery.md").write_text("\n".join(doc))


if __name__ == "__main__":
    main()
