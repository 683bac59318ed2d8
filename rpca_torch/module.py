"""``RPCADenoiser``: the filter as an ``nn.Module`` that holds its hyperparameters."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from . import _checks
from .functional import rpca_denoise
from .interop import is_pointclouds
from .net import RPCANet
from .options import MAX_WEIGHT_EXPONENT, OPTION_NAMES, DenoiseOptions, DenoisePlan, FilterParams, RPCAResult

# Named configurations; docs/auto_k.md says how "auto" was chosen. The command line's --preset reads them too.
PRESETS = {
    "paper": {},
    "auto": {"k": "auto", "iterations": "auto"},
    "sharp": {"k": "auto", "iterations": 2, "sharpness_angle": 20.0},
}
LEARNED_PRESET = "learned"  # RPCANet with the shipped weights (rpca_torch.net), not a configuration of the filter


_NOT_CAPTURABLE = (
    "RPCADenoiser cannot be captured by {how}: its neighbour search (cKDTree or torch-cluster) and its "
    "per-cloud decisions depend on the values of the input, so a captured graph would replay the example's "
    "neighbourhoods on every new cloud. Call the module eagerly, or use torch.compile, which handles it"
)


def _refuse_graph_capture() -> None:
    """Raise under torch.jit.trace and torch.export, which would freeze the example's neighbours."""
    if torch.jit.is_tracing():
        raise RuntimeError(_NOT_CAPTURABLE.format(how="torch.jit.trace"))
    if torch.compiler.is_exporting():
        raise RuntimeError(_NOT_CAPTURABLE.format(how="torch.export"))


