"""DeepMind Control Suite tasks with PlaNet's action repeat that renders only the last sub-step.

TorchRL's ``frame_skip`` (and dm_control's ``pixels.Wrapper`` under it) renders after
*every* physics step; at PlaNet's repeat of 8 (cartpole) that is 8 renders per action for
one kept frame. :class:`ActionRepeatRenderOnce` steps the physics ``repeat`` times, sums the
rewards, stops early if the episode ends and renders once; :class:`DMControlRepeatEnv` is
TorchRL's :class:`~torchrl.envs.DMControlWrapper` over it.

Importing this module sets ``MUJOCO_GL=egl`` when the variable is unset (headless rendering;
on a CPU-only machine EGL falls back to Mesa software rendering). dm_control reads it when
it is first imported, so if your code imports ``dm_control`` earlier, set ``MUJOCO_GL``
yourself first (``egl``, ``osmesa``, or ``glfw`` with a display); this module warns when
dm_control already picked ``glfw`` without a display.
"""

from __future__ import annotations

import collections
import os
import sys
import warnings
from typing import Any

_GL_CHOSEN_BEFORE = "MUJOCO_GL" not in os.environ and "dm_control._render" in sys.modules
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from dm_control import _render, suite  # noqa: E402
from dm_env import TimeStep, specs  # noqa: E402
from torchrl.envs import DMControlWrapper  # noqa: E402

__all__ = [
    "ActionRepeatRenderOnce",
    "DMControlRepeatEnv",
    "dmc_tasks",
    "make_dmc_env",
    "planet_camera_id",
]

if _GL_CHOSEN_BEFORE and _render.BACKEND == "glfw" and not os.environ.get("DISPLAY"):
    warnings.warn(
        "dm_control was imported before MUJOCO_GL was set and picked the glfw backend "
        "without a display: rendering pixels will fail. Set MUJOCO_GL=egl before importing "
        "dm_control (or import gradcem_torchrl.envs.dmc first).",
        RuntimeWarning,
        stacklevel=2,
    )


MAX_ACTION_BOUND = 1e6
"""Action bounds beyond this are taken as no limit (dm_control's lqr: ±1e10)."""


def dmc_tasks() -> tuple[str, ...]:
    """Every task of the DMC suite, as ``"domain-task"`` (``suite.ALL_TASKS``)."""
    return tuple(f"{domain}-{task}" for domain, task in suite.ALL_TASKS)


def planet_camera_id(domain: str) -> int:
    """PlaNet's camera: ``2`` for quadruped, ``0`` for every other domain."""
    return 2 if domain == "quadruped" else 0


