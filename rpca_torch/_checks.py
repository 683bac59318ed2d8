"""Validation at the public boundary.

Every public function calls these once, before any work; the internals assume
their inputs are valid. Each message states the constraint that was broken.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence

import numpy as np
import torch

from ._types import WEIGHTINGS

LengthsLike = torch.Tensor | Sequence[int] | None


def check_points(x: torch.Tensor, name: str = "x") -> None:
    """Check that ``x`` is a floating (N, D) or (B, N, D) tensor with D in {2, 3}."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.layout != torch.strided:
        raise TypeError(f"{name} must be a dense (strided) tensor, got layout {x.layout}; call .to_dense() first")
    if x.device.type == "meta":
        raise ValueError(f"{name} is a meta tensor, which holds no values to denoise")
    if not x.is_floating_point():
        raise TypeError(f"{name} must have a floating dtype (float16, bfloat16, float32 or float64), got {x.dtype}")
    if x.dim() not in (2, 3):
        raise ValueError(f"{name} must have shape (N, D) or (B, N, D), got {x.dim()} dimensions: {tuple(x.shape)}")
    if x.shape[-1] not in (2, 3):
        raise ValueError(
            f"{name} must hold 2-D or 3-D points (last dimension 2 or 3), got last dimension {x.shape[-1]}"
        )


def check_finite(x: torch.Tensor, valid: torch.Tensor, name: str = "x") -> None:
    """Check that the real points of ``x`` (rows where ``valid``, (B, N)) are finite."""
    bad = (~torch.isfinite(x)).any(-1) & valid
    count = int(bad.sum())
    if count:
        raise ValueError(f"{name} holds {count} point(s) with NaN or Inf coordinates; all points must be finite")


def check_int(value: int, minimum: int, name: str) -> int:
    """Return ``value`` as an int, or raise unless it is an integer >= ``minimum``."""
    if isinstance(value, bool) or isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a Python integer >= {minimum}, got {value!r}")
    try:
        value = operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be an integer >= {minimum}, got {type(value).__name__} {value!r}") from None
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")
    return value


def check_switch(value, name: str, allowed: Sequence[str] = ()) -> bool | str:
    """Return an on/off option as a bool (Python or numpy bool), or one of the ``allowed`` strings."""
    words = " or ".join(["True", "False", *map(repr, allowed)])
    if isinstance(value, str):
        if value in allowed:
            return value
        raise ValueError(f"{name} must be {words}, got {value!r}")
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise TypeError(f"{name} must be {words}, got {type(value).__name__} {value!r}")


def check_strength(value, name: str, low: float = -math.inf, high: float = math.inf):
    """Return a continuous strength (a real number or a 0-dim floating tensor), finite and in [low, high]."""
    if isinstance(value, torch.Tensor):
        if value.dim() != 0 or not value.is_floating_point():
            raise TypeError(
                f"{name} must be a number or a 0-dim floating tensor, got a {value.dtype} tensor of shape "
                f"{tuple(value.shape)}"
            )
        number = float(value.detach())
    elif isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)):
        number = value = float(value)
    else:
        raise TypeError(f"{name} must be a number or a 0-dim floating tensor, got {type(value).__name__} {value!r}")
    if not (math.isfinite(number) and low <= number <= high):
        where = f" in [{low}, {high}]" if math.isfinite(low) or math.isfinite(high) else ""
        raise ValueError(f"{name} must be a finite number{where}, got {number}")
    return value


def check_choice(value: str, choices: Sequence[str], name: str) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")
    return value


def check_weighting(weighting: str) -> str:
    return check_choice(weighting, WEIGHTINGS, "weighting")


def check_lengths(lengths: LengthsLike, x: torch.Tensor) -> torch.Tensor | None:
    """Return ``lengths`` as a (B,) int64 tensor on ``x``'s device, checking shape and range.

    ``x`` must be the padded (B, N, D) input that the lengths describe.
    """
    if lengths is None:
        return None
    if x.dim() != 3:
        raise ValueError(
            f"lengths describes a padded (B, N, D) batch, but x has shape {tuple(x.shape)}; "
            "use batch=... for a packed (N, D) input"
        )
    if not isinstance(lengths, torch.Tensor):
        lengths = torch.as_tensor(lengths, device=x.device)
        if lengths.numel() == 0:  # torch reads an empty list as float32
            lengths = lengths.long()
    batch_size, num_points = x.shape[0], x.shape[1]
    _check_index_vector(lengths, "lengths", "(B,)", batch_size, x)
    if batch_size and (int(lengths.min()) < 0 or int(lengths.max()) > num_points):
        raise ValueError(
            f"lengths must lie in [0, N] = [0, {num_points}], got values in "
            f"[{int(lengths.min())}, {int(lengths.max())}]"
        )
    return lengths.long()


def check_batch(batch: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor | None:
    """Return the packed cloud ids ``batch`` as a (N,) int64 tensor, checking it against (N, D) ``x``.

    Ids with gaps (0, 5, 10**9) are renumbered 0, 1, 2: clouds without points change nothing,
    and the padded layout then needs one row per cloud present, not per id.
    """
    if batch is None:
        return None
    if x.dim() != 2:
        raise ValueError(
            f"batch describes a packed (N, D) input, but x has shape {tuple(x.shape)}; "
            "use lengths=... for a padded (B, N, D) batch"
        )
    if not isinstance(batch, torch.Tensor):
        raise TypeError(f"batch must be a torch.Tensor of cloud ids, got {type(batch).__name__}")
    _check_index_vector(batch, "batch", "(N,)", x.shape[0], x)
    if batch.numel():
        if int(batch[0]) < 0:
            raise ValueError(f"batch ids must be >= 0, got {int(batch.min())}")
        if bool((batch[1:] < batch[:-1]).any()):
            raise ValueError("batch must be sorted in non-decreasing order (the points of each cloud contiguous)")
        batch = torch.cumsum(torch.cat([batch.new_zeros(1), (batch[1:] != batch[:-1]).to(batch.dtype)]), 0)
    return batch.long()


def _check_index_vector(t: torch.Tensor, name: str, symbol: str, size: int, x: torch.Tensor) -> None:
    """An integer vector of ``size`` entries on x's device."""
    if t.device != x.device:
        raise ValueError(f"{name} must be on the same device as x ({x.device}), got {t.device}")
    if t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
        raise TypeError(f"{name} must be an integer tensor, got {t.dtype}")
    if t.shape != (size,):
        raise ValueError(f"{name} must have shape {symbol} = ({size},), got {tuple(t.shape)}")
