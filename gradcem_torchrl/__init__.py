"""Grad+CEM model-predictive control for TorchRL.

Bharadhwaj, Xie and Shkurti, "Model-Predictive Control via Cross-Entropy and
Gradient-Based Optimization", L4DC 2020.

The names below are loaded on first use, so that importing one part of the package
(``gradcem_torchrl.logging``, say) does not load the planners, the environments or
matplotlib.
"""

from __future__ import annotations

from importlib import metadata

from gradcem_torchrl._lazy import lazy_exports

try:
    __version__ = metadata.version("gradcem-torchrl")
except metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "CEMPlanner": "gradcem_torchrl.planners",
        "GradCEMPlanner": "gradcem_torchrl.planners",
        "GradPlanner": "gradcem_torchrl.planners",
        "PlannerConfig": "gradcem_torchrl.planners",
        "SearchConfig": "gradcem_torchrl.planners",
        "make_planner": "gradcem_torchrl.planners",
        "optimize_sequences": "gradcem_torchrl.planners",
        "planner_settings": "gradcem_torchrl.planners.settings",
        "PointMassConfig": "gradcem_torchrl.envs.point_mass_config",
        "PointMassEnv": "gradcem_torchrl.envs.point_mass",
    },
)
