"""The study's figures: one per task like the paper's Figs. 4–5, and a summary grid."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from gradcem_torchrl.envs.render import save_figure
from gradcem_torchrl.study.aggregate import LABELS, PlannerSummary, StudyResults, task_summaries

__all__ = ["plot_study", "plot_summary", "plot_task"]


def draw_task(ax: Axes, task: str, summaries: dict[str, PlannerSummary | None]) -> None:
    """Mean ± std band over seeds against env steps, one line per planner, the random policy
    as a dashed line; planners with no finished cell are named in the legend as not run."""
    randoms = []
    for planner, summary in summaries.items():
        label = LABELS.get(planner, planner)
        if summary is None:
            ax.plot([], [], label=f"{label} (not run)")
            continue
        mean, std = np.asarray(summary.mean), np.nan_to_num(np.asarray(summary.std))
        (line,) = ax.plot(summary.marks, mean, marker="o", label=f"{label} (n={summary.n})")
        ax.fill_between(summary.marks, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        if not math.isnan(summary.random_return):
            randoms.append(summary.random_return)
    if randoms:
        ax.axhline(float(np.mean(randoms)), color="grey", linestyle="--", label="random")
    if all(summary is None for summary in summaries.values()):
        ax.text(0.5, 0.5, "not run", ha="center", va="center", transform=ax.transAxes)
        ax.set_xticks([])
        ax.set_yticks([])
    ax.set_title(task)
    ax.set_xlabel("Env steps")
    ax.set_ylabel("Eval return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")


def plot_task(results: StudyResults, task: str, path: Path) -> Path:
    """One task's learning curves (mean ± one std over seeds)."""
    fig = Figure(figsize=(6, 4))
    draw_task(fig.add_subplot(), task, task_summaries(results, task))
    fig.tight_layout()
    return save_figure(fig, path)


def plot_summary(results: StudyResults, path: Path) -> Path:
    """Every task of the grid, one panel each (three a row)."""
    tasks = results.grid.tasks
    columns = min(3, len(tasks))
    rows = math.ceil(len(tasks) / columns)
    fig = Figure(figsize=(5 * columns, 3.6 * rows))
    axes = fig.subplots(rows, columns, squeeze=False).ravel()
    for ax, task in zip(axes, tasks, strict=False):
        draw_task(ax, task, task_summaries(results, task))
    for ax in axes[len(tasks) :]:
        ax.set_visible(False)
    fig.suptitle(f"Study {results.grid.name}: eval return, mean ± std over seeds")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_study(results: StudyResults, out: Path) -> list[Path]:
    """``OUT/summary.png`` and ``OUT/TASK.png`` for every task with a finished cell."""
    written = [plot_summary(results, out / "summary.png")]
    for task in results.grid.tasks:
        if any(results.curves.get((task, p)) for p in results.grid.planners):
            written.append(plot_task(results, task, out / f"{task}.png"))
    return written
