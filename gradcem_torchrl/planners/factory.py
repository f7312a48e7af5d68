"""One typed configuration for every planner, and the factory that builds them."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import ValueOperator
from torchrl.modules.planners import CEMPlanner as TorchRLCEMPlanner
from torchrl.modules.planners import MPCPlannerBase, MPPIPlanner
from torchrl.objectives.value import TDLambdaEstimator

from gradcem_torchrl.planners.base import SequencePlanner
from gradcem_torchrl.planners.planners import CEMPlanner, GradCEMPlanner, GradPlanner
from gradcem_torchrl.planners.search_config import SearchConfig, check_planning_horizon
from gradcem_torchrl.precision import PRECISIONS, Precision

__all__ = ["PLANNERS", "PLANNER_NAMES", "PlannerConfig", "make_planner"]

PlannerName = Literal["gradcem", "cem", "grad", "torchrl_cem", "torchrl_mppi"]
PLANNER_NAMES: tuple[str, ...] = ("gradcem", "cem", "grad", "torchrl_cem", "torchrl_mppi")
PLANNERS: dict[str, type[SequencePlanner]] = {
    "gradcem": GradCEMPlanner,
    "cem": CEMPlanner,
    "grad": GradPlanner,
}
"""Our planners by name; each reads the :class:`SearchConfig` fields of its method."""


@dataclass(frozen=True, kw_only=True)
class PlannerConfig(SearchConfig):
    """A planner: its name, its horizon, and the search options of :class:`SearchConfig`.

    Every search field (``num_candidates``, ``top_k``, ``optim_steps``, ``lr``, ...) is
    inherited from :class:`SearchConfig`, under the same name as the planners' arguments
    and the command-line flags (``--num-candidates``). Each planner reads the fields of its
    method and ignores the others (CEM has no learning rate). ``with_settings(config,
    "authors")`` / ``"paper"`` give the other named settings.

    Examples:
        >>> config = PlannerConfig(name="cem", planning_horizon=12, num_candidates=200, top_k=20)
        >>> config.optim_steps, config.search.num_candidates
        (10, 200)
    """

    name: PlannerName = "gradcem"
    """``gradcem`` (Grad+CEM), ``cem``, ``grad``, or TorchRL's own ``torchrl_cem`` /
    ``torchrl_mppi`` (for comparison; they ignore the gradient and warm-start settings)."""
    planning_horizon: int = 12
    """H: planned steps."""
    mppi_temperature: float = 1.0
    """``torchrl_mppi`` only: the temperature of the exponential weights."""
    compile: bool = False
    """Our planners only: score through ``torch.compile`` of the env's direct rollout."""
    compile_mode: str | None = None
    """The ``torch.compile`` mode (``"reduce-overhead"``: CUDA graphs on a GPU)."""
    precision: Precision = "float32"
    """What a learned model's imagined rollouts compute in: ``float32``, ``bfloat16``, or
    ``auto`` (bf16 where the device has bf16 matrix units: Intel AMX, CUDA compute 8.0+).
    TorchRL's planners score through ``env.rollout``, always in float32 (``bfloat16`` is
    refused for them)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.name not in PLANNER_NAMES:
            raise ValueError(f"Unknown planner {self.name!r}: choose one of {PLANNER_NAMES}.")
        check_planning_horizon(self.planning_horizon)
        if self.precision not in PRECISIONS:
            raise ValueError(f"Unknown precision {self.precision!r}: choose one of {PRECISIONS}.")
        temperature = self.mppi_temperature
        if not math.isfinite(temperature) or temperature <= 0:
            raise ValueError(f"mppi_temperature must be a positive number, got {temperature}.")
        # TorchRL's CEM and MPPI need K < G as CEM does.
        self.check(self.name if self.name in PLANNERS else "cem", name=self.name)
        if self.name.startswith("torchrl_") and self.precision == "bfloat16":
            raise ValueError(
                f"{self.name} scores through env.rollout, which computes in float32: "
                "precision='bfloat16' applies to our planners (gradcem, cem, grad) only."
            )
        if self.name == "torchrl_cem" and self.top_k < 2:
            raise ValueError(
                f"torchrl_cem needs top_k >= 2, got {self.top_k}: TorchRL's CEMPlanner takes "
                "the elites' unbiased standard deviation, NaN for one elite (our cem takes 1)."
            )

    @property
    def search(self) -> SearchConfig:
        """The search options alone."""
        return SearchConfig(**{f.name: getattr(self, f.name) for f in fields(SearchConfig)})


def make_planner(config: PlannerConfig, env: EnvBase) -> MPCPlannerBase:
    """Builds the planner ``config.name`` over the planning environment ``env``.

    Examples:
        >>> from gradcem_torchrl.envs import PointMassEnv
        >>> env = PointMassEnv.single_obstacle(dims=2)
        >>> config = PlannerConfig(name="cem", planning_horizon=50, num_candidates=20, top_k=4)
        >>> type(make_planner(config, env)).__name__
        'CEMPlanner'
    """
    horizon, steps, candidates = config.planning_horizon, config.optim_steps, config.num_candidates
    imagines_in = getattr(env, "precision", "float32")  # a LatentImaginationEnv's setting
    if config.precision != imagines_in:
        raise ValueError(
            f"The planner's precision is {config.precision!r} but {type(env).__name__} "
            f"computes in {imagines_in!r}: the precision is the planning env's (build a "
            f"LatentImaginationEnv with precision={config.precision!r})."
        )
    if config.name in PLANNERS:
        return PLANNERS[config.name].from_config(
            env, horizon, config.search, compile=config.compile, compile_mode=config.compile_mode
        )
    if config.name == "torchrl_cem":
        return TorchRLCEMPlanner(env, horizon, steps, candidates, config.top_k)
    if config.name == "torchrl_mppi":
        advantage = _zero_advantage(env)
        return MPPIPlanner(
            env, advantage, config.mppi_temperature, horizon, steps, candidates, config.top_k
        )
    raise ValueError(f"Unknown planner {config.name!r}: choose one of {PLANNER_NAMES}.")


class _ZeroValue(nn.Module):
    def forward(self, observation):
        return observation.new_zeros(*observation.shape[:-1], 1)


class _ShiftedAdvantage(nn.Module):
    """An advantage estimator whose output, ``[*batch, G, H, 1]``, is shifted so that each
    batch entry's best first-step advantage is 0.

    TorchRL's ``MPPIPlanner`` weights the top K by ``exp(temperature * advantage)`` and
    divides by their sum without subtracting the max: in float32 a return above ~88 (or,
    for all K, below ~-104) makes the weights inf/inf or 0/0 and the action NaN. A shift per
    batch entry leaves the normalised weights as they are.
    """

    def __init__(self, estimator: nn.Module, key: str = "advantage") -> None:
        super().__init__()
        self.estimator = estimator
        self.key = key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.estimator(tensordict)
        advantage = tensordict.get(self.key)  # [*batch, G, H, 1]
        best = advantage[..., :1, :].amax(dim=-3, keepdim=True)  # [*batch, 1, 1, 1]
        tensordict.set(self.key, advantage - best)
        return tensordict


def _zero_advantage(env: EnvBase) -> nn.Module:
    """MPPI's advantage with no learned value: the lambda-return of the imagined rewards,
    shifted for stable weights (:class:`_ShiftedAdvantage`)."""
    key = next(iter(env.observation_spec.keys(True, True)))
    value = ValueOperator(_ZeroValue(), in_keys=[key])
    return _ShiftedAdvantage(TDLambdaEstimator(gamma=1.0, lmbda=1.0, value_network=value))