class ActionRepeatRenderOnce:
    """A dm_env environment that repeats actions and renders only after the last sub-step.

    Wraps a ``dm_control.rl.control.Environment``. One :meth:`step` applies the action
    ``repeat`` times (stopping early at the end of an episode), returns the *sum* of the
    rewards as float32, and the observation of the last sub-step:

    - ``"observation"``: float32 ``[n]``, the task's observations flattened and concatenated
      in the task's order (e.g. cartpole: position ``[3]`` then velocity ``[2]``);
    - ``"pixels"`` (``from_pixels`` only): uint8 ``[3, S, S]`` (CHW), one
      ``physics.render(height=S, width=S, camera_id=camera_id)`` per step and per reset.

    Actions are float32 in ``[-1, 1]``, clipped, and mapped affinely onto the task's bounds.

    Args:
        env (dm_control.rl.control.Environment): the environment (e.g. from ``suite.load``).
        repeat (int): number of physics steps per action (``>= 1``).
        from_pixels (bool): add the rendered ``"pixels"`` observation.
        image_size (int): ``S``, the side of the square rendered frame.
        camera_id (int): the camera to render from (see :func:`planet_camera_id`).

    Examples:
        >>> from dm_control import suite
        >>> inner = suite.load("cartpole", "swingup", task_kwargs={"random": 0})
        >>> env = ActionRepeatRenderOnce(inner, repeat=8, from_pixels=False)
        >>> first = env.reset()
        >>> ts = env.step(np.zeros(1, dtype=np.float32))
        >>> ts.observation["observation"].shape, ts.observation["observation"].dtype
        ((5,), dtype('float32'))
    """

    def __init__(
        self,
        env,
        repeat: int,
        from_pixels: bool = True,
        image_size: int = 64,
        camera_id: int = 0,
    ) -> None:
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
            raise ValueError(f"repeat must be an int >= 1, got {repeat!r}")
        self._env = env
        self.repeat = repeat
        self.from_pixels = from_pixels
        self.render_kwargs = {"height": image_size, "width": image_size, "camera_id": camera_id}
        if from_pixels:  # the offscreen framebuffer (480 × 640 by default) must hold a frame
            visual = env.physics.model.vis.global_
            visual.offwidth = max(int(visual.offwidth), image_size)
            visual.offheight = max(int(visual.offheight), image_size)
        inner = env.action_spec()
        self._low = np.asarray(inner.minimum, dtype=np.float64)
        self._high = np.asarray(inner.maximum, dtype=np.float64)
        n_obs = sum(int(np.prod(s.shape)) for s in env.observation_spec().values())
        self._observation_spec = collections.OrderedDict(
            observation=specs.Array((n_obs,), np.float32, name="observation")
        )
        if from_pixels:
            self._observation_spec["pixels"] = specs.BoundedArray(
                (3, image_size, image_size), np.uint8, 0, 255, name="pixels"
            )
        self._action_spec = specs.BoundedArray(inner.shape, np.float32, -1.0, 1.0, name="action")

    @property
    def physics(self):
        """The wrapped environment's physics (``render`` is called on it)."""
        return self._env.physics

    @property
    def task(self):
        """The wrapped environment's task (its ``_random`` is what TorchRL's seeding sets)."""
        return self._env.task

    @property
    def env(self):
        """The wrapped ``dm_control`` environment."""
        return self._env

    def observation_spec(self) -> collections.OrderedDict:
        return self._observation_spec

    def action_spec(self) -> specs.BoundedArray:
        return self._action_spec

    def reward_spec(self) -> specs.Array:
        return specs.Array((), np.float32, name="reward")

    def discount_spec(self) -> specs.Array:
        return self._env.discount_spec()

    def reset(self) -> TimeStep:
        time_step = self._env.reset()
        return time_step._replace(observation=self._observe(time_step.observation))

    def step(self, action: np.ndarray) -> TimeStep:
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        action = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        total = 0.0
        for _ in range(self.repeat):
            time_step = self._env.step(action)
            total += float(time_step.reward or 0.0)
            if time_step.last():
                break
        return time_step._replace(
            reward=np.float32(total), observation=self._observe(time_step.observation)
        )

    def _observe(self, observation: collections.OrderedDict) -> collections.OrderedDict:
        state = [np.asarray(v, dtype=np.float32).ravel() for v in observation.values()]
        out = collections.OrderedDict(observation=np.concatenate(state))
        if self.from_pixels:
            frame = self.render()
            out["pixels"] = np.ascontiguousarray(frame.transpose(2, 0, 1))
        return out

    def render(self) -> np.ndarray:
        """One ``[S, S, 3]`` uint8 frame of the current physics state.

        dm_control caches which GL context it believes is current, so when another
        MuJoCo renderer (e.g. a Gymnasium MuJoCo env) makes its own EGL
        context current or releases the thread, dm_control would silently draw with the
        wrong context (wrong textures, or garbage). Making our context current again
        before each frame costs ~0.02 ms and makes mixed use in one process safe.
        """
        physics = self._env.physics
        gl = physics.contexts.gl
        with gl.make_current() as ctx:
            ctx.call(gl._platform_make_current)
        return physics.render(**self.render_kwargs)

    def close(self) -> None:
        self._env.close()


