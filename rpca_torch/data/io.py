"""Point-cloud files, through maintained libraries (plyfile for PLY)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Union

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
