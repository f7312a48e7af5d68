"""The action space a planner searches: its dimension, its bounds and where a search starts."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor
from torchrl.data import Bounded, TensorSpec

__all__ = ["Bounds", "action_dim", "search_bounds"]

Bounds = Literal["clamp", "none"]
"""``"clamp"``: candidates are kept in the action spec's bounds; ``"none"``: unclamped."""


def action_dim(spec: TensorSpec, batch_size: torch.Size) -> int:
    """A, of an action spec ``[*env_batch, A]`` of floats; anything else is refused.

    Examples:
        >>> from torchrl.data import Bounded
        >>> action_dim(Bounded(-1.0, 1.0, shape=(4, 2)), torch.Size([4]))
        2
    """
    action_shape = spec.shape[len(batch_size) :]
    if len(action_shape) != 1:
        raise ValueError(
            f"Planners expect a flat action vector, got an action spec of shape "
            f"{tuple(spec.shape)} for env batch size {tuple(batch_size)}."
        )
    if not spec.dtype.is_floating_point:
        raise ValueError(
            f"Planners search continuous actions; the action spec "
            f"{type(spec).__name__} has dtype {spec.dtype} (a discrete action space)."
        )
    return action_shape[0]


def search_bounds(
    spec: TensorSpec, dim: int, mode: Bounds
) -> tuple[Tensor | None, Tensor | None, Tensor]:
    """``low``, ``high`` (``None`` for none) and the search's starting point ``centre`` of the
    action spec ``spec`` (``dim`` actions): ``[A]`` each, or, when a batched env's rows have
    bounds of their own, ``centre`` ``[*env.batch_size, 1, A]`` (against means
    ``[*batch, H, A]``) and ``low``/``high`` ``[*env.batch_size, 1, 1, A]`` (against
    candidates ``[*batch, G, H, A]``).

    Examples:
        >>> from torchrl.data import Bounded
        >>> low, high, centre = search_bounds(Bounded(0.0, 2.0, shape=(1,)), 1, "clamp")
        >>> low.tolist(), high.tolist(), centre.tolist()
        ([0.0], [2.0], [1.0])
    """
    dtype, device = spec.dtype, spec.device
    if not isinstance(spec, Bounded):
        return None, None, torch.zeros(dim, dtype=dtype, device=device)
    low, high = (_per_row(b, dim) for b in (spec.space.low, spec.space.high))
    # The midpoint where both bounds are finite; else the point of [low, high] nearest 0.
    # A bound at half the dtype's range or beyond stands for "none" (TorchRL's Unbounded
    # shows ±finfo.max): the midpoint of [0, finfo.max] is no place to start a search.
    limit = torch.finfo(dtype).max / 2
    finite = (low.abs() < limit) & (high.abs() < limit)
    centre = torch.where(finite, (low + high) / 2, torch.zeros_like(low).clamp(low, high))
    if mode == "none":
        return None, None, centre
    if low.dim() > 1:  # [*env_batch, 1, 1, A], against candidates [*env_batch, G, H, A]
        low, high = low.unsqueeze(-2), high.unsqueeze(-2)
    return low, high, centre


def _per_row(bound: Tensor, dim: int) -> Tensor:
    """A spec's bound of shape ``[*env_batch, A]`` as ``[A]`` when every row holds the same
    one, else as ``[*env_batch, 1, A]`` (a row per batch entry, broadcast over the horizon)."""
    rows = bound.reshape(-1, dim)
    if bool((rows == rows[0]).all()):
        return rows[0]
    return bound.unsqueeze(-2)
