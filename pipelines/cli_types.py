"""Argument types shared by the command lines: bad numbers are an argparse error naming them."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = [
    "OFF",
    "add_figure_arguments",
    "device_name",
    "figure_file",
    "figure_labels",
    "keyword_value",
    "non_negative_int",
    "optional_float",
    "out_file",
    "out_folder",
    "positive_int",
    "seed_value",
    "task_name",
]

FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")
"""What a figure may be saved as (matplotlib picks the format from the suffix)."""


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


SEED_LIMIT = 2**31
"""Seeds are below this: an env's NumPy seed (below 2**32) is offset from its run's seed."""


def seed_value(text: str) -> int:
    """A seed: an ``int`` in ``[0, 2**31)``, what torch, NumPy and the envs all take (a run's
    env seeds are offset from it), refused before anything is made.

    Examples:
        >>> seed_value("12345")
        12345
    """
    value = _int(text)
    if not 0 <= value < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"expected a seed in [0, 2**31), got {text}")
    return value


def point_mass_dims(text: str) -> int:
    """The point mass's ``D``: an ``int`` of at least 2 (its obstacles act on dims 0-1).

    Examples:
        >>> point_mass_dims("5")
        5
    """
    value = _int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(
            f"expected a dimension of at least 2 (the obstacles act on dims 0-1), got {text}"
        )
    return value


OFF = "none"
"""What :func:`optional_float` returns for ``none``: set the field to ``None``, which an
argument left out (``None`` too) could not say."""


def optional_float(text: str) -> float | str:
    """A ``float``, or :data:`OFF` for ``none`` (any case): a setting turned off.

    Examples:
        >>> optional_float("0.8"), optional_float("None")
        (0.8, 'none')
    """
    if text.lower() == OFF:
        return OFF
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or none, got {text!r}") from None


def out_folder(text: str) -> Path:
    """A folder to write into: missing (it is made) or a folder, never a file or a path under
    one; checked before a long job runs, so that its results are not lost at the end.

    Examples:
        >>> out_folder("results/bench")
        PosixPath('results/bench')
    """
    path = Path(text)
    for candidate in (path, *path.parents):
        if candidate.exists():
            if not candidate.is_dir():
                raise argparse.ArgumentTypeError(f"{candidate} is a file, not a folder")
            break
    return path


def figure_file(text: str) -> Path:
    """A figure's file: an image suffix (else matplotlib would add ``.png`` to the name it
    was given), not an existing folder, under no file.

    Examples:
        >>> figure_file("plots/curve.png")
        PosixPath('plots/curve.png')
    """
    path = Path(text)
    if path.suffix.lower() not in FIGURE_SUFFIXES:
        raise argparse.ArgumentTypeError(
            f"{text}: give a figure file ending in {', '.join(FIGURE_SUFFIXES)}"
        )
    return out_file(text, "figure file")


def out_file(text: str, what: str = "file") -> Path:
    """A file to write: not an existing folder, under no file; checked before a long job
    runs, so that its results are not lost at the end.

    Examples:
        >>> out_file("results/eval.json")
        PosixPath('results/eval.json')
    """
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder, not a {what}")
    out_folder(str(path.parent))
    return path


def add_figure_arguments(parser: argparse.ArgumentParser, inputs: str, what: str) -> None:
    """``inputs`` (one or more paths: ``what``), ``--labels`` (one per input), ``--out`` (the
    figure) and ``--title``: the arguments of a command that plots inputs side by side."""
    parser.add_argument(inputs, type=Path, nargs="+", help=what)
    parser.add_argument("--labels", nargs="+", help="one per input (default: from its path)")
    parser.add_argument("--out", type=figure_file, required=True, help="the figure (.png)")
    parser.add_argument("--title", default="")


def figure_labels(prog: str, labels: list[str] | None, defaults: list[str], noun: str) -> list[str]:
    """The labels of a figure's inputs: ``labels`` as given, else ``defaults``; one per input
    (``noun``: what an input is, plural), all different (one curve or column per label: a
    second input of the same label would be dropped), else ``SystemExit`` naming the problem.

    Examples:
        >>> figure_labels("plot", None, ["a", "b"], "runs")
        ['a', 'b']
        >>> figure_labels("plot", ["x"], ["a", "b"], "runs")
        Traceback (most recent call last):
        SystemExit: plot: error: 1 labels for 2 runs: give one each.
    """
    labels = labels or defaults
    if len(labels) != len(defaults):
        raise SystemExit(
            f"{prog}: error: {len(labels)} labels for {len(defaults)} {noun}: give one each."
        )
    repeated = sorted({label for label in labels if labels.count(label) > 1})
    if repeated:
        raise SystemExit(
            f"{prog}: error: the label(s) {', '.join(repeated)} name more than one of the "
            f"{noun}: give --labels, one each, all different."
        )
    return labels


def task_name(text: str) -> str:
    """A task :func:`~gradcem_torchrl.envs.check_task` accepts (PlaNet's, any DMC task, a
    Gymnasium id)."""
    from gradcem_torchrl.envs import check_task

    try:
        return check_task(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def device_name(text: str) -> str:
    """A device torch reads and this machine has (``cuda`` only where CUDA is), checked
    before a benchmark measures anything.

    Examples:
        >>> device_name("cpu")
        'cpu'
    """
    from gradcem_torchrl.training.builders import resolve_device

    try:
        resolve_device(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return text


def keyword_value(text: str) -> tuple[str, bool | int | float | str | None]:
    """``NAME=VALUE``, the value read as JSON (``false``, ``3``, ``0.5``, ``null``, ``"x"``)
    or else as a string: one ``(name, value)`` pair of ``EnvConfig.gymnasium_kwargs``.

    Examples:
        >>> keyword_value("terminate_when_unhealthy=false"), keyword_value("mode=fast")
        (('terminate_when_unhealthy', False), ('mode', 'fast'))
    """
    name, sep, raw = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    if isinstance(value, (list, dict)):
        raise argparse.ArgumentTypeError(
            f"{name.strip()}: a value is a bool, number, string or null, got {raw!r}"
        )
    return name.strip(), value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
