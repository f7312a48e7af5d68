"""Figures of the toy experiments: reward vs sweep (Fig. 3) and trajectories (Figs. 2, 4)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from matplotlib.figure import Figure

from gradcem_torchrl.envs import PointMassEnv, render_point_mass, save_figure

__all__ = ["plot_sweep", "plot_trajectories"]

LABELS = {"cem": "CEM", "grad": "Grad", "gradcem": "Grad+CEM"}
X_LABELS = {"dims": "Dimension D", "grid_size": "Obstacle grid size N (N² obstacles)"}


def plot_sweep(
    summaries: Mapping[str, Sequence[Mapping[str, float]]],
    x_name: str,
    path: str | Path,
    *,
    title: str = "",
) -> Path:
    """Total reward (mean ± one standard deviation) per planner against the swept value.

    Args:
        summaries: ``planner -> [{"x", "mean", "std", ...}, ...]``.
        x_name: ``"dims"`` or ``"grid_size"``.
        path: where the PNG goes.
        title: the axes title.
    """
    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot()
    for name, points in summaries.items():
        xs = [p["x"] for p in points]
        ax.errorbar(
            xs,
            [p["mean"] for p in points],
            yerr=[p["std"] for p in points],
            label=LABELS.get(name, name),
            marker="o",
            capsize=3,
        )
    ax.set_xlabel(X_LABELS.get(x_name, x_name))
    ax.set_ylabel("Total reward (higher is better)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path)


def plot_trajectories(
    env: PointMassEnv,
    positions: Mapping[str, torch.Tensor],
    path: str | Path,
    *,
    max_paths: int = 10,
) -> Path:
    """One panel per planner with executed trajectories ``[runs, H + 1, D]`` (Figs. 2, 4)."""
    fig = Figure(figsize=(4.5 * len(positions), 4))
    axes = fig.subplots(1, len(positions), squeeze=False)
    for ax, (name, paths) in zip(axes[0], positions.items(), strict=True):
        render_point_mass(env, paths[:max_paths], ax=ax, title=LABELS.get(name, name))
    fig.tight_layout()
    return save_figure(fig, path)