class RPCADenoiser(nn.Module):
    """Robust-PCA point-cloud denoiser (Leal Narváez & Leal Narváez, GRAPP 2006).

    Holds the hyperparameters of :func:`rpca_torch.rpca_denoise` and calls it. With the
    defaults it is the paper's method exactly and has no parameters; with ``learnable=True``
    its continuous choices (:class:`rpca_torch.FilterParams`: the weights' exponent, the
    shift and shrink strengths, the bias-correction strength and one step size per
    iteration) become ``nn.Parameter``s, initialised to the paper's values.

    Args:
        k: neighbourhood size (>= 3), the point itself included; "auto" (per cloud and pass,
            from the data) or "adaptive" (per point).
        learnable: make the continuous choices parameters (needs an integer ``iterations``).
        return_normals: ``forward`` returns ``RPCAResult(points, normals)`` instead of the points.
        **options: any other field of :class:`rpca_torch.DenoiseOptions` (weighting, shift, shrink,
            bias_correction, iterations, sharpness_angle, ...), validated here and kept as
            attributes of the same names, which ``forward`` passes on.

    Shape:
        - x: (N, D), (B, N, D) with optional ``lengths`` (B,), or packed (N, D)
          with ``batch`` (N,); D is 2 or 3.
        - output: same shape, dtype and device as x.

    Example:
        >>> den = RPCADenoiser(k=8)
        >>> den
        RPCADenoiser(k=8, weighting='inverse', shift=True, shrink=True, bias_correction=True, knn_backend='auto')
        >>> den(torch.rand(2, 100, 3)).shape
        torch.Size([2, 100, 3])
        >>> auto = RPCADenoiser.preset("auto")
        >>> auto.k, auto.iterations
        ('auto', 'auto')
    """

    def __init__(
        self, k: int | str = 16, *, learnable: bool = False, return_normals: bool = False, **options: Any
    ) -> None:
        super().__init__()
        if learnable and "params" in options:
            raise ValueError("learnable=True makes the strengths parameters: pass no params with it")
        plan = DenoisePlan.validated(k=k, **options)
        for name in OPTION_NAMES:
            setattr(self, name, getattr(plan.options, name))
        self.learnable = bool(learnable)
        self.return_normals = _checks.check_switch(return_normals, "return_normals")
        if self.learnable:
            if self.iterations == "auto":
                raise ValueError("learnable=True needs an integer number of iterations (one step size each)")
            if self.sharpness_angle is not None:
                raise ValueError(
                    "learnable=True learns the shift and shrink strengths, which sharpness_angle replaces: use one or "
                    "the other"
                )
            self.weight_exponent = nn.Parameter(torch.tensor(1.0))
            self.shift_strength = nn.Parameter(torch.tensor(1.0))
            self.shrink_strength = nn.Parameter(torch.tensor(1.0))
            self.bias_strength = nn.Parameter(torch.tensor(1.0))
            self.step_sizes = nn.Parameter(torch.ones(self.iterations))

    @classmethod
    def preset(cls, name: str = "auto", **overrides) -> nn.Module:
        """A named configuration of the filter.

        A named configuration: "paper" (the defaults, the paper's method exactly), "auto"
        (the paper's method with k and the number of passes chosen per cloud from the data by an
        estimate of their error: docs/auto_k.md) or "sharp" (k chosen the same way, for two
        passes of the sharp variant: docs/edges.md); keyword arguments override its settings.
        "learned" is not a configuration of this module: it returns
        :meth:`rpca_torch.RPCANet.pretrained` (its k chosen per cloud; 3-D only, the same layouts;
        docs/rpcanet.md), which takes one override, ``noise`` (as this module's).
        """
        if name == LEARNED_PRESET:
            if set(overrides) - {"noise"}:
                raise ValueError(
                    "preset('learned') is the shipped RPCANet and takes no overrides but noise; "
                    f"got {sorted(overrides)}"
                )
            return RPCANet.pretrained(**overrides)
        if name not in PRESETS:
            names = ", ".join(map(repr, [*PRESETS, LEARNED_PRESET]))
            raise ValueError(f"preset must be one of {names}; got {name!r}")
        return cls(**{**PRESETS[name], **overrides})

    def filter_params(self) -> FilterParams:
        """The continuous knobs passed to the filter: the parameters, or the fixed ``params``."""
        if not self.learnable:
            return self.params
        return FilterParams(
            weight_exponent=self.weight_exponent.clamp(0.0, MAX_WEIGHT_EXPONENT),
            shift=self.shift_strength,
            shrink=self.shrink_strength,
            bias=self.bias_strength,
            steps=list(self.step_sizes.unbind()),
        )

    def forward(
        self,
        x: torch.Tensor,
        lengths: torch.Tensor | None = None,
        batch: torch.Tensor | None = None,
    ) -> torch.Tensor | RPCAResult:
        """Denoise x.

        Denoised points, x's shape (with ``return_normals``: an :class:`rpca_torch.RPCAResult` of
        points and normals); see :func:`rpca_torch.rpca_denoise` for the layouts. A PyTorch3D
        ``Pointclouds`` comes back as one, with the new points and normals.
        """
        _refuse_graph_capture()
        params = self.filter_params()
        if self.learnable:  # computed in the points' dtype
            dtype = x.points_padded().dtype if is_pointclouds(x) else x.dtype
            params = FilterParams(*(p.to(dtype) for p in params[:4]), [s.to(dtype) for s in params.steps])
        options = {name: getattr(self, name) for name in OPTION_NAMES}
        result = rpca_denoise(x, lengths=lengths, batch=batch, **{**options, "params": params})
        if is_pointclouds(x):  # a Pointclouds with the new points and normals
            return result
        return result if self.return_normals else result.points

    def __prepare_scriptable__(self):
        """torch.jit.script calls this first: refuse with the reason instead of a TorchScript parse error."""
        raise RuntimeError(_NOT_CAPTURABLE.format(how="torch.jit.script"))

    def extra_repr(self) -> str:
        """The paper's hyperparameters always; the other options where they differ from their defaults."""
        defaults = DenoiseOptions()
        shown = [
            name
            for name in OPTION_NAMES
            if name in ALWAYS_SHOWN or _differs(getattr(self, name), getattr(defaults, name))
        ]
        shown += [name for name in ("learnable", "return_normals") if getattr(self, name)]
        return ", ".join(f"{name}={getattr(self, name)!r}" for name in shown)


# The options extra_repr always shows: the paper's (k and its stages) and the neighbour search.
ALWAYS_SHOWN = ("k", "weighting", "shift", "shrink", "bias_correction", "knn_backend")


def _differs(value, default) -> bool:
    """Value != default, also for FilterParams holding tensors."""
    try:
        return bool(value != default)
    except RuntimeError:  # a comparison of several tensor elements
        return True