class DMControlRepeatEnv(DMControlWrapper):
    """TorchRL's :class:`~torchrl.envs.DMControlWrapper` over :class:`ActionRepeatRenderOnce`.

    The parent class is only made to accept the repeating wrapper (its ``_check_kwargs``
    admits ``control.Environment`` and ``pixels.Wrapper`` only). Keys:
    ``"observation"`` float32 ``[n]``, ``"pixels"`` uint8 ``[3, S, S]`` (from pixels),
    ``"action"`` float32 in ``[-1, 1]``, ``"reward"`` float32 ``[1]`` (summed over the
    sub-steps), ``"done"`` / ``"terminated"`` / ``"truncated"``. Do not pass ``frame_skip``
    or ``from_pixels``: the wrapper repeats and renders.

    Args:
        env (ActionRepeatRenderOnce): the repeating dm_env environment.

    Keyword Args:
        device (torch.device, optional): device of the output tensors. Defaults to CPU.

    Examples:
        >>> from dm_control import suite
        >>> inner = suite.load("cartpole", "balance", task_kwargs={"random": 0})
        >>> env = DMControlRepeatEnv(ActionRepeatRenderOnce(inner, repeat=8, from_pixels=False))
        >>> env.rollout(2)["next", "reward"].shape
        torch.Size([2, 1])
    """

    def __init__(self, env: ActionRepeatRenderOnce | None = None, **kwargs: Any) -> None:
        # TorchRL's wrapper takes frame_skip out of the kwargs before _check_kwargs sees them.
        if "frame_skip" in kwargs:
            raise TypeError(
                "frame_skip is handled by ActionRepeatRenderOnce (its repeat); do not pass it"
            )
        super().__init__(env, **kwargs)

    def _build_env(self, env: ActionRepeatRenderOnce, **kwargs) -> ActionRepeatRenderOnce:
        env = super()._build_env(env, **kwargs)
        self.from_pixels = env.from_pixels
        return env

    def _check_kwargs(self, kwargs: dict) -> None:
        env = kwargs.get("env")
        if not isinstance(env, ActionRepeatRenderOnce):
            raise TypeError(f"env must be an ActionRepeatRenderOnce, got {type(env).__name__}")
        if "from_pixels" in kwargs:
            raise TypeError("from_pixels is handled by ActionRepeatRenderOnce; do not pass it")


def make_dmc_env(
    domain: str,
    task: str,
    *,
    action_repeat: int,
    from_pixels: bool = True,
    image_size: int = 64,
    seed: int = 0,
    device: torch.device | str | None = None,
) -> DMControlRepeatEnv:
    """Builds the base (untransformed) TorchRL env of a DMC task.

    The dm_control time limit is lifted (``time_limit=inf``): episodes are truncated by the
    ``StepCounter`` that :func:`~gradcem_torchrl.envs.make_env` adds, so use that function
    unless you add your own limit. The task's random state is seeded with ``seed``.

    Args:
        domain (str): dm_control domain, e.g. ``"cartpole"``.
        task (str): task of the domain, e.g. ``"swingup"``.

    Keyword Args:
        action_repeat (int): physics steps per env step.
        from_pixels (bool): add ``"pixels"`` (``[3, S, S]`` uint8). Defaults to ``True``.
        image_size (int): ``S``. Defaults to 64.
        seed (int): seed of the task's random state. Defaults to 0.
        device (torch.device, optional): device of the output tensors.

    Examples:
        >>> env = make_dmc_env("reacher", "easy", action_repeat=4, from_pixels=False)
        >>> env.observation_spec["observation"].shape, env.action_spec.shape
        (torch.Size([6]), torch.Size([2]))
    """
    inner = suite.load(domain, task, task_kwargs={"random": seed, "time_limit": float("inf")})
    bounds = inner.action_spec()
    widest = float(np.max(np.abs([bounds.minimum, bounds.maximum])))
    if not np.isfinite(widest) or widest > MAX_ACTION_BOUND:
        inner.close()
        raise ValueError(
            f"{domain}-{task} has actuators without control limits (action bounds up to "
            f"{widest:.3g}): the planners' actions in [-1, 1] are mapped onto the bounds, so "
            "this task is not supported."
        )
    wrapped = ActionRepeatRenderOnce(
        inner,
        repeat=action_repeat,
        from_pixels=from_pixels,
        image_size=image_size,
        camera_id=planet_camera_id(domain),
    )
    return DMControlRepeatEnv(wrapped, device=device)
