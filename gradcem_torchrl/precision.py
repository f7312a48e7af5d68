"""Compute precision: float32, or bfloat16 where the hardware multiplies it fast.

One rule for the planners' imagination (``PlannerConfig.precision``) and the world-model
updates (``OptimConfig.precision``, under autocast). Imports torch only, so that the
planners' configuration, the world model and the training loop can all use it.
"""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path
from typing import Literal

import torch

__all__ = [
    "PRECISIONS",
    "Precision",
    "has_fast_bfloat16",
    "planning_dtype",
    "sum_dtype",
    "update_autocast",
]

Precision = Literal["float32", "bfloat16", "auto"]
"""``auto``: bfloat16 where the device has bf16 matrix units and the model is wide enough
to gain from them, float32 elsewhere."""

PRECISIONS: tuple[str, ...] = ("float32", "bfloat16", "auto")

AUTO_MIN_WIDTH = 128
"""``auto`` picks bf16 only for models whose belief and hidden layers have this many units
or more. Measured on an Intel Xeon with AMX, one thread, our CEM at H=12, T=8: at 64 units
bf16 was slower (1.55x the float32 time at G=200, 1.11x at G=1000: casts and small
products), at 128 units about twice as fast (0.49x, 0.54x), at PlaNet's 200 0.74x and 0.60x
(``docs/results/precision.md``)."""


def planning_dtype(
    precision: Precision, device: torch.device | str, *, width: int | None = None
) -> torch.dtype:
    """The dtype that ``precision`` plans in on ``device``, for a model ``width`` units wide
    (``None``: wide enough).

    Examples:
        >>> planning_dtype("float32", "cpu"), planning_dtype("bfloat16", "cpu")
        (torch.float32, torch.bfloat16)
        >>> planning_dtype("auto", "cpu", width=64)  # too narrow to gain, on any CPU
        torch.float32
    """
    if precision == "float32":
        return torch.float32
    if precision == "bfloat16":
        return torch.bfloat16
    if precision == "auto":
        wide = width is None or width >= AUTO_MIN_WIDTH
        fast = wide and has_fast_bfloat16(torch.device(device))
        return torch.bfloat16 if fast else torch.float32
    raise ValueError(f"Unknown precision {precision!r}: choose one of {PRECISIONS}.")


def sum_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype a sum of ``dtype`` values accumulates in: float32 at least.

    A bf16 return is coarse (8 significant bits: a step of 0.25 at 38), so summed in bf16
    the returns of a converged population, which differ by hundredths, collapse onto a few
    values and their ranking is close to random; summed in float32 they stay apart.

    Examples:
        >>> sum_dtype(torch.bfloat16), sum_dtype(torch.float64)
        (torch.float32, torch.float64)
    """
    return torch.promote_types(dtype, torch.float32)


def has_fast_bfloat16(device: torch.device) -> bool:
    """Whether ``device`` multiplies bf16 matrices in hardware: a CUDA GPU of compute
    capability 8.0 or more (Ampere and later), or a CPU with Intel AMX tiles."""
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.get_device_capability(device)[0] >= 8
    if device.type == "cpu":
        return "amx_bf16" in _cpu_flags()
    return False


@functools.cache
def _cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (Linux's ``/proc/cpuinfo``; empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def update_autocast(device: torch.device, dtype: torch.dtype) -> contextlib.AbstractContextManager:
    """The context a world-model update runs in: ``torch.autocast`` to ``dtype`` on
    ``device``, or nothing for float32 (parameters and gradients stay float32 either way).

    Examples:
        >>> with update_autocast(torch.device("cpu"), torch.bfloat16):
        ...     (torch.ones(2, 2) @ torch.ones(2, 2)).dtype
        torch.bfloat16
    """
    if dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)
