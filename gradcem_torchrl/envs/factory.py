"""One entry point for the control tasks: :class:`EnvConfig` and :func:`make_env`.

Every DeepMind Control Suite task (``"domain-task"``, through
:mod:`gradcem_torchrl.envs.dmc`) and every Gymnasium env with continuous actions (its id,
e.g. ``"MountainCarContinuous-v0"``, through :mod:`gradcem_torchrl.envs.gymnasium_envs`;
``"pendulum"`` and ``"halfcheetah"`` name PlaNet's two), from pixels or from states, with an
action repeat that renders only the last sub-step. ``dm_control`` and ``gymnasium`` are
imported only when an env of that kind is built, or a task outside :data:`KNOWN_TASKS` is
looked up.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from dataclasses import dataclass
from typing import Any

import torch
from tensordict.utils import NestedKey
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, TransformedEnv

__all__ = [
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
]

PIXELS_KEY: NestedKey = "pixels"
"""uint8 ``[3, S, S]`` frames (``from_pixels`` only)."""
OBSERVATION_KEY: NestedKey = "observation"
"""float32 ``[n]`` state vector."""
IS_INIT_KEY: str = "is_init"
"""bool ``[1]``, ``True`` on the first step of an episode (InitTracker; a leaf str key)."""
STEP_COUNT_KEY: str = "step_count"
"""int64 ``[1]`` env steps since reset (StepCounter)."""

DMC_ACTION_REPEAT = {
    "cartpole": 8,
    "reacher": 4,
    "cheetah": 4,
    "finger": 2,
    "ball_in_cup": 4,
    "walker": 2,
}
"""PlaNet's action repeat per DMC domain (Hafner et al. 2019, Table 1)."""

DMC_DEFAULT_ACTION_REPEAT = 2
"""The action repeat of the DMC domains outside PlaNet's table (Dreamer's for all DMC)."""

GYMNASIUM_DEFAULT_ACTION_REPEAT = 1
"""The action repeat of a Gymnasium id outside :data:`GYMNASIUM_TASKS` (no repeat)."""

_GYMNASIUM_ID = re.compile(r"^(?:[\w.]+:)?(?:[\w.-]+/)?[\w.-]+-v\d+$")
"""A Gymnasium id: ``[module:][namespace/]Name-vN``. DMC task names have no ``-vN`` suffix."""

DMC_TASKS = (
    "cartpole-balance",
    "cartpole-balance_sparse",
    "cartpole-swingup",
    "cartpole-swingup_sparse",
    "reacher-easy",
    "reacher-hard",
    "cheetah-run",
    "finger-spin",
    "finger-turn_easy",
    "finger-turn_hard",
    "ball_in_cup-catch",
    "walker-stand",
    "walker-walk",
    "walker-run",
)
"""DMC tasks of the PlaNet domains (all episodes 1000 physics steps)."""

DMC_EPISODE_SUBSTEPS = 1000

GYMNASIUM_TASKS = {
    "pendulum": ("Pendulum-v1", 2, 200),
    "halfcheetah": ("HalfCheetah-v5", 4, 1000),
}
"""Gymnasium tasks: name -> (Gymnasium id, default action repeat, Gymnasium's step limit)."""

KNOWN_TASKS = (*DMC_TASKS, *GYMNASIUM_TASKS)
"""The tasks of PlaNet's paper, checked without importing a simulator. Any other DMC task
(``"acrobot-swingup"``) or Gymnasium id is accepted too (:func:`check_task`)."""


def is_gymnasium_id(task: str) -> bool:
    """Whether ``task`` is a Gymnasium id (``Name-vN``) rather than a DMC ``domain-task``."""
    return bool(_GYMNASIUM_ID.match(task))


def canonical_task(task: str) -> str:
    """One name per env: a Gymnasium alias's id (``"pendulum"``: ``"Pendulum-v1"``), any
    other task as it is.

    Examples:
        >>> canonical_task("halfcheetah"), canonical_task("cartpole-swingup")
        ('HalfCheetah-v5', 'cartpole-swingup')
    """
    return GYMNASIUM_TASKS[task][0] if task in GYMNASIUM_TASKS else task


