"""Learning curves of training runs, read from their CSV logs: figures and tables.

A run folder's ``logs/scalars`` hold what :func:`~gradcem_torchrl.training.train` (or
offline training) logged: the evaluation returns and each collected episode's return at env
steps, and the losses. This module reads them back (:func:`read_run_curves`) and draws one
figure for several runs (:func:`plot_runs`), e.g. two precisions of one preset.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from matplotlib.axes import Axes
from matplotlib.figure import Figure

from gradcem_torchrl.training.config import config_from_dict
from gradcem_torchrl.training.layout import RunFolder

__all__ = ["RunCurves", "curves_table", "plot_runs", "read_run_curves", "write_curve_csvs"]

Rows = list[tuple[int, float]]


@dataclass(frozen=True)
class RunCurves:
    """One run's logged curves, each ``(env step, value)`` rows in logging order."""

    eval_return: Rows
    """Mean deterministic evaluation return."""
    collect_return: Rows
    """Each collected episode's return."""
    loss: list[tuple[int, float]]
    """``(updates, loss)``: the world-model loss, every ``log.every_updates`` updates."""


def read_run_curves(run_dir: Path) -> RunCurves:
    """The curves of the run in ``run_dir``.

    Raises:
        FileNotFoundError: ``run_dir`` holds no training logs (not a run folder, or a run
            that died before logging), or no ``config.json``.
        ValueError: a log line or the ``config.json`` that cannot be read.
    """
    folder = RunFolder(Path(run_dir))
    losses = [value for _, value in folder.scalars("train/loss")]
    collected = folder.scalars("collect/episode_return")
    if not (losses or collected):
        raise FileNotFoundError(
            f"{run_dir} holds no training logs ({folder.logs / 'scalars'} has no losses or "
            "collected returns): pass a run folder of pipelines.train."
        )
    if not folder.config_file.exists():
        raise FileNotFoundError(
            f"{folder.config_file} is missing: the run's logging period (log.every_updates) "
            "places its losses; runs of pipelines.train write it."
        )
    try:
        saved = json.loads(folder.config_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{folder.config_file} is unreadable ({error})") from None
    every = config_from_dict(saved).log.every_updates
    return RunCurves(
        eval_return=folder.scalars("eval/return_mean"),
        collect_return=collected,
        loss=[(every * (index + 1), value) for index, value in enumerate(losses)],
    )


def plot_runs(runs: Mapping[str, RunCurves], path: Path, *, title: str = "") -> Path:
    """Evaluation returns (markers) over collected ones (faint) against env steps, and the
    loss against updates: one colour per run; runs without returns (offline training) get
    the loss panel only. Returns ``path``."""
    with_returns = any(curves.eval_return or curves.collect_return for curves in runs.values())
    figure = Figure(figsize=(11 if with_returns else 6, 4), layout="constrained")
    axes = figure.subplots(1, 2 if with_returns else 1, squeeze=False)[0]
    loss = axes[-1]
    for index, (label, curves) in enumerate(runs.items()):
        colour = f"C{index}"
        if with_returns:
            _draw_returns(axes[0], label, curves, colour)
        if curves.loss:
            steps, values = zip(*curves.loss, strict=True)
            loss.plot(steps, values, color=colour, label=label)
    if with_returns:
        axes[0].set_xlabel("Env steps")
        axes[0].set_ylabel("Return (faint: collected episodes)")
        axes[0].grid(alpha=0.3)
        axes[0].legend(fontsize="small")
    loss.set_xlabel("Updates")
    loss.set_ylabel("World-model loss")
    loss.set_yscale("log")
    loss.grid(alpha=0.3)
    loss.legend(fontsize="small")
    if title:
        figure.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    return path


def _draw_returns(ax: Axes, label: str, curves: RunCurves, colour: str) -> None:
    if curves.collect_return:
        steps, values = zip(*curves.collect_return, strict=True)
        ax.plot(steps, values, color=colour, alpha=0.3, linewidth=1)
    if curves.eval_return:
        steps, values = zip(*curves.eval_return, strict=True)
        ax.plot(steps, values, color=colour, marker="o", label=f"{label}: evaluation")


def curves_table(runs: Mapping[str, RunCurves]) -> str:
    """A markdown table of the evaluation returns: one row per evaluation's env steps, one
    column per run (``–`` where a run has no evaluation there).

    Examples:
        >>> a = RunCurves([(100, 10.0), (200, 30.5)], [], [])
        >>> print(curves_table({"a": a, "b": RunCurves([(100, 12.0)], [], [])}))
        | env steps | a | b |
        |---|---|---|
        | 100 | 10.0 | 12.0 |
        | 200 | 30.5 | – |
    """
    steps = sorted({step for curves in runs.values() for step, _ in curves.eval_return})
    lines = ["| env steps | " + " | ".join(runs) + " |", "|---|" + "---|" * len(runs)]
    for step in steps:
        cells = []
        for curves in runs.values():
            found = dict(curves.eval_return).get(step, math.nan)
            cells.append("–" if math.isnan(found) else f"{found:.1f}")
        lines.append(f"| {step} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_curve_csvs(curves: RunCurves, folder: Path) -> list[Path]:
    """``eval_return.csv`` and ``collect_return.csv`` (``env_steps,return``) in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, rows in (
        ("eval_return", curves.eval_return),
        ("collect_return", curves.collect_return),
    ):
        path = folder / f"{name}.csv"
        path.write_text("env_steps,return\n" + "".join(f"{s},{v}\n" for s, v in rows))
        written.append(path)
    return written
