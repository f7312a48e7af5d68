"""Environments: the point-mass toy task of Bharadhwaj et al. (L4DC 2020) and its rendering."""

from gradcem_torchrl.envs.point_mass import PointMassConfig, PointMassEnv
from gradcem_torchrl.envs.render import render_point_mass, save_figure

__all__ = ["PointMassConfig", "PointMassEnv", "render_point_mass", "save_figure"]