def check_task(task: str) -> str:
    """Returns ``task`` if it names a task :func:`make_env` can build, else raises a
    ``ValueError`` that says what is known.

    :data:`KNOWN_TASKS` are checked by name; a Gymnasium id against Gymnasium's registry;
    any other ``domain-task`` against the DMC suite (both imported for that lookup only).
    Whether a Gymnasium env has continuous actions is checked when it is built.

    Examples:
        >>> check_task("cartpole-swingup"), check_task("pendulum")
        ('cartpole-swingup', 'pendulum')
        >>> check_task("acrobot-swingup")
        'acrobot-swingup'
    """
    if not isinstance(task, str):
        raise ValueError(f"task must be a str, got {task!r}")
    if task in KNOWN_TASKS:
        return task
    if is_gymnasium_id(task):
        import gymnasium

        try:
            gymnasium_spec(task)
        except (gymnasium.error.Error, ImportError, TypeError, ValueError) as error:
            raise ValueError(
                f"unknown task {task!r}: not a registered Gymnasium id ({error})"
            ) from None
        return task
    from gradcem_torchrl.envs.dmc import dmc_tasks

    if task not in dmc_tasks():
        raise ValueError(
            f"unknown task {task!r}: give a DMC task ({', '.join(dmc_tasks())}), a "
            f"Gymnasium id (Name-vN), or one of {', '.join(GYMNASIUM_TASKS)}"
        )
    return task


def _check_int(name: str, value: object, minimum: int, optional: bool = False) -> None:
    if optional and value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        kind = "None or an int" if optional else "an int"
        raise ValueError(f"{name} must be {kind} >= {minimum}, got {value!r}")


