"""One typed configuration for every planner, and the factory that builds them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import ValueOperator
from torchrl.modules.planners import CEMPlanner as TorchRLCEMPlanner
from torchrl.modules.planners import MPCPlannerBase, MPPIPlanner
from torchrl.objectives.value import TDLambdaEstimator

from gradcem_torchrl.planners.ascent import GradientOptimizer
from gradcem_torchrl.planners.planners import CEMPlanner, GradCEMPlanner, GradPlanner
from gradcem_torchrl.planners.search import ActOn, Rank

__all__ = ["PLANNER_NAMES", "PlannerConfig", "make_planner"]

PlannerName = Literal["gradcem", "cem", "grad", "torchrl_cem", "torchrl_mppi"]
PLANNER_NAMES: tuple[str, ...] = ("gradcem", "cem", "grad", "torchrl_cem", "torchrl_mppi")


@dataclass(frozen=True)
class PlannerConfig:
    """A planner and its budget: PlaNet's budget, and the settings of ``SETTINGS["default"]``
    (Adam, lr 0.1, warm start; chosen on the tuning data, see the README's receding-horizon
    section). ``with_settings(config, "authors")`` / ``"paper"`` give the others."""

    name: PlannerName = "gradcem"
    """``gradcem`` (Grad+CEM), ``cem``, ``grad``, or TorchRL's own ``torchrl_cem`` /
    ``torchrl_mppi`` (for comparison; they ignore the gradient and warm-start settings)."""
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
    optimizer: GradientOptimizer = "adam"
    """Gradient rule: ``sgd`` (the paper's text), ``rmsprop`` (the authors' code) or ``adam``."""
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
    act_on: ActOn = "best"
    """``best``: the best evaluated sequence; ``final``: what the authors' code acts on
    (CEM: the final mean; Grad, Grad+CEM: the first-ranked slot after its last step)."""
    grad_top: int | None = None
    """Grad+CEM: gradient steps on all G (``None``, Algorithm 1) or on the scored best M."""
    reset_redrawn: bool = True
    """Grad+CEM: redrawn candidates start with fresh optimiser state (``False``: the
    authors' code, which keeps the replaced slot's state)."""
    warm_start: bool = True
    """Start each call from the previous plan shifted by one step."""
    mppi_temperature: float = 1.0
    """``torchrl_mppi`` only: the temperature of the exponential weights."""
    compile: bool = False
    """Our planners only: score through ``torch.compile`` of the env's direct rollout."""
    compile_mode: str | None = None
    """The ``torch.compile`` mode (``"reduce-overhead"``: CUDA graphs on a GPU)."""


def make_planner(config: PlannerConfig, env: EnvBase) -> MPCPlannerBase:
    """Builds the planner ``config.name`` over the planning environment ``env``.

    Examples:
        >>> from gradcem_torchrl.envs import PointMassEnv
        >>> env = PointMassEnv.single_obstacle(dims=2)
        >>> type(make_planner(PlannerConfig(name="cem", horizon=50), env)).__name__
        'CEMPlanner'
    """
    budget = (env, config.horizon, config.iterations, config.candidates, config.top_k)
    common = dict(
        init_std=config.init_std,
        act_on=config.act_on,
        warm_start=config.warm_start,
        compile=config.compile,
        compile_mode=config.compile_mode,
    )
    gradient = dict(
        grad_steps=config.grad_steps,
        optimizer=config.optimizer,
        lr=config.lr,
        max_grad_norm=config.max_grad_norm,
        rank=config.rank,
    )
    if config.name == "gradcem":
        return GradCEMPlanner(
            *budget,
            **gradient,
            **common,
            min_std=config.min_std,
            grad_top=config.grad_top,
            reset_redrawn=config.reset_redrawn,
        )
    if config.name == "cem":
        return CEMPlanner(*budget, **common, min_std=config.min_std, keep_elites=config.keep_elites)
    if config.name == "grad":
        return GradPlanner(*budget[:4], **gradient, **common)  # Grad has no elites
    if config.name == "torchrl_cem":
        return TorchRLCEMPlanner(*budget)
    if config.name == "torchrl_mppi":
        return MPPIPlanner(env, _zero_advantage(env), config.mppi_temperature, *budget[1:])
    raise ValueError(f"Unknown planner {config.name!r}: choose one of {PLANNER_NAMES}.")


class _ZeroValue(nn.Module):
    def forward(self, observation):
        return observation.new_zeros(*observation.shape[:-1], 1)


def _zero_advantage(env: EnvBase) -> TDLambdaEstimator:
    """MPPI's advantage with no learned value: the lambda-return of the imagined rewards."""
    key = next(iter(env.observation_spec.keys(True, True)))
    value = ValueOperator(_ZeroValue(), in_keys=[key])
    return TDLambdaEstimator(gamma=1.0, lmbda=1.0, value_network=value)
