"""Triangle meshes: loading (trimesh), normalising, and sampling points on them (point-cloud-utils).

Both libraries are the optional extra ``rpca-torch[data]``: trimesh reads OBJ,
OFF and PLY robustly; point-cloud-utils has fast uniform and Poisson-disk
mesh sampling.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .noise import unit_sphere


@dataclass(frozen=True)
class Mesh:
    """vertices (V, 3) float64 and faces (F, 3) int64 vertex indices."""

    vertices: torch.Tensor
    faces: torch.Tensor

    def face_normals(self) -> torch.Tensor:
        """Unit normals (F, 3) of the faces (zero for degenerate faces)."""
        a, b, c = (self.vertices[self.faces[:, i]] for i in range(3))
        n = torch.linalg.cross(b - a, c - a)
        return n / n.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(n.dtype).tiny)


def load_mesh(path: str | Path) -> Mesh:
    """Read a triangle mesh (OBJ, OFF, PLY, ...) with trimesh, vertices as stored (no merging)."""
    import trimesh

    mesh = trimesh.load(str(path), force="mesh", process=False)
    if len(mesh.faces) == 0:
        raise ValueError(f"{path} holds no triangles")
    return Mesh(
        torch.as_tensor(np.asarray(mesh.vertices), dtype=torch.float64),
        torch.as_tensor(np.asarray(mesh.faces), dtype=torch.long),
    )


def normalise_mesh(mesh: Mesh) -> Mesh:
    """The mesh moved and scaled into the unit sphere (the PU-Net protocol, see :func:`unit_sphere`)."""
    _, centre, scale = unit_sphere(mesh.vertices)
    return Mesh((mesh.vertices - centre) / scale, mesh.faces)


def sample_mesh(mesh: Mesh, n: int, method: str = "poisson", seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Exactly ``n`` points on the mesh surface and their face normals, both (n, 3) float64.

    method: "uniform" (area-weighted random) or "poisson" (Poisson-disk: evenly
    spaced, as the point-cloud denoising benchmarks sample; point-cloud-utils
    returns about n samples, so it asks for a few more and keeps a random n).
    seed: point-cloud-utils' ``random_seed``; any seed but 0 fixes the sample. For 0,
    the default, it draws from its own stream instead, which a fresh process starts
    alike: the same sequence of calls gives the same samples (the benchmarks' seed-0
    samples are reproducible run to run so), but each sample depends on the calls before it.
    """
    import point_cloud_utils as pcu

    vertices, faces = mesh.vertices.numpy(), mesh.faces.numpy().astype(np.int32)
    if method == "uniform":
        face_idx, bary = pcu.sample_mesh_random(vertices, faces, num_samples=n, random_seed=seed)
    elif method == "poisson":
        request = n
        while True:
            face_idx, bary = pcu.sample_mesh_poisson_disk(vertices, faces, num_samples=request, random_seed=seed)
            if len(face_idx) >= n:
                break
            request = int(request * 1.2) + 1
        keep = np.sort(np.random.default_rng(seed).choice(len(face_idx), n, replace=False))
        face_idx, bary = face_idx[keep], bary[keep]
    else:
        raise ValueError(f"method must be 'uniform' or 'poisson', got {method!r}")
    points = pcu.interpolate_barycentric_coords(faces, face_idx, bary, vertices)
    normals = mesh.face_normals()[torch.as_tensor(face_idx, dtype=torch.long)]
    return torch.as_tensor(points, dtype=torch.float64), normals