@dataclass(frozen=True)
class EnvConfig:
    """Frozen description of a control environment (see :func:`make_env`).

    Args:
        task (str): ``"domain-task"`` for DMC (e.g. ``"cartpole-swingup"``; PlaNet's are
            :data:`DMC_TASKS`, any task of the suite works), a Gymnasium id with continuous
            actions (``"MountainCarContinuous-v0"``), or ``"pendulum"`` / ``"halfcheetah"``
            (PlaNet's Gymnasium tasks, with their action repeats). See :func:`check_task`.
        from_pixels (bool): observe ``"pixels"`` (uint8 ``[3, S, S]``) as well as the state.
        image_size (int): ``S``, the side of the square frames (``>= 1``).
        action_repeat (int, optional): sub-steps per env step. ``None``: PlaNet's value for
            DMC (cartpole 8, reacher 4, cheetah 4, finger 2, ball_in_cup 4, walker 2; 2 for
            the other domains); for the Gymnasium tasks, not in PlaNet's table, pendulum 2
            and halfcheetah 4, and 1 for other Gymnasium ids.
        max_episode_steps (int, optional): episode length in env steps (after repeat).
            ``None``: ``1000 // action_repeat`` for DMC, Gymnasium's limit (Pendulum 200,
            HalfCheetah 1000) ``// action_repeat`` otherwise (an env registered without a
            limit needs one given). Longer episodes are allowed (the underlying limits are
            set to match).
        seed (int): seed of the task's randomness (DMC task RNG / first Gymnasium reset).
        gymnasium_kwargs (tuple): further keyword arguments of ``gymnasium.make`` for a
            Gymnasium task, as ``(name, value)`` pairs of JSON scalars, e.g.
            ``(("terminate_when_unhealthy", False),)``: Hopper, Walker2d and Ant then run
            fixed-length episodes, which training needs.

    Examples:
        >>> cfg = EnvConfig("cartpole-swingup").resolved()
        >>> cfg.action_repeat, cfg.max_episode_steps, cfg.backend
        (8, 125, 'dmc')
        >>> EnvConfig("pendulum", action_repeat=4).resolved().max_episode_steps
        50
        >>> cfg = EnvConfig("MountainCarContinuous-v0").resolved()
        >>> cfg.backend, cfg.action_repeat, cfg.max_episode_steps
        ('gymnasium', 1, 999)
    """

    task: str = "cartpole-swingup"
    """Task name: ``"domain-task"`` (DMC), a Gymnasium id, or ``"pendulum"`` /
    ``"halfcheetah"``."""
    from_pixels: bool = True
    """Observe ``"pixels"`` (uint8 ``[3, S, S]``); the state ``"observation"`` is always there."""
    image_size: int = 64
    """Side ``S`` of the square rendered frames."""
    action_repeat: int | None = None
    """Sub-steps per env step; ``None`` picks the per-task default (PlaNet's for DMC)."""
    max_episode_steps: int | None = None
    """Episode length in env steps after repeat; ``None``: the task's limit // repeat."""
    seed: int = 0
    """Seed of the task's randomness."""
    gymnasium_kwargs: tuple[tuple[str, GymnasiumValue], ...] = ()
    """``gymnasium.make`` keyword arguments ``(name, value)`` (Gymnasium tasks only)."""

    def __post_init__(self) -> None:
        check_task(self.task)
        if not isinstance(self.from_pixels, bool):
            raise ValueError(f"from_pixels must be a bool, got {self.from_pixels!r}")
        _check_int("image_size", self.image_size, 1)
        _check_int("action_repeat", self.action_repeat, 1, optional=True)
        _check_int("max_episode_steps", self.max_episode_steps, 1, optional=True)
        _check_int("seed", self.seed, 0)
        if self.seed >= 2**32:  # what NumPy, and so every env, takes
            raise ValueError(f"seed must be below 2**32, got {self.seed}")
        _check_gymnasium_kwargs(self.gymnasium_kwargs, self.backend)

    @property
    def backend(self) -> str:
        """``"dmc"`` or ``"gymnasium"``."""
        gymnasium = self.task in GYMNASIUM_TASKS or is_gymnasium_id(self.task)
        return "gymnasium" if gymnasium else "dmc"

    @property
    def gymnasium_id(self) -> str:
        """The Gymnasium id of a Gymnasium task (``"pendulum"``: ``"Pendulum-v1"``)."""
        return canonical_task(self.task)

    def resolved(self) -> EnvConfig:
        """A copy with ``action_repeat`` and ``max_episode_steps`` filled in."""
        if self.backend == "dmc":
            domain = self.task.split("-")[0]
            default = DMC_ACTION_REPEAT.get(domain, DMC_DEFAULT_ACTION_REPEAT)
            repeat, limit = self.action_repeat or default, DMC_EPISODE_SUBSTEPS
        else:
            default, limit = _gymnasium_defaults(self.gymnasium_id)
            repeat = self.action_repeat or default
            if limit is None and self.max_episode_steps is None:
                raise ValueError(
                    f"Gymnasium's {self.task} has no step limit: give max_episode_steps."
                )
        steps = self.max_episode_steps or max(1, limit // repeat)
        return dataclasses.replace(self, action_repeat=repeat, max_episode_steps=steps)


GymnasiumValue = bool | int | float | str | None
"""A value of :attr:`EnvConfig.gymnasium_kwargs`: a JSON scalar, so configs stay JSON."""

RESERVED_GYMNASIUM_KWARGS = {
    "max_episode_steps": "max_episode_steps",
    "render_mode": "from_pixels",
    "width": "image_size",
    "height": "image_size",
}
"""``gymnasium.make`` arguments the env factory sets itself, and the field that sets each."""


def _check_gymnasium_kwargs(pairs: object, backend: str) -> None:
    """Refuses :attr:`EnvConfig.gymnasium_kwargs` that are not unique ``(name, scalar)`` pairs,
    that name an argument the factory sets, or that are given for a DMC task."""
    if not isinstance(pairs, tuple) or not all(
        isinstance(pair, tuple) and len(pair) == 2 and isinstance(pair[0], str) for pair in pairs
    ):
        raise ValueError(f"gymnasium_kwargs must be a tuple of (name, value) pairs, got {pairs!r}")
    if pairs and backend != "gymnasium":
        raise ValueError(
            f"gymnasium_kwargs are arguments of gymnasium.make: a DMC task takes none, got "
            f"{dict(pairs)!r}"
        )
    names = [name for name, _ in pairs]
    for name, value in pairs:
        if not name.isidentifier():
            raise ValueError(f"gymnasium_kwargs: {name!r} is not an argument name")
        if name in RESERVED_GYMNASIUM_KWARGS:
            raise ValueError(
                f"gymnasium_kwargs: {name!r} is set from the config's "
                f"{RESERVED_GYMNASIUM_KWARGS[name]}; set that instead"
            )
        if names.count(name) > 1:
            raise ValueError(f"gymnasium_kwargs: {name!r} is given more than once")
        if value is not None and not isinstance(value, (bool, int, float, str)):
            raise ValueError(
                f"gymnasium_kwargs: {name}={value!r} is not a JSON scalar (bool, number, "
                "string or None)"
            )


def gymnasium_spec(env_id: str) -> Any:
    """Gymnasium's ``EnvSpec`` of an id, ``module:Name-vN`` too: the module, which registers
    the id when imported, is imported first, as :func:`gymnasium.make` does."""
    import gymnasium

    module, _, name = env_id.rpartition(":")
    if module:
        importlib.import_module(module)
    return gymnasium.spec(name)


def _gymnasium_defaults(env_id: str) -> tuple[int, int | None]:
    """The default action repeat and Gymnasium's step limit (``None``: none) of an id."""
    for known_id, repeat, limit in GYMNASIUM_TASKS.values():
        if env_id == known_id:
            return repeat, limit
    return GYMNASIUM_DEFAULT_ACTION_REPEAT, gymnasium_spec(env_id).max_episode_steps


def make_env(
    config: EnvConfig,
    device: torch.device | str = "cpu",
    *,
    render: bool = False,
    first_episode: int = 0,
) -> EnvBase:
    """Builds the TorchRL env (batch size ``[]``) described by ``config``.

    Keys: ``"observation"`` float32 ``[n]`` (the concatenated state vector, always present:
    it is free), ``"pixels"`` uint8 ``[3, S, S]`` (``from_pixels`` only), ``"action"``
    float32 in ``[-1, 1]``, ``"reward"`` float32 ``[1]`` (the sum over the repeated
    sub-steps), ``"done"`` / ``"terminated"`` / ``"truncated"``, ``"step_count"`` (int64
    ``[1]``, :class:`~torchrl.envs.StepCounter`, which truncates at ``max_episode_steps``)
    and ``"is_init"`` (bool ``[1]``, :class:`~torchrl.envs.InitTracker`, ``True`` on the
    first step of an episode so that planners can drop their warm start).

    Pixels are rendered once per env step, after the last sub-step. Rendering uses
    ``MUJOCO_GL=egl`` unless the variable was set before (see :mod:`.dmc`). DMC and
    Gymnasium MuJoCo pixel envs can share a process; ``close()`` them before it exits, or
    the EGL clean-up at exit prints harmless ``EGL_BAD_DISPLAY`` tracebacks.

    Args:
        config (EnvConfig): the task and its settings.
        device (torch.device, optional): device of the output tensors. Defaults to CPU.
        render (bool): add ``"pixels"`` even when ``config`` observes states (to watch the
            episodes); the observation the agent reads is unchanged. Defaults to ``False``.
        first_episode (int): the episode of the seed's sequence the first reset starts: the
            env is reset ``first_episode`` times before it is returned, so that an env
            built to continue a run (a resume) starts where the run's own env would have.
            Defaults to 0.

    Examples:
        >>> env = make_env(EnvConfig("cartpole-swingup", from_pixels=False, max_episode_steps=3))
        >>> td = env.rollout(10)
        >>> td["observation"].shape, td["next", "reward"].dtype, td["next", "truncated"][-1]
        (torch.Size([3, 5]), torch.float32, tensor([True]))

        The third episode of a seed, whether the env made two before or was built to skip them:

        >>> cfg = EnvConfig("cartpole-swingup", from_pixels=False, seed=3)
        >>> env = make_env(cfg)
        >>> starts = [env.reset()["observation"] for _ in range(3)]
        >>> torch.equal(make_env(cfg, first_episode=2).reset()["observation"], starts[2])
        True
    """
    _check_int("first_episode", first_episode, 0)
    cfg = config.resolved()
    if cfg.backend == "dmc":
        from gradcem_torchrl.envs.dmc import make_dmc_env

        domain, task = cfg.task.split("-", 1)
        base = make_dmc_env(
            domain,
            task,
            action_repeat=cfg.action_repeat,
            from_pixels=cfg.from_pixels or render,
            image_size=cfg.image_size,
            seed=cfg.seed,
            device=device,
        )
    else:
        from gradcem_torchrl.envs.gymnasium_envs import make_gymnasium_env

        base = make_gymnasium_env(
            cfg.gymnasium_id,
            make_kwargs=dict(cfg.gymnasium_kwargs),
            action_repeat=cfg.action_repeat,
            max_episode_steps=cfg.max_episode_steps,
            from_pixels=cfg.from_pixels or render,
            image_size=cfg.image_size,
            seed=cfg.seed,
            device=device,
        )
    for _ in range(first_episode):  # the base env: nothing downstream sees these resets
        base.reset()
    transforms = Compose(
        StepCounter(max_steps=cfg.max_episode_steps, step_count_key=STEP_COUNT_KEY),
        InitTracker(init_key=IS_INIT_KEY),
    )
    return TransformedEnv(base, transforms)
