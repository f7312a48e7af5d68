"""Planner specs of the benchmarks: ``NAME`` or ``NAME+VARIANT[+VARIANT]``."""

from __future__ import annotations

import dataclasses
from typing import Any

from torchrl.envs import EnvBase
from torchrl.modules.planners import MPCPlannerBase

from gradcem_torchrl.planners import PLANNER_NAMES, PlannerConfig, make_planner
from gradcem_torchrl.world_model import LatentImaginationEnv

__all__ = ["VARIANTS", "planner_on", "planner_spec"]

VARIANTS: dict[str, dict[str, Any]] = {
    "bf16": {"precision": "bfloat16"},
    "compile": {"compile": True},
    "cudagraphs": {"compile": True, "compile_mode": "reduce-overhead"},
    "stale": {"rank": "stale", "act_on": "final"},
    "gradtop": {},  # grad_top = the budget's top_k, set in planner_spec
}
"""What each variant changes in the :class:`~gradcem_torchrl.planners.PlannerConfig`:
``bf16`` imagines in bfloat16 (a learned model only), ``compile`` scores through
:func:`torch.compile`, ``cudagraphs`` adds CUDA graphs, and
``stale`` ranks Grad+CEM's candidates by their returns before the gradient step instead of
rescoring them and acts on the first-ranked slot after its last step (``act_on="final"``),
as the authors' code does (acting on the best *evaluated* sequence instead would throw the
last step away: at T=1 that is CEM's pick; the acted sequence is scored once for the
plan's reported return, one rollout of 1 sequence the authors' code does not make), and
``gradtop`` scores all G first and takes
Grad+CEM's gradient steps on the best K only (``grad_top = top_k``)."""


def planner_spec(spec: str, **budget: Any) -> PlannerConfig:
    """The :class:`PlannerConfig` of a spec, with the budget's fields (``planning_horizon``, ...).

    Examples:
        >>> config = planner_spec("gradcem+stale+compile", num_candidates=100, top_k=10)
        >>> config.name, config.rank, config.act_on, config.compile, config.num_candidates
        ('gradcem', 'stale', 'final', True, 100)
        >>> planner_spec("gradcem+gradtop", num_candidates=100, top_k=10).grad_top
        10
    """
    name, *variants = spec.split("+")
    if name not in PLANNER_NAMES:
        raise ValueError(f"Unknown planner {name!r} in {spec!r}: choose one of {PLANNER_NAMES}.")
    unknown = [variant for variant in variants if variant not in VARIANTS]
    if unknown:
        raise ValueError(
            f"Unknown planner variant {unknown[0]!r} in {spec!r}: use NAME+"
            + " or NAME+".join(VARIANTS)
            + "."
        )
    if variants and name.startswith("torchrl"):
        raise ValueError(f"{spec!r}: TorchRL's planners have no variants.")
    if "stale" in variants and name != "gradcem":
        raise ValueError(f"{spec!r}: only Grad+CEM ranks, so only it has a stale variant.")
    if "gradtop" in variants and name != "gradcem":
        raise ValueError(f"{spec!r}: only Grad+CEM refits to elites, so only it has gradtop.")
    overrides: dict[str, Any] = {}
    for variant in variants:
        overrides.update(VARIANTS[variant])
    if "gradtop" in variants:
        overrides["grad_top"] = budget.get("top_k", PlannerConfig().top_k)
    return dataclasses.replace(PlannerConfig(name=name), **budget, **overrides)  # type: ignore[arg-type]


def planner_on(config: PlannerConfig, env: EnvBase) -> MPCPlannerBase:
    """The planner of ``config`` over ``env``; a latent imagination env is rebuilt over its
    model in ``config.precision`` when that differs from the env's.

    Raises:
        ValueError: a precision other than float32 asked of an env without a learned model.

    Examples:
        >>> from gradcem_torchrl.envs import PointMassEnv
        >>> planner_on(planner_spec("cem+bf16"), PointMassEnv.single_obstacle(dims=2))
        Traceback (most recent call last):
        ...
        ValueError: 'bfloat16' needs a learned model (LatentImaginationEnv), not PointMassEnv.
    """
    if isinstance(env, LatentImaginationEnv):
        if config.precision != env.precision:
            env = LatentImaginationEnv(env.model, env.action_spec, precision=config.precision)
    elif config.precision != "float32":
        raise ValueError(
            f"{config.precision!r} needs a learned model (LatentImaginationEnv), not "
            f"{type(env).__name__}."
        )
    return make_planner(config, env)
