"""The dtypes a ``gradcem_torchrl.logging.Tensor`` message carries, and how arrays of each
travel as numpy arrays: as themselves, or (``bfloat16``, which numpy lacks) as their bits."""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "BFLOAT16",
    "DTYPES",
    "as_float64",
    "check_dtype",
    "describe",
    "dtype_name",
    "numpy_dtype",
]

#: dtypes a ``Tensor`` message may carry (numpy names, and ``bfloat16``) and their torch ones.
DTYPES: dict[str, torch.dtype] = {
    name: getattr(torch, name)
    for name in (
        "bool",
        "uint8",
        "int8",
        "int16",
        "int32",
        "int64",
        "float16",
        "float32",
        "float64",
        "bfloat16",
    )
}
#: how ``bfloat16`` arrays travel as numpy arrays (numpy has no bfloat16): their 16 bits,
#: unchanged, in a one-field structured dtype that equals no other dtype, so a step of
#: another dtype is still told apart.
BFLOAT16 = np.dtype([("bfloat16", "<u2")])


def dtype_name(dtype: np.dtype) -> str:
    """The name a ``Tensor`` message gives arrays of ``dtype``; refuses dtypes it cannot carry.

    Examples:
        >>> dtype_name(np.float32), dtype_name(BFLOAT16)
        ('float32', 'bfloat16')
        >>> dtype_name(np.complex64)
        Traceback (most recent call last):
        ...
        TypeError: cannot log arrays of dtype complex64; supported: bfloat16, bool, ...
    """
    name = describe(dtype)
    if name not in DTYPES:
        raise TypeError(
            f"cannot log arrays of dtype {name}; supported: {', '.join(sorted(DTYPES))}"
        )
    return name


def describe(dtype: np.dtype) -> str:
    """The dtype's name, supported or not (``bfloat16`` for :data:`BFLOAT16`)."""
    dtype = np.dtype(dtype)
    return "bfloat16" if dtype == BFLOAT16 else dtype.name


def numpy_dtype(name: str) -> np.dtype:
    """The (little-endian) numpy dtype of a ``Tensor`` message's ``dtype`` name.

    Examples:
        >>> numpy_dtype("int16").str, numpy_dtype("bfloat16") == BFLOAT16
        ('<i2', True)
    """
    if name not in DTYPES:
        raise ValueError(f"unknown tensor dtype {name!r}")
    return BFLOAT16 if name == "bfloat16" else np.dtype(name).newbyteorder("<")


def as_float64(array: np.ndarray) -> np.ndarray:
    """The values of an array in float64 (``bfloat16`` ones from their bits).

    Examples:
        >>> bits = np.array([0x3FC0, 0xC000], np.uint16).view(BFLOAT16)  # 1.5, -2.0
        >>> as_float64(bits).tolist()
        [1.5, -2.0]
    """
    if array.dtype == BFLOAT16:
        bits = array["bfloat16"].astype(np.uint32) << 16
        return bits.view(np.float32).astype(np.float64)
    return np.asarray(array, np.float64)


def check_dtype(array: np.ndarray, dtype: np.dtype, name: str) -> None:
    """Refuses arrays of another dtype: a cast would change the logged values."""
    if array.dtype != dtype and array.dtype.newbyteorder("<") != dtype:
        raise ValueError(
            f"{name or 'tensor'}: expected {describe(dtype)} arrays, got "
            f"{describe(array.dtype)} (cast it before logging; values are never cast)"
        )
