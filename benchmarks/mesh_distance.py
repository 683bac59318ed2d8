"""Time and peak memory of point_to_mesh_distance: 50K noisy points against the Stanford bunny
(69K faces) and its subdivision (278K faces), each in its own process.

    python benchmarks/mesh_distance.py

A study: prints its figures, writes no doc (docs/benchmarks.md quotes them).
"""

import subprocess
import sys

from _common import DATA, PEAK_MB_SOURCE

RUN = (
    """
import sys, time, torch, trimesh
from rpca_torch.data import gaussian_noise
from rpca_torch.data.mesh import Mesh, load_mesh, normalise_mesh, sample_mesh
from rpca_torch.metrics import point_to_mesh_distance
"""
    + PEAK_MB_SOURCE
    + """
mesh = normalise_mesh(load_mesh(sys.argv[1]))
if sys.argv[2] == "1":
    tm = trimesh.Trimesh(mesh.vertices.numpy(), mesh.faces.numpy(), process=False).subdivide()
    mesh = Mesh(torch.as_tensor(tm.vertices), torch.as_tensor(tm.faces))
points, _ = sample_mesh(mesh, 50_000, method="uniform", seed=0)
points = gaussian_noise(points, 0.01, torch.Generator().manual_seed(0))
before = peak_mb()
start = time.perf_counter()
d = point_to_mesh_distance(points, mesh.vertices, mesh.faces)
print(f"{len(mesh.faces):,} faces: {time.perf_counter() - start:.2f} s, peak memory +{peak_mb() - before:.0f} MB")
"""
)

if __name__ == "__main__":
    for subdivide in ("0", "1"):
        out = subprocess.run(
            [sys.executable, "-c", RUN, str(DATA / "meshes" / "stanford-bunny.obj"), subdivide],
            capture_output=True,
            text=True,
            check=True,
        )
        print(out.stdout.strip())
