"""Steps given one at a time, held until a flush encodes them together, and the exact array
comparison the episode writer checks TorchRL's layout with."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

__all__ = ["StepBuffer", "equal_arrays"]


class StepBuffer:
    """Steps given one at a time, copied into one preallocated ``[capacity, ...]`` array per
    logged entry until they are encoded together."""

    def __init__(self, first: Mapping[tuple, np.ndarray], capacity: int) -> None:
        self.arrays = {k: np.empty((capacity, *v.shape), v.dtype) for k, v in first.items()}
        self.capacity = capacity
        self.count = 0

    def add(self, step: Mapping[tuple, np.ndarray], path: Path, written: int) -> None:
        """Copies ``step`` into the next slot (``written``: the episode's steps before the
        buffered ones, for the error message). A step of another shape is refused whole: the
        slot it half filled is not counted."""
        i = self.count
        for key, array in self.arrays.items():
            value = step[key]
            if value.shape != array.shape[1:]:
                raise ValueError(
                    f"{path}, step {written + i}: {key} has shape {tuple(value.shape)}; the "
                    f"episode's steps have {tuple(array.shape[1:])}"
                )
            array[i] = value
        self.count = i + 1

    def take(self) -> tuple[dict[tuple, np.ndarray], int]:
        """The buffered steps (views, valid until the next :meth:`add`), and their count."""
        n, self.count = self.count, 0
        return {k: v[:n] for k, v in self.arrays.items()}, n


def equal_arrays(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal values (NaN equal to NaN). Compares the bytes first: one ``memcmp`` for the
    usual case of a copy, where ``np.array_equal`` costs tens of µs per call."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return a.shape == b.shape and np.array_equal(a, b)
    if a.tobytes() == b.tobytes():
        return True
    return np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
