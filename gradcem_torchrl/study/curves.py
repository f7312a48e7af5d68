"""A cell's result files: its learning curve (CSV with a header) and its cross-evaluation.

Both are small text files meant for git. Each is written to a temporary file and renamed
into place, the curve's last line being a completion marker, so a file that exists is
whole; one that cannot be read is a :class:`ResultFileError` naming it and the problem,
never recomputed or overwritten.

The curve file::

    # gradcem-torchrl study curve v1
    # cell: {"grid": "debug", "planner": "cem", "seed": 0, "task": "cartpole-swingup"}
    # config: {...the cell's configuration summary...}
    # random_return: 4.49
    env_steps,episodes,eval_return,train_return,wall_s,planning_ms
    40,2,12.3,1.92,3.1,16.9
    # complete: 1 rows
"""

from __future__ import annotations

import itertools
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gradcem_torchrl.files import write_atomic

__all__ = [
    "COLUMNS",
    "Curve",
    "CurvePoint",
    "LegacyCrossWarning",
    "ResultFileError",
    "read_cross",
    "read_curve",
    "write_atomic",
    "write_cross",
    "write_curve",
]

VERSION = "# gradcem-torchrl study curve v1"
CROSS_VERSION = "gradcem-torchrl study cross-evaluation v1"
COLUMNS = ("env_steps", "episodes", "eval_return", "train_return", "wall_s", "planning_ms")
"""The curve's columns: env steps and episodes collected when the evaluation ran, its mean
return over the deterministic episodes, the last collected episode's return, the cell's
wall-clock seconds so far, and the evaluation's planning milliseconds per action."""
COMPLETE = "# complete: "


class ResultFileError(ValueError):
    """A study result file that is unreadable, incomplete or of another configuration.

    Args:
        path: the file.
        problem: what is wrong with it.
    """

    def __init__(self, path: Path, problem: str) -> None:
        super().__init__(
            f"{path}: {problem}. Fix or delete the file (deleting it reruns the cell's "
            "bookkeeping from its run folder)."
        )
        self.path = path
        self.problem = problem


@dataclass(frozen=True)
class CurvePoint:
    """One evaluation of a cell (one row of its curve file)."""

    env_steps: int
    """Env steps collected when the evaluation ran."""
    episodes: int
    """Episodes collected when the evaluation ran."""
    eval_return: float
    """Mean return of the evaluation's deterministic episodes."""
    train_return: float
    """Return of the last collected (noisy) episode."""
    wall_s: float
    """Wall-clock seconds the cell's training had run when this evaluation was logged, over
    all its sessions (``nan``: not measured); the last row's leaves out the final save and
    the cross-evaluation after it."""
    planning_ms: float
    """Planning milliseconds per action in the evaluation."""


@dataclass(frozen=True)
class Curve:
    """A cell's learning curve with the header that identifies it.

    Examples:
        >>> import tempfile
        >>> curve = Curve({"task": "pendulum"}, {"episodes": 2}, -1200.0,
        ...               (CurvePoint(200, 2, -900.5, -1000.0, 3.5, 12.0),))
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = write_curve(curve, Path(tmp) / "seed-0.csv")
        ...     read_curve(path) == curve
        True
    """

    cell: dict[str, Any]
    """``grid``, ``task``, ``planner`` and ``seed``."""
    config: dict[str, Any]
    """The configuration summary (:meth:`~gradcem_torchrl.study.grid.Cell.summary`)."""
    random_return: float
    """Mean return of the random seed episodes (``nan``: unknown)."""
    points: tuple[CurvePoint, ...] = field(default=())
    """The evaluations, in order."""

    def column(self, name: str) -> list[float]:
        """One column's values (:data:`COLUMNS`)."""
        return [float(getattr(point, name)) for point in self.points]

    def __eq__(self, other: object) -> bool:  # nan == nan here: a round trip is equal
        return isinstance(other, Curve) and _text(self) == _text(other)

    __hash__ = None  # type: ignore[assignment]


