"""Argument types shared by the command lines: bad numbers are an argparse error naming them."""

from __future__ import annotations

import argparse

__all__ = ["non_negative_int", "positive_int", "task_name"]


def positive_int(text: str) -> int:
    """An ``int`` of at least 1.

    Examples:
        >>> positive_int("3")
        3
    """
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def non_negative_int(text: str) -> int:
    """An ``int`` of at least 0."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text}")
    return value


def task_name(text: str) -> str:
    """A task :func:`~gradcem_torchrl.envs.check_task` accepts (PlaNet's, any DMC task, a
    Gymnasium id)."""
    from gradcem_torchrl.envs import check_task

    try:
        return check_task(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
