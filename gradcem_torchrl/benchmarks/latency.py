"""Latency of one planning call: our planners against TorchRL's, on one latent model.

Every planner plans in the same :class:`~gradcem_torchrl.world_model.LatentImaginationEnv`
(a PlaNet-sized RSSM with random weights by default: latency does not depend on what
the weights learned), from the same start latent, under ``torch.no_grad()`` as inside a
collector. Calls are timed round-robin (:func:`time_interleaved`) and each figure is also
given as a ratio to TorchRL's ``CEMPlanner`` measured in the same rounds.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded
from torchrl.modules.planners import MPCPlannerBase

from gradcem_torchrl.benchmarks.specs import planner_on, planner_spec
from gradcem_torchrl.benchmarks.timing import median_ms, profile_call, time_interleaved
from gradcem_torchrl.planners import PlannerConfig
from gradcem_torchrl.world_model import LatentImaginationEnv, PlaNetWorldModel, WorldModelConfig

__all__ = [
    "BASELINE",
    "LATENCY_PLANNERS",
    "LatencyCase",
    "ModelSize",
    "float32_returns",
    "grid",
    "latent_planning_env",
    "measure_case",
    "planner_config",
    "random_start",
]

BASELINE = "torchrl_cem"
LATENCY_PLANNERS: tuple[str, ...] = ("gradcem", "cem", "grad", "torchrl_cem", "torchrl_mppi")
"""Planner names of :func:`~gradcem_torchrl.planners.make_planner`; our planners also take
the variants of :data:`~gradcem_torchrl.benchmarks.specs.VARIANTS` (``gradcem+stale``,
``cem+compile``, ...)."""


@dataclass(frozen=True)
class ModelSize:
    """Sizes of the latent model; the defaults are PlaNet's."""

    belief: int = 200
    state: int = 30
    hidden: int = 200


