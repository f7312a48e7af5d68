"""Grad+CEM model-predictive control for TorchRL.

Bharadhwaj, Xie and Shkurti, "Model-Predictive Control via Cross-Entropy and
Gradient-Based Optimization", L4DC 2020.
"""

from gradcem_torchrl.envs import PointMassConfig, PointMassEnv
from gradcem_torchrl.planners import (
    CEMPlanner,
    GradCEMPlanner,
    GradPlanner,
    PlannerConfig,
    SearchConfig,
    make_planner,
    optimize_sequences,
)

__all__ = [
    "CEMPlanner",
    "GradCEMPlanner",
    "GradPlanner",
    "PlannerConfig",
    "PointMassConfig",
    "PointMassEnv",
    "SearchConfig",
    "make_planner",
    "optimize_sequences",
]
__version__ = "0.1.0"
