"""Point-cloud files, through maintained libraries (plyfile for PLY)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple, Union

import numpy as np
import torch
from plyfile import PlyData, PlyElement


def save_ply(path: Union[str, Path], points: torch.Tensor, normals: Optional[torch.Tensor] = None, binary: bool = True) -> None:
    """Write points (N, 3) and optional normals (N, 3) as the ``vertex`` element of a PLY file."""
    points = points.detach().cpu().numpy()
    fields = [("x", points[:, 0]), ("y", points[:, 1]), ("z", points[:, 2])]
    if normals is not None:
        normals = normals.detach().cpu().numpy()
        fields += [("nx", normals[:, 0]), ("ny", normals[:, 1]), ("nz", normals[:, 2])]
    vertex = np.empty(len(points), dtype=[(name, values.dtype.str) for name, values in fields])
    for name, values in fields:
        vertex[name] = values
    PlyData([PlyElement.describe(vertex, "vertex")], text=not binary).write(str(path))


def load_points(path: Union[str, Path]) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Points (N, 3) float64 and normals (N, 3) or None from an XYZ/TXT (x y z [nx ny nz]), NPY
    or PLY file."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        vertex = PlyData.read(str(path))["vertex"].data
        points = np.stack([vertex[c] for c in "xyz"], 1)
        names = vertex.dtype.names
        normals = np.stack([vertex[c] for c in ("nx", "ny", "nz")], 1) if {"nx", "ny", "nz"} <= set(names) else None
    else:
        table = np.load(path) if suffix == ".npy" else np.loadtxt(path, ndmin=2)
        points = table[:, :3]
        normals = table[:, 3:6] if table.shape[1] >= 6 else None
    to_tensor = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
    return to_tensor(points), None if normals is None else to_tensor(normals)
