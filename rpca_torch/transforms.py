"""``RPCADenoise``: the filter as a transform for ``torch.utils.data`` and PyG pipelines."""

from __future__ import annotations

import copy
from typing import Any

import torch

from .functional import rpca_denoise


class RPCADenoise:
    """Denoise a sample's points.

    Called on a tensor (N, D), returns the denoised tensor. Called on an object with a ``pos``
    attribute (a PyG ``Data``, or any object), returns a shallow copy with ``pos`` denoised and,
    with ``normals=True``, ``normal`` set to the estimated normals (N, D). A ``batch`` attribute
    (N,) (a PyG ``Batch``) makes each cloud its own: no neighbourhood crosses two clouds. Keyword
    arguments go to :func:`rpca_torch.rpca_denoise`.

    >>> RPCADenoise(k=8, normals=True)
    RPCADenoise(k=8, normals=True)
    >>> RPCADenoise(k=8)(torch.rand(50, 3)).shape
    torch.Size([50, 3])
    """

    def __init__(self, k: int = 16, normals: bool = False, **kwargs: Any) -> None:
        rpca_denoise(torch.zeros(0, 3), k, **kwargs)  # validates k and the options once, here
        self.k, self.normals, self.kwargs = k, normals, kwargs

    def __call__(self, data):
        if isinstance(data, torch.Tensor):
            return rpca_denoise(data, self.k, **self.kwargs).points
        if not hasattr(data, "pos"):
            raise TypeError(f"RPCADenoise takes a tensor (N, D) or an object with a 'pos' attribute, got {type(data).__name__}")
        res = rpca_denoise(data.pos, self.k, batch=getattr(data, "batch", None), **self.kwargs)
        out = copy.copy(data)
        out.pos = res.points
        if self.normals:
            out.normal = res.normals
        return out

    def __repr__(self) -> str:
        options = "".join(f", {name}={value!r}" for name, value in self.kwargs.items())
        return f"{type(self).__name__}(k={self.k}{', normals=True' if self.normals else ''}{options})"
