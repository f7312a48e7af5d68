"""2-D rendering of :class:`~gradcem_torchrl.envs.PointMassEnv` (paper Figures 2 and 4).

Uses :class:`matplotlib.figure.Figure` directly (no ``pyplot``), so it works with any
backend, headless included.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from gradcem_torchrl.envs.point_mass import PointMassEnv

__all__ = ["render_point_mass", "save_figure"]

ArrayLike = np.ndarray | torch.Tensor
Trajectories = ArrayLike | Mapping[str, ArrayLike]


def _as_paths(paths: ArrayLike) -> np.ndarray:
    """``[T, D]`` or ``[N, T, D]`` array/tensor -> float numpy ``[N, T, 2]`` (dims 0-1)."""
    arr = torch.as_tensor(paths).detach().cpu().double().numpy()
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[-1] < 2:
        raise ValueError(f"trajectories must have shape [N, T, D] with D >= 2, got {arr.shape}")
    return arr[..., :2]


def _extent(env: PointMassEnv, groups: Mapping[str | None, np.ndarray]) -> tuple[float, float]:
    centres = env.centres.detach().cpu().double().numpy()
    lo = min(-0.5, float(centres.min()) - env.radius)
    hi = max(1.5, float(centres.max()) + env.radius)
    for paths in groups.values():
        finite = paths[np.isfinite(paths)]
        if finite.size:
            lo, hi = min(lo, float(finite.min()) - 0.05), max(hi, float(finite.max()) + 0.05)
    return lo, hi


def render_point_mass(
    env: PointMassEnv,
    trajectories: Trajectories | None = None,
    *,
    ax: Axes | None = None,
    resolution: int = 80,
    title: str | None = None,
) -> tuple[Figure, Axes]:
    """Draws the environment projected on dims 0-1, as in the paper's Figures 2 and 4.

    The reward field ``-‖p - 1_D‖²`` is shown as a ``coolwarm`` colour map with the
    other dims held at their goal value 1 (as the authors' ``draw_env_2d_proj`` does),
    obstacles as green circles, the goal ``1_D`` as a star, and optional trajectories
    as thin lines with small dots.

    Args:
        env (PointMassEnv): the environment (obstacle centres and radius are read from it).
        trajectories (array, Tensor or mapping, optional): positions ``[N, T, D]`` (or
            ``[T, D]``) drawn in black, or a mapping ``label -> [N, T, D]`` drawn with one
            colour and one legend entry per group (e.g. one per planner).
        ax (Axes, optional): axes to draw on; a new 5×5 inch figure is made if omitted.
        resolution (int): grid points per axis of the reward field. Defaults to 80.
        title (str, optional): axes title.

    Returns:
        ``(figure, axes)``.

    Reference: Bharadhwaj et al., L4DC 2020, Figures 2 and 4.

    Examples:
        >>> env = PointMassEnv.single_obstacle(dims=2)
        >>> paths = env.rollout_states(env.reset(), torch.randn(3, 50, 2))
        >>> fig, ax = render_point_mass(env, {"random": paths})
        >>> len(ax.patches)
        1
    """
    if isinstance(trajectories, Mapping):
        groups: dict[str | None, np.ndarray] = {k: _as_paths(v) for k, v in trajectories.items()}
    else:
        groups = {} if trajectories is None else {None: _as_paths(trajectories)}
    if ax is None:
        fig = Figure(figsize=(5, 5))
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    lo, hi = _extent(env, groups)
    _draw_reward_field(env, ax, lo, hi, resolution)
    _draw_obstacles_and_goal(env, ax)
    _draw_paths(ax, groups)
    if any(label is not None for label in groups):
        ax.legend(loc="lower right", fontsize="small")
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_aspect("equal")
    ax.set_xlabel("dim 0")
    ax.set_ylabel("dim 1")
    if title is not None:
        ax.set_title(title)
    return fig, ax


def _draw_reward_field(env: PointMassEnv, ax: Axes, lo: float, hi: float, resolution: int) -> None:
    """``-‖p - 1_D‖²`` on dims 0-1, the other dims held at the goal value 1."""
    axis = torch.linspace(lo, hi, resolution, dtype=torch.float64)
    grid_x, grid_y = torch.meshgrid(axis, axis, indexing="xy")
    points = torch.ones(resolution, resolution, env.dims, dtype=torch.float64)
    points[..., 0], points[..., 1] = grid_x, grid_y
    reward = -(points - 1.0).pow(2).sum(-1)
    mesh = ax.pcolormesh(grid_x.numpy(), grid_y.numpy(), reward.numpy(), cmap="coolwarm")
    ax.contour(grid_x.numpy(), grid_y.numpy(), reward.numpy(), cmap="seismic", linewidths=0.5)
    ax.figure.colorbar(mesh, ax=ax, fraction=0.046, pad=0.04, label="reward")


def _draw_obstacles_and_goal(env: PointMassEnv, ax: Axes) -> None:
    for centre in env.centres.detach().cpu().double().numpy():
        ax.add_patch(
            Circle(tuple(centre), env.radius, facecolor=(0.2, 1.0, 0.2, 0.35), edgecolor="lime")
        )
    ax.plot([1.0], [1.0], marker="*", color="gold", markeredgecolor="k", markersize=14, ls="")


def _draw_paths(ax: Axes, groups: Mapping[str | None, np.ndarray]) -> None:
    """Black paths, or one colour and legend entry per labelled group."""
    for i, (label, paths) in enumerate(groups.items()):
        colour = "k" if label is None else f"C{i}"
        for j, path in enumerate(paths):
            ax.plot(
                path[:, 0],
                path[:, 1],
                "-o",
                color=colour,
                linewidth=0.5,
                markersize=1.5,
                label=label if j == 0 else None,
            )


def save_figure(fig: Figure, path: str | Path, *, dpi: int = 100) -> Path:
    """Saves ``fig`` as a PNG (parent folders are created) and returns the path.

    Args:
        fig (Figure): e.g. the first output of :func:`render_point_mass`.
        path (str or Path): destination file.
        dpi (int): resolution. Defaults to 100.

    Examples:
        >>> import tempfile
        >>> fig, _ = render_point_mass(PointMassEnv.obstacle_grid(3))
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     out = save_figure(fig, Path(tmp) / "env.png")
        ...     print(out.name, out.stat().st_size > 0)
        env.png True
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight", format="png")
    return path
