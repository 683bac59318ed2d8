"""Open3D point clouds in and out, and PyTorch3D ``Pointclouds`` through the filter.

Neither library is a dependency: Open3D is imported only by :func:`to_open3d`, and a PyTorch3D
``Pointclouds`` is recognised by its methods (``points_padded``, ``num_points_per_cloud``,
``update_padded``), so any object that has them goes through :func:`rpca_torch.rpca_denoise` and
:class:`rpca_torch.RPCADenoiser` the same way.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch


class OpenCloud(NamedTuple):
    """The arrays of an Open3D point cloud as tensors, None where the cloud has none.

    points: (N, 3). normals: (N, 3). colors: (N, 3), in [0, 1].
    """

    points: torch.Tensor
    normals: torch.Tensor | None
    colors: torch.Tensor | None


def from_open3d(cloud: Any) -> OpenCloud:
    """The points, normals and colours of an Open3D point cloud as tensors.

    Args:
        cloud: an ``open3d.geometry.PointCloud`` (legacy: its float64 arrays are copied) or an
            ``open3d.t.geometry.PointCloud`` (tensor API: shared through DLPack, no copy, on the
            cloud's device and in its dtype).

    Returns:
        :class:`OpenCloud` of (N, 3) tensors, None for an attribute the cloud does not have.
    """
    if hasattr(cloud, "point"):  # the tensor API: a TensorMap of attributes
        attributes = cloud.point

        def shared(name: str) -> torch.Tensor | None:
            if name not in attributes:
                return None
            return torch.utils.dlpack.from_dlpack(attributes[name].contiguous().to_dlpack())

        return OpenCloud(shared("positions"), shared("normals"), shared("colors"))

    def copied(values) -> torch.Tensor | None:
        return torch.from_numpy(np.array(values, dtype=np.float64)) if len(values) else None

    return OpenCloud(
        torch.from_numpy(np.array(cloud.points, dtype=np.float64)), copied(cloud.normals), copied(cloud.colors)
    )


def to_open3d(
    points: torch.Tensor,
    normals: torch.Tensor | None = None,
    colors: torch.Tensor | None = None,
    *,
    tensor: bool = False,
) -> Any:
    """An Open3D point cloud of points (N, 3), with normals (N, 3) and colours (N, 3) if given.

    Args:
        points: (N, 3) positions.
        normals: (N, 3) unit normals, e.g. ``RPCAResult.normals``.
        colors: (N, 3) RGB in [0, 1].
        tensor: False: a legacy ``open3d.geometry.PointCloud`` (float64 copies, on the CPU);
            True: an ``open3d.t.geometry.PointCloud`` sharing the tensors' memory through DLPack
            (no copy for contiguous CPU tensors of a dtype Open3D takes, float32 or float64).

    Gradients do not flow into Open3D: the tensors are detached.
    """
    import open3d as o3d

    given = {"positions": points, "normals": normals, "colors": colors}
    arrays = {name: value.detach() for name, value in given.items() if value is not None}
    for name, value in arrays.items():
        if value.dim() != 2 or value.shape != points.shape or points.shape[-1] != 3:
            raise ValueError(
                f"{name} must have the points' shape (N, 3), got {tuple(value.shape)} for points {tuple(points.shape)}"
            )
    if tensor:
        cloud = o3d.t.geometry.PointCloud()
        for name, value in arrays.items():
            cloud.point[name] = o3d.core.Tensor.from_dlpack(torch.utils.dlpack.to_dlpack(value.contiguous()))
        return cloud
    cloud = o3d.geometry.PointCloud()
    vectors = {name: o3d.utility.Vector3dVector(value.cpu().double().numpy()) for name, value in arrays.items()}
    cloud.points = vectors["positions"]
    if "normals" in vectors:
        cloud.normals = vectors["normals"]
    if "colors" in vectors:
        cloud.colors = vectors["colors"]
    return cloud


def is_pointclouds(x: Any) -> bool:
    """Whether x is a PyTorch3D ``Pointclouds`` (or any object with its three methods)."""
    return all(callable(getattr(x, name, None)) for name in ("points_padded", "num_points_per_cloud", "update_padded"))
