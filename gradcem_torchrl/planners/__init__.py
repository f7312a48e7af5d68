"""Grad+CEM, CEM and Grad planners and the optimiser they share."""

from gradcem_torchrl.planners.ascent import ActionAscent
from gradcem_torchrl.planners.base import SequencePlanner, WarmStartWithoutResetWarning
from gradcem_torchrl.planners.factory import PLANNER_NAMES, PlannerConfig, make_planner
from gradcem_torchrl.planners.objective import (
    DirectRollout,
    RolloutReturns,
    UndeclaredEntryError,
    compiled_rollout,
    env_objective,
    has_direct_rollout,
    planning_done_keys,
)
from gradcem_torchrl.planners.planners import CEMPlanner, GradCEMPlanner, GradPlanner
from gradcem_torchrl.planners.search import (
    NonDifferentiableObjectiveError,
    Objective,
    optimize_sequences,
)
from gradcem_torchrl.planners.search_config import SearchConfig

__all__ = [
    "PLANNER_NAMES",
    "ActionAscent",
    "CEMPlanner",
    "DirectRollout",
    "GradCEMPlanner",
    "GradPlanner",
    "NonDifferentiableObjectiveError",
    "Objective",
    "PlannerConfig",
    "RolloutReturns",
    "SearchConfig",
    "SequencePlanner",
    "UndeclaredEntryError",
    "WarmStartWithoutResetWarning",
    "compiled_rollout",
    "env_objective",
    "has_direct_rollout",
    "make_planner",
    "optimize_sequences",
    "planning_done_keys",
]
