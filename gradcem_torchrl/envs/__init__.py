"""Environments: the point-mass toy task of Bharadhwaj et al. (L4DC 2020) and its rendering,
and the pixel/state control tasks (DeepMind Control Suite, Gymnasium) built by ``make_env``.

``dm_control`` / ``gymnasium`` are optional: they are imported when such an env is built
(or when :mod:`gradcem_torchrl.envs.dmc` / :mod:`gradcem_torchrl.envs.gymnasium_envs` are).
"""

from gradcem_torchrl.envs.factory import (
    DMC_TASKS,
    GYMNASIUM_TASKS,
    IS_INIT_KEY,
    KNOWN_TASKS,
    OBSERVATION_KEY,
    PIXELS_KEY,
    STEP_COUNT_KEY,
    EnvConfig,
    make_env,
)
from gradcem_torchrl.envs.point_mass import PointMassConfig, PointMassEnv
from gradcem_torchrl.envs.render import render_point_mass, save_figure

__all__ = [
    "DMC_TASKS",
    "GYMNASIUM_TASKS",
    "IS_INIT_KEY",
    "KNOWN_TASKS",
    "OBSERVATION_KEY",
    "PIXELS_KEY",
    "STEP_COUNT_KEY",
    "EnvConfig",
    "PointMassConfig",
    "PointMassEnv",
    "make_env",
    "render_point_mass",
    "save_figure",
]
