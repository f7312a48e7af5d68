"""Steps given one at a time, held until a flush encodes them together; the checks that
refuse a step before anything of it is kept; and the exact array comparison the episode
writer checks TorchRL's layout with."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from gradcem_torchrl.logging.dtypes import describe

__all__ = ["Spec", "StepBuffer", "check_arrays", "equal_arrays"]

Spec = tuple[tuple[int, ...], np.dtype]
"""An entry's shape (without the step dimension) and numpy dtype."""


class StepBuffer:
    """Steps given one at a time, copied into one preallocated ``[capacity, ...]`` array per
    logged entry until they are encoded together.

    Args:
        specs (dict): every entry's shape and dtype (steps are checked against them before
            they are added: see :func:`check_arrays`).
        capacity (int): the steps it holds at most.
    """

    def __init__(self, specs: Mapping[tuple, Spec], capacity: int) -> None:
        self.arrays = {k: np.empty((capacity, *s), dtype) for k, (s, dtype) in specs.items()}
        self.capacity = capacity
        self.count = 0

    def add(self, step: Mapping[tuple, np.ndarray]) -> None:
        """Copies ``step`` (checked: every entry, of its shape and dtype) into the next slot."""
        i = self.count
        for key, array in self.arrays.items():
            array[i] = step[key]
        self.count = i + 1

    def take(self) -> tuple[dict[tuple, np.ndarray], int]:
        """The buffered steps (views, valid until the next :meth:`add`), and their count."""
        n, self.count = self.count, 0
        return {k: v[:n] for k, v in self.arrays.items()}, n


def check_arrays(
    specs: Mapping[tuple, Spec],
    arrays: Mapping[tuple, np.ndarray],
    path: Path,
    first: int,
    n: int | None = None,
) -> None:
    """Refuses arrays that miss an entry of ``specs`` or hold one of another shape or dtype
    (a cast would change the logged values, e.g. int64 300 into uint8).

    Args:
        specs (dict): the episode's entries (those of its first step).
        arrays (dict): one step (``n=None``) or ``[n, ...]`` steps.
        path (Path): the episode's file, and ``first`` the index of the (first) step, for
            the message.
        first (int): see ``path``.
        n (int, optional): how many steps ``arrays`` hold along a leading dimension.

    Examples:
        >>> specs = {("action",): ((1,), np.dtype(np.uint8))}
        >>> check_arrays(specs, {("action",): np.array([300])}, Path("e.mcap"), 1)
        Traceback (most recent call last):
        ...
        ValueError: e.mcap, step 1: ('action',) has dtype int64; the episode's steps have uint8 ...
    """
    for key, (shape, dtype) in specs.items():
        value = arrays.get(key)
        if value is None:
            raise KeyError(
                f"{_where(path, first, n)}: the step has no {key}, which the episode records"
            )
        given = value.shape if n is None else value.shape[1:]
        if given != shape:
            raise ValueError(
                f"{_where(path, first, n)}: {key} has shape {tuple(given)}; the episode's steps "
                f"have {shape}"
            )
        if value.dtype != dtype:
            raise ValueError(
                f"{_where(path, first, n)}: {key} has dtype {describe(value.dtype)}; the "
                f"episode's steps have {describe(dtype)} (the first step's): cast it, values "
                "are never cast silently"
            )


def _where(path: Path, first: int, n: int | None) -> str:
    return f"{path}, step {first}" if n is None else f"{path}, steps {first}..{first + n - 1}"


def equal_arrays(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal values (NaN equal to NaN). Compares the bytes first: one ``memcmp`` for the
    usual case of a copy, where ``np.array_equal`` costs tens of µs per call."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return a.shape == b.shape and np.array_equal(a, b)
    if a.tobytes() == b.tobytes():
        return True
    return np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
