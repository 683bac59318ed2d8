"""``RPCADenoiser``: the filter as an ``nn.Module`` that holds its hyperparameters."""

from __future__ import annotations

from typing import Optional, Sequence, Union

import torch
from torch import nn

from . import _checks
from .functional import DEFAULT_CHUNK_SIZE, MAX_WEIGHT_EXPONENT, DenoisePlan, FilterParams, RPCAResult, rpca_denoise

# Named configurations; docs/auto_k.md says how "auto" was chosen. The command line's --preset reads them too.
PRESETS = {
    "paper": {},
    "auto": {"k": "auto", "iterations": "auto"},
    "sharp": {"k": "auto", "iterations": 2, "sharpness_angle": 20.0},
}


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
        weighting: "inverse" (the paper's 1/d weights) or "uniform" (classic PCA).
        shift: feature-preserving shift along the normal (eq. 6-7).
        shrink: shrinkage prevention, the tangent-plane projection (eq. 8-9).
        bias_correction: True (eq. 10), False, or "auto" (noise-aware).
        knn_backend: "auto", "brute", "kdtree" or "torch_cluster".
        eigen_solver: "auto" (closed form for D = 3), "eigh" or "closed_form".
        chunk_size: neighbourhoods processed at once (memory bound; the result does not change).
        recompute_knn: search neighbourhoods again for every pass (the paper); False reuses the first.
        iterations: passes before the bias correction (1: the paper), or "auto".
        k_candidates: the sizes k="auto" or "adaptive" choose from (None: the mode's default).
        k_criterion: for k="adaptive".
        sharpness_angle: None (the paper), or degrees in (0, 90): the sharp variant, which keeps
            edges sharper than about this angle (see :func:`rpca_torch.rpca_denoise`).
        learnable: make the continuous choices parameters (needs an integer ``iterations``).
        return_normals: ``forward`` returns ``RPCAResult(points, normals)`` instead of the points.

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
        >>> RPCADenoiser.preset("auto")
        RPCADenoiser(k='auto', weighting='inverse', shift=True, shrink=True, bias_correction=True, knn_backend='auto', iterations='auto')
    """

    def __init__(
        self,
        k: Union[int, str] = 16,
        weighting: str = "inverse",
        shift: bool = True,
        shrink: bool = True,
        bias_correction: Union[bool, str] = True,
        knn_backend: str = "auto",
        eigen_solver: str = "auto",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        recompute_knn: bool = True,
        iterations: Union[int, str] = 1,
        k_candidates: Optional[Sequence[int]] = None,
        k_criterion: str = "residual",
        sharpness_angle: Optional[float] = None,
        learnable: bool = False,
        return_normals: bool = False,
    ) -> None:
        super().__init__()
        plan = DenoisePlan.validated(
            k, weighting, shift, shrink, bias_correction, iterations, knn_backend, eigen_solver, chunk_size,
            recompute_knn, k_candidates, k_criterion, FilterParams(), sharpness_angle,
        )
        self.k = k if plan.k_mode != "fixed" else plan.k
        self.weighting, self.shift, self.shrink = plan.weighting, plan.shift, plan.shrink
        self.bias_correction, self.iterations = plan.bias_correction, plan.iterations
        self.knn_backend, self.eigen_solver = plan.knn_backend, plan.eigen_solver
        self.chunk_size, self.recompute_knn = plan.chunk_size, plan.recompute_knn
        self.k_candidates = None if k_candidates is None else tuple(sorted(set(k_candidates)))
        self.k_criterion, self.sharpness_angle = plan.criterion, plan.sharpness_angle
        self.learnable = bool(learnable)
        self.return_normals = _checks.check_switch(return_normals, "return_normals")
        if self.learnable:
            if self.iterations == "auto":
                raise ValueError("learnable=True needs an integer number of iterations (one step size each)")
            if self.sharpness_angle is not None:
                raise ValueError("learnable=True learns the shift and shrink strengths, which sharpness_angle replaces: use one or the other")
            self.weight_exponent = nn.Parameter(torch.tensor(1.0))
            self.shift_strength = nn.Parameter(torch.tensor(1.0))
            self.shrink_strength = nn.Parameter(torch.tensor(1.0))
            self.bias_strength = nn.Parameter(torch.tensor(1.0))
            self.step_sizes = nn.Parameter(torch.ones(self.iterations))

    @classmethod
    def preset(cls, name: str = "auto", **overrides) -> "RPCADenoiser":
        """A named configuration: "paper" (the defaults, the paper's method exactly), "auto"
        (the paper's method with k and the number of passes chosen per cloud from the data:
        docs/auto_k.md) or "sharp" (k chosen the same way, two passes of the sharp variant:
        docs/edges.md); keyword arguments override its settings."""
        if name not in PRESETS:
            raise ValueError(f"preset must be one of {', '.join(map(repr, PRESETS))}; got {name!r}")
        return cls(**{**PRESETS[name], **overrides})

    def filter_params(self) -> FilterParams:
        """The continuous knobs passed to the filter: the parameters, or the paper's constants."""
        if not self.learnable:
            return FilterParams()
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
        lengths: Optional[torch.Tensor] = None,
        batch: Optional[torch.Tensor] = None,
    ) -> Union[torch.Tensor, RPCAResult]:
        """Denoised points, x's shape (with ``return_normals``: an :class:`rpca_torch.RPCAResult` of
        points and normals); see :func:`rpca_torch.rpca_denoise` for the layouts."""
        _refuse_graph_capture()
        params = self.filter_params()
        if self.learnable:  # computed in x's dtype
            params = FilterParams(*(p.to(x.dtype) for p in params[:4]), [s.to(x.dtype) for s in params.steps])
        result = rpca_denoise(
            x,
            self.k,
            lengths,
            batch,
            weighting=self.weighting,
            shift=self.shift,
            shrink=self.shrink,
            bias_correction=self.bias_correction,
            iterations=self.iterations,
            knn_backend=self.knn_backend,
            eigen_solver=self.eigen_solver,
            chunk_size=self.chunk_size,
            recompute_knn=self.recompute_knn,
            k_candidates=self.k_candidates,
            k_criterion=self.k_criterion,
            sharpness_angle=self.sharpness_angle,
            params=params,
        )
        return result if self.return_normals else result.points

    def __prepare_scriptable__(self):
        """torch.jit.script calls this first: refuse with the reason instead of a TorchScript parse error."""
        raise RuntimeError(_NOT_CAPTURABLE.format(how="torch.jit.script"))

    def extra_repr(self) -> str:
        """The paper's hyperparameters always; the others where they differ from the defaults."""
        text = (
            f"k={self.k!r}, weighting={self.weighting!r}, shift={self.shift}, shrink={self.shrink}, "
            f"bias_correction={self.bias_correction!r}, knn_backend={self.knn_backend!r}"
        )
        extras = {
            "eigen_solver": "auto",
            "chunk_size": DEFAULT_CHUNK_SIZE,
            "recompute_knn": True,
            "iterations": 1,
            "k_candidates": None,
            "k_criterion": "residual",
            "sharpness_angle": None,
            "learnable": False,
            "return_normals": False,
        }
        for name, default in extras.items():
            if getattr(self, name) != default:
                text += f", {name}={getattr(self, name)!r}"
        return text
