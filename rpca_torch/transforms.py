"""``RPCADenoise``: the filter as a transform for ``torch.utils.data`` and PyG pipelines.

Where PyTorch Geometric is installed it is a ``torch_geometric.transforms.BaseTransform`` (so it
composes with ``Compose`` and shows in a dataset's ``transform``); elsewhere a plain callable with
the same behaviour.
"""

from __future__ import annotations

import copy
import importlib.util
from collections.abc import Sequence
from typing import Any

import torch

from .functional import rpca_denoise

if importlib.util.find_spec("torch_geometric") is not None:
    from torch_geometric.transforms import BaseTransform as _Transform
else:

    class _Transform:
        """PyG's BaseTransform contract without PyG: ``__call__`` runs ``forward`` on a shallow copy."""

        def __call__(self, data: Any) -> Any:
            return self.forward(copy.copy(data))


class RPCADenoise(_Transform):
    """Denoise a sample's points.

    Called on a tensor (N, D), returns the denoised tensor. Called on an object with a ``pos``
    attribute (a PyG ``Data``, or any object), returns a shallow copy with ``pos`` denoised; a
    ``batch`` attribute (N,) (a PyG ``Batch``) makes each cloud its own, so no neighbourhood
    crosses two clouds. A PyG ``HeteroData`` needs ``node_types``: the node types whose ``pos``
    to denoise.

    Args:
        k: neighbourhood size, as in :func:`rpca_torch.rpca_denoise`.
        normals: also store the estimated normals (N, D) under ``normal_key``.
        normal_key: the attribute for the normals ("normal", PyG's name).
        overwrite_normals: replace normals the sample already has; without it, a sample that has
            them raises instead of losing its (often true) normals.
        node_types: for ``HeteroData``, the node types to denoise.
        **kwargs: the options of :func:`rpca_torch.rpca_denoise`.

    >>> RPCADenoise(k=8, normals=True)
    RPCADenoise(k=8, normals=True)
    >>> RPCADenoise(k=8)(torch.rand(50, 3)).shape
    torch.Size([50, 3])
    """

    def __init__(
        self,
        k: int = 16,
        normals: bool = False,
        normal_key: str = "normal",
        overwrite_normals: bool = False,
        node_types: Sequence[str] | None = None,
        **kwargs: Any,
    ) -> None:
        rpca_denoise(torch.zeros(0, 3), k, **kwargs)  # validates k and the options once, here
        self.k, self.normals, self.kwargs = k, normals, kwargs
        self.normal_key, self.overwrite_normals = normal_key, overwrite_normals
        self.node_types = None if node_types is None else list(node_types)

    def __call__(self, data: Any) -> Any:
        """Denoise a tensor, a Data or Batch (each cloud alone) or the chosen node types of a HeteroData."""
        if isinstance(data, torch.Tensor):
            return rpca_denoise(data, self.k, **self.kwargs).points
        return super().__call__(data)

    def forward(self, data: Any) -> Any:
        """Denoise the (shallow-copied) sample ``data`` in place of its ``pos``."""
        if hasattr(data, "node_types") and hasattr(data, "edge_types"):  # HeteroData
            if self.node_types is None:
                raise TypeError(
                    "RPCADenoise on HeteroData needs node_types=[...], the node types whose pos to denoise; this one "
                    f"has {data.node_types}"
                )
            for node_type in self.node_types:
                self._denoise_store(data[node_type])
            return data
        if getattr(data, "pos", None) is None:
            raise TypeError(
                f"RPCADenoise takes a tensor (N, D) or an object with a 'pos' attribute, got {type(data).__name__}"
            )
        self._denoise_store(data)
        return data

    def _denoise_store(self, store: Any) -> None:
        """Denoise ``store.pos`` (honouring ``store.batch``) and set the normals."""
        if self.normals and getattr(store, self.normal_key, None) is not None and not self.overwrite_normals:
            raise ValueError(
                f"the sample already has {self.normal_key!r}; pass overwrite_normals=True to replace it, "
                "or normal_key=... to store the estimated normals beside it"
            )
        res = rpca_denoise(store.pos, self.k, batch=getattr(store, "batch", None), **self.kwargs)
        store.pos = res.points
        if self.normals:
            setattr(store, self.normal_key, res.normals)

    def __repr__(self) -> str:
        options = "".join(f", {name}={value!r}" for name, value in self.kwargs.items())
        extras = "".join(
            [
                ", normals=True" if self.normals else "",
                f", normal_key={self.normal_key!r}" if self.normal_key != "normal" else "",
                ", overwrite_normals=True" if self.overwrite_normals else "",
                f", node_types={self.node_types!r}" if self.node_types is not None else "",
            ]
        )
        return f"{type(self).__name__}(k={self.k!r}{extras}{options})"
