"""Environments: the point-mass toy task of Bharadhwaj et al. (L4DC 2020) and its rendering,
and the pixel/state control tasks (DeepMind Control Suite, Gymnasium) built by ``make_env``.

``dm_control`` / ``gymnasium`` are optional: they are imported when such an env is built
(or when :mod:`gradcem_torchrl.envs.dmc` / :mod:`gradcem_torchrl.envs.gymnasium_envs` are);
the names below load their submodule on first use (rendering needs matplotlib, the
``plots`` extra; the control suites the ``control`` extra).
"""

from gradcem_torchrl._lazy import lazy_exports

_FACTORY = "gradcem_torchrl.envs.factory"
__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        **{
            name: _FACTORY
            for name in (
                "DMC_TASKS",
                "GYMNASIUM_TASKS",
                "IS_INIT_KEY",
                "KNOWN_TASKS",
                "OBSERVATION_KEY",
                "PIXELS_KEY",
                "STEP_COUNT_KEY",
                "EnvConfig",
                "canonical_task",
                "check_task",
                "make_env",
            )
        },
        "PointMassConfig": "gradcem_torchrl.envs.point_mass_config",
        "PointMassEnv": "gradcem_torchrl.envs.point_mass",
        "render_point_mass": "gradcem_torchrl.envs.render",
        "save_figure": "gradcem_torchrl.envs.render",
    },
)
