"""One typed configuration for every planner, and the factory that builds them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from torchrl.envs import EnvBase
from torchrl.modules.planners import MPCPlannerBase

from gradcem_torchrl.planners.ascent import GradientOptimizer
from gradcem_torchrl.planners.planners import CEMPlanner, GradCEMPlanner, GradPlanner
from gradcem_torchrl.planners.search import Rank

__all__ = ["PLANNER_NAMES", "PlannerConfig", "make_planner"]

PlannerName = Literal["gradcem", "cem", "grad"]
PLANNER_NAMES: tuple[str, ...] = ("gradcem", "cem", "grad")


@dataclass(frozen=True)
class PlannerConfig:
    """A planner and its budget. Defaults are PlaNet's budget with the authors' gradient step."""

    name: PlannerName = "gradcem"
    """``gradcem`` (Grad+CEM), ``cem`` or ``grad``."""
    horizon: int = 12
    """H: planned steps."""
    iterations: int = 10
    """T: search iterations per call."""
    candidates: int = 1000
    """G: population size."""
    top_k: int = 100
    """K: elites (CEM and Grad+CEM)."""
    grad_steps: int = 1
    """J: gradient steps per iteration (Grad and Grad+CEM)."""
    optimizer: GradientOptimizer = "rmsprop"
    """Gradient rule: ``sgd``, ``rmsprop`` (the authors' code) or ``adam``."""
    lr: float = 0.1
    """Gradient learning rate."""
    max_grad_norm: float | None = 1.0
    """Per-time-step action-gradient clip (``None``: off)."""
    rank: Rank = "rescore"
    """``rescore`` (Algorithm 1) or ``stale`` (the authors' code)."""
    init_std: float = 1.0
    """Standard deviation of the initial Gaussian."""
    min_std: float = 0.0
    """Floor of the refitted standard deviation (CEM and Grad+CEM)."""
    keep_elites: bool = False
    """CEM only: keep the top K in the population instead of redrawing all G."""
    warm_start: bool = False
    """Start each call from the previous plan shifted by one step."""


def make_planner(config: PlannerConfig, env: EnvBase) -> MPCPlannerBase:
    """Builds the planner ``config.name`` over the planning environment ``env``.

    Examples:
        >>> from gradcem_torchrl.envs import PointMassEnv
        >>> env = PointMassEnv.single_obstacle(dims=2)
        >>> type(make_planner(PlannerConfig(name="cem", horizon=50), env)).__name__
        'CEMPlanner'
    """
    budget = (env, config.horizon, config.iterations, config.candidates, config.top_k)
    common = dict(init_std=config.init_std, warm_start=config.warm_start)
    gradient = dict(
        grad_steps=config.grad_steps,
        optimizer=config.optimizer,
        lr=config.lr,
        max_grad_norm=config.max_grad_norm,
        rank=config.rank,
    )
    if config.name == "gradcem":
        return GradCEMPlanner(*budget, **gradient, **common, min_std=config.min_std)
    if config.name == "cem":
        return CEMPlanner(*budget, **common, min_std=config.min_std, keep_elites=config.keep_elites)
    if config.name == "grad":
        return GradPlanner(*budget, **gradient, **common)
    raise ValueError(f"Unknown planner {config.name!r}: choose one of {PLANNER_NAMES}.")