def _number(value: float) -> str:
    return str(value) if isinstance(value, int) else f"{value:.6g}"


def _text(curve: Curve) -> str:
    lines = [
        VERSION,
        f"# cell: {json.dumps(curve.cell, sort_keys=True)}",
        f"# config: {json.dumps(curve.config, sort_keys=True)}",
        f"# random_return: {_number(curve.random_return)}",
        ",".join(COLUMNS),
    ]
    for point in curve.points:
        lines.append(",".join(_number(getattr(point, name)) for name in COLUMNS))
    lines.append(f"{COMPLETE}{len(curve.points)} rows")
    return "\n".join(lines) + "\n"


def write_curve(curve: Curve, path: Path) -> Path:
    """Writes ``curve`` atomically to ``path``, its completion marker last."""
    return write_atomic(path, _text(curve))


def _read_text(path: Path) -> str:
    """The file's text; a file that is not UTF-8 text is a :class:`ResultFileError`."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        reason = f"not a text file ({error.reason} at byte {error.start})"
        raise ResultFileError(path, reason) from None


def read_curve(path: Path) -> Curve:
    """Reads a curve file.

    Raises:
        ResultFileError: the file is unparsable, lacks its header or marker, has a wrong
            column line, a row with missing or non-numeric fields, a row count that
            disagrees with its marker, or rows out of training order.
    """
    lines = _read_text(path).splitlines()
    if len(lines) < 6 or lines[0] != VERSION:
        raise ResultFileError(path, f"not a curve file (its first line is not {VERSION!r})")
    cell = _json_line(path, lines[1], "# cell: ")
    config = _json_line(path, lines[2], "# config: ")
    random_return = _float(path, _after(path, lines[3], "# random_return: "), "random_return")
    if lines[4] != ",".join(COLUMNS):
        raise ResultFileError(path, f"wrong column line {lines[4]!r} (expected {COLUMNS})")
    if not lines[-1].startswith(COMPLETE):
        raise ResultFileError(path, "incomplete: no completion marker on its last line")
    rows = lines[5:-1]
    marker = f"{COMPLETE}{len(rows)} rows"
    if lines[-1] != marker:
        raise ResultFileError(path, f"{len(rows)} rows but the marker says {lines[-1]!r}")
    points = tuple(_point(path, number, row) for number, row in enumerate(rows, start=6))
    _check_order(path, points)
    return Curve(cell, config, random_return, points)


def _check_order(path: Path, points: tuple[CurvePoint, ...]) -> None:
    """Refuses evaluations that are not in the order training makes them: env steps rising
    strictly, episodes never falling (interpolating onto common marks needs the first)."""
    for number, (before, point) in enumerate(itertools.pairwise(points), start=7):
        if point.env_steps <= before.env_steps or point.episodes < before.episodes:
            raise ResultFileError(
                path,
                f"line {number}: evaluations must come in training order (env_steps rising, "
                f"episodes never falling), but {point.env_steps} env steps / {point.episodes} "
                f"episodes follow {before.env_steps} / {before.episodes}",
            )


def _after(path: Path, line: str, prefix: str) -> str:
    if not line.startswith(prefix):
        raise ResultFileError(path, f"expected a line starting {prefix!r}, got {line!r}")
    return line[len(prefix) :]


def _json_line(path: Path, line: str, prefix: str) -> dict[str, Any]:
    try:
        value = json.loads(_after(path, line, prefix))
    except json.JSONDecodeError as error:
        raise ResultFileError(path, f"unparsable {prefix.strip('# :')} line ({error})") from None
    if not isinstance(value, dict):
        raise ResultFileError(path, f"the {prefix.strip('# :')} line is not a JSON object")
    return value


def _float(path: Path, text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ResultFileError(path, f"{what}: {text!r} is not a number") from None


def _point(path: Path, number: int, row: str) -> CurvePoint:
    values = row.split(",")
    if len(values) != len(COLUMNS):
        raise ResultFileError(
            path, f"line {number} has {len(values)} fields, expected {len(COLUMNS)}: {row!r}"
        )
    where = f"line {number}"
    steps, episodes = (_float(path, values[i], f"{where}, {COLUMNS[i]}") for i in (0, 1))
    if not (steps.is_integer() and episodes.is_integer()):
        raise ResultFileError(path, f"{where}: env_steps and episodes must be integers")
    rest = [_float(path, values[i], f"{where}, {COLUMNS[i]}") for i in range(2, len(COLUMNS))]
    if not math.isfinite(rest[0]):
        raise ResultFileError(path, f"{where}: eval_return is not a finite number")
    return CurvePoint(int(steps), int(episodes), *rest)


def write_cross(
    path: Path,
    cell: dict[str, Any],
    results: dict[str, dict[str, Any]],
    *,
    model: dict[str, Any] | None = None,
) -> Path:
    """Writes a cross-evaluation (``planner -> {returns, return_mean, planning_ms, ...}``) of
    ``cell``'s model (``model``: what identifies it, e.g. its checkpoint's counters)."""
    document = {"version": CROSS_VERSION, "cell": cell, "model": model, "results": results}
    return write_atomic(path, json.dumps(document, indent=1, sort_keys=True) + "\n")


def read_cross(
    path: Path, cell: dict[str, Any] | None = None, *, model: dict[str, Any] | None = None
) -> dict[str, dict[str, Any]]:
    """The ``planner -> result`` mapping of a cross-evaluation file (of ``cell`` and of
    ``model``, when given: what :func:`write_cross` recorded).

    Raises:
        ResultFileError: unparsable, of another version, cell or model, or a result without
            a finite ``return_mean`` and a list of finite ``returns``.
    """
    try:
        document = json.loads(_read_text(path))
    except json.JSONDecodeError as error:
        raise ResultFileError(path, f"unparsable JSON ({error})") from None
    if not isinstance(document, dict) or document.get("version") != CROSS_VERSION:
        raise ResultFileError(path, f"not a cross-evaluation file ({CROSS_VERSION!r})")
    if cell is not None and document.get("cell") != cell:
        raise ResultFileError(path, f"of another cell ({document.get('cell')}, not {cell})")
    if model is not None:
        _check_model(path, document.get("model"), model)
    results = document.get("results")
    if not isinstance(results, dict) or not results:
        raise ResultFileError(path, "no results")
    for planner, result in results.items():
        if not isinstance(result, dict) or not {"return_mean", "returns"} <= set(result):
            raise ResultFileError(path, f"the result of {planner!r} lacks return_mean/returns")
        returns = result["returns"]
        numbers = [result["return_mean"], *returns] if isinstance(returns, list) else []
        if not returns or not all(_finite_number(value) for value in numbers):
            raise ResultFileError(
                path, f"the result of {planner!r} holds a return that is not a finite number"
            )
    return results


class LegacyCrossWarning(UserWarning):
    """A cross-evaluation file written before they named their checkpoint: it is checked
    on the checkpoint's counters only."""


def _check_model(path: Path, recorded: Any, model: dict[str, Any]) -> None:
    """Refuses a cross-evaluation of another model than ``model``. A file that predates the
    checkpoint digest (``checkpoint``) is compared on the counters, with a warning."""
    legacy = isinstance(recorded, dict) and "checkpoint" in model and "checkpoint" not in recorded
    expected = {k: v for k, v in model.items() if k != "checkpoint"} if legacy else model
    if recorded != expected:
        shown = recorded or "not recorded"
        raise ResultFileError(path, f"of another model ({shown}, the run's is {model})")
    if legacy:
        warnings.warn(
            f"{path} predates cross-evaluation files that name their checkpoint: it is "
            "taken for the run's model on the checkpoint's counters only.",
            LegacyCrossWarning,
            stacklevel=4,
        )


def _finite_number(value: Any) -> bool:
    real = isinstance(value, int | float) and not isinstance(value, bool)
    return real and math.isfinite(value)