@dataclass(frozen=True)
class LatencyCase:
    """One planning budget and problem size. ``top_k`` is a tenth of G (at least 2), as PlaNet."""

    candidates: int
    horizon: int = 12
    action_dim: int = 6
    batch: int = 1
    iterations: int = 10

    @property
    def top_k(self) -> int:
        return max(2, self.candidates // 10)

    @property
    def label(self) -> str:
        return f"G={self.candidates} H={self.horizon} A={self.action_dim} B={self.batch}"


def grid(
    candidates: Iterable[int],
    horizons: Iterable[int],
    action_dims: Iterable[int],
    batches: Iterable[int],
    iterations: int = 10,
) -> list[LatencyCase]:
    """Every combination of the given sizes, cheapest first.

    Examples:
        >>> [case.label for case in grid([10, 100], [12], [1], [1])]
        ['G=10 H=12 A=1 B=1', 'G=100 H=12 A=1 B=1']
    """
    cases = [
        LatencyCase(g, h, a, b, iterations)
        for g, h, a, b in itertools.product(candidates, horizons, action_dims, batches)
    ]
    return sorted(cases, key=lambda c: (c.candidates * c.horizon * c.batch, c.action_dim))


def latent_planning_env(
    action_dim: int,
    size: ModelSize = ModelSize(),
    *,
    device: torch.device | str = "cpu",
    seed: int = 0,
) -> LatentImaginationEnv:
    """A latent imagination env over a randomly initialised PlaNet RSSM, actions in ``[-1, 1]``.

    Examples:
        >>> env = latent_planning_env(2, ModelSize(16, 6, 24))
        >>> sorted(env.observation_spec.keys())
        ['belief', 'state']
    """
    torch.manual_seed(seed)
    config = WorldModelConfig(
        "vector",
        observation_dim=4,
        action_dim=action_dim,
        belief_size=size.belief,
        state_size=size.state,
        hidden_size=size.hidden,
        embedding_size=size.hidden,
    )
    model = PlaNetWorldModel(config).to(device).eval()
    return LatentImaginationEnv(model, Bounded(-1.0, 1.0, (action_dim,), device=device))


def random_start(env: LatentImaginationEnv, batch: int, *, seed: int = 0) -> TensorDictBase:
    """A start latent ``[batch]``: a standard-normal state and a belief in ``(-1, 1)``."""
    config = env.model.config
    generator = torch.Generator().manual_seed(seed)
    state = torch.randn(batch, config.state_size, generator=generator)
    belief = torch.rand(batch, config.belief_size, generator=generator) * 2 - 1
    return TensorDict({"state": state, "belief": belief}, [batch]).to(env.device)


def planner_config(spec: str, case: LatencyCase) -> PlannerConfig:
    """The :class:`PlannerConfig` of a spec (``name``, ``name+compile``, ...) at a case's budget.

    Examples:
        >>> planner_config("cem+compile", LatencyCase(100)).compile
        True
    """
    return planner_spec(
        spec,
        planning_horizon=case.horizon,
        optim_steps=case.iterations,
        num_candidates=case.candidates,
        top_k=case.top_k,
    )


def measure_case(
    case: LatencyCase,
    planners: Sequence[str] = LATENCY_PLANNERS,
    *,
    size: ModelSize = ModelSize(),
    device: torch.device | str = "cpu",
    repeats: int = 3,
    warmup: int = 1,
    memory: bool = True,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Milliseconds per planning call (median), ratio to TorchRL CEM, and peak memory.

    Returns:
        one row per planner: the case's fields, ``planner``, ``ms`` (median), ``ms_all``
        (every repeat), ``ratio`` (to the median of :data:`BASELINE`, when it was timed)
        and, from one more call under the profiler (all ``None`` without ``memory``),
        ``peak_mb``, ``matmul_ms`` (its time in matrix products; CPU only) and
        ``matmul_ratio`` (that time over the baseline's median: the lowest ratio the
        planner's arithmetic allows; CEM computes the same products as TorchRL's CEM).

    Examples:
        >>> rows = measure_case(LatencyCase(10, 3, 1, iterations=2), ["cem", "torchrl_cem"],
        ...                     size=ModelSize(16, 6, 24), repeats=1, memory=False)
        >>> [(row["planner"], row["ratio"] > 0) for row in rows]
        [('cem', True), ('torchrl_cem', True)]
    """
    env = latent_planning_env(case.action_dim, size, device=device, seed=seed)
    start = random_start(env, case.batch, seed=seed)
    built = {spec: planner_on(planner_config(spec, case), env) for spec in planners}
    plans: dict[str, list[Tensor]] = {spec: [] for spec in planners}
    calls = {spec: _planning_call(planner, start, plans[spec]) for spec, planner in built.items()}
    seconds = time_interleaved(calls, repeats=repeats, warmup=warmup, device=device)
    profiles = {spec: profile_call(call, device) for spec, call in calls.items()} if memory else {}
    base = median_ms(seconds[BASELINE]) if BASELINE in seconds else None
    rows = []
    for spec in planners:
        ms = median_ms(seconds[spec])
        rows.append(
            {
                **dataclasses.asdict(case),
                "top_k": case.top_k,
                "planner": spec,
                "ms": ms,
                "ms_all": [1000.0 * s for s in seconds[spec]],
                "ratio": ms / base if base else None,
                **_profiled(profiles.get(spec), base),
                **plan_returns(env, start, plans[spec]),
            }
        )
    return rows


def plan_returns(
    env: LatentImaginationEnv, start: TensorDictBase, plans: Sequence[Tensor]
) -> dict[str, float | None]:
    """The mean and standard error over calls of the planned sequences' returns, scored by
    ``env``'s model in float32 (whatever precision planned them): the quality side of a
    latency row. ``None`` for planners that expose no plan (TorchRL's)."""
    if not plans:
        return {"plan_return": None, "plan_return_se": None}
    sequences = torch.stack(list(plans), -3)  # [*batch, calls, H, A]
    returns = float32_returns(env, start, sequences).flatten()  # one per (batch entry, call)
    se = returns.std() / len(returns) ** 0.5 if len(returns) > 1 else torch.tensor(float("nan"))
    return {"plan_return": float(returns.mean()), "plan_return_se": float(se)}


def float32_returns(env: LatentImaginationEnv, start: TensorDictBase, sequences: Tensor) -> Tensor:
    """The returns of ``sequences [*batch, n, H, A]`` from ``start`` (batch ``[*batch]``)
    under ``env``'s model in float32, along the prior's means: how a plan made in any
    precision scores under the model itself.

    Examples:
        >>> env = latent_planning_env(1, ModelSize(16, 6, 24))
        >>> float32_returns(env, random_start(env, 2), torch.zeros(2, 3, 4, 1)).shape
        torch.Size([2, 3])
    """
    with torch.no_grad():
        return env.model.imagine_returns(
            start.get("state"), start.get("belief"), sequences.to(torch.float32), sample=False
        )


def _profiled(found: dict[str, Any] | None, base: float | None) -> dict[str, Any]:
    if found is None:
        return {"peak_mb": None, "matmul_ms": None, "matmul_ratio": None}
    matmul = found["matmul_ms"]
    return {
        "peak_mb": found["peak_bytes"] / 2**20,
        "matmul_ms": matmul,
        "matmul_ratio": matmul / base if matmul is not None and base else None,
    }


def _planning_call(
    planner: MPCPlannerBase, start: TensorDictBase, plans: list[Tensor]
) -> Callable[[], Any]:
    """One planning call from ``start`` (an episode's first: no warm start from the last
    call, as TorchRL's planners); our planners' plans are appended to ``plans``."""

    def call() -> Any:
        if hasattr(planner, "reset"):
            planner.reset()
        with torch.no_grad():  # as inside a collector
            out = planner(start.clone())
        plan = getattr(planner, "last_plan", None)
        if plan is not None:
            plans.append(plan["action_sequence"])
        return out

    return call
