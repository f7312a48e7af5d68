"""Gymnasium envs with continuous actions from pixels: Pendulum and HalfCheetah (PlaNet,
Hafner et al. 2019, Figure 5) and any other id with Box actions and observations.

:class:`ActionRepeatPixels` is a Gymnasium wrapper that repeats each action, sums the
rewards, stops early at the end of an episode and renders *once*, after the last sub-step
(Gymnasium's ``AddRenderObservation``, which TorchRL's ``GymWrapper(from_pixels=True)``
uses, renders after every sub-step). MuJoCo envs render directly at ``S×S`` (``width`` /
``height``); others (Pendulum: 500×500 with pygame) are resized with antialiased bilinear
interpolation (``torch.nn.functional.interpolate``, no torchvision).

This module is named ``gymnasium_envs`` rather than ``gym`` so that it can never shadow the
``gym`` package (TorchRL probes ``find_spec("gym")``, which a ``gym.py`` on ``sys.path`` would
answer).

Importing it sets two variables when they are unset, before Gymnasium's renderers load:
``MUJOCO_GL=egl`` (headless MuJoCo rendering, Mesa on CPU-only machines) and, when there is
no ``DISPLAY`` / ``WAYLAND_DISPLAY``, ``SDL_VIDEODRIVER=dummy`` (pygame needs no window for
``rgb_array``).
"""

from __future__ import annotations

import atexit
import os
import sys
from collections.abc import Mapping
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from gymnasium.wrappers import RescaleAction, TransformAction
from torchrl.envs import GymWrapper
from torchrl.envs.libs import utils as _torchrl_gym_utils

from gradcem_torchrl.envs.factory import gymnasium_spec

# TorchRL keeps the ImportError of its ``import gym`` attempt in a module global; its
# traceback pins every frame on the stack at first import (GymWrapper imports it lazily),
# so the caller's locals (e.g. other envs and their GL contexts) would live until exit.
# Import it here and drop that traceback.
if _torchrl_gym_utils.IMPORT_ERROR is not None:
    _torchrl_gym_utils.IMPORT_ERROR.__traceback__ = None

__all__ = ["MAX_SHADOW_SIZE", "ActionRepeatPixels", "frame_to_chw", "make_gymnasium_env"]

MAX_SHADOW_SIZE = 2048
"""Cap on a MuJoCo model's shadow-map size (dm_control's value; see make_gymnasium_env)."""


def frame_to_chw(frame: np.ndarray, size: int) -> np.ndarray:
    """Converts an ``[H, W, 3+]`` uint8 frame to ``[3, size, size]`` uint8 (CHW).

    Frames of another size are resized with bilinear interpolation and antialiasing.

    Examples:
        >>> frame_to_chw(np.full((500, 500, 3), 7, dtype=np.uint8), 64).shape
        (3, 64, 64)
    """
    chw = torch.from_numpy(np.ascontiguousarray(frame[..., :3])).permute(2, 0, 1)
    if tuple(chw.shape[-2:]) != (size, size):
        resized = F.interpolate(
            chw[None].float(), size=(size, size), mode="bilinear", antialias=True
        )
        chw = resized[0].round_().clamp_(0, 255).to(torch.uint8)
    return np.ascontiguousarray(chw.numpy())


def _keep_egl_display_for_dm_control() -> None:
    """Stops ``mujoco.egl`` from terminating the shared EGL display at exit.

    Its atexit hook (registered at its first context) runs before the hooks of dm_control
    contexts created earlier, which then fail with ``EGL_BAD_DISPLAY`` tracebacks at exit.
    Only done when dm_control is loaded; the OS reclaims the display at exit anyway.
    """
    egl = sys.modules.get("mujoco.egl")
    if egl is not None and "dm_control" in sys.modules:
        atexit.unregister(egl._terminate_display)


class ActionRepeatPixels(gymnasium.Wrapper):
    """Repeats actions, sums rewards and renders once per step, after the last sub-step.

    Observations are a dict: ``"observation"`` (the env's state vector as float32 ``[n]``)
    and, with ``from_pixels``, ``"pixels"`` (uint8 ``[3, S, S]``, one ``env.render()`` per
    step and per reset). Actions are clipped to the (already ``[-1, 1]``) action space. The
    info dict is dropped (per-sub-step infos do not sum meaningfully).

    Args:
        env (gymnasium.Env): the env, made with ``render_mode="rgb_array"`` if ``from_pixels``.
        repeat (int): sub-steps per step (``>= 1``).
        from_pixels (bool): add ``"pixels"``. Defaults to ``True``.
        image_size (int): ``S``. Defaults to 64.
        seed (int, optional): used by the first :meth:`reset` that is given no seed.

    Examples:
        >>> inner = gymnasium.make("Pendulum-v1")
        >>> env = ActionRepeatPixels(inner, repeat=2, from_pixels=False, seed=0)
        >>> obs, _ = env.reset()
        >>> obs["observation"].shape, obs["observation"].dtype
        ((3,), dtype('float32'))
    """

    def __init__(
        self,
        env: gymnasium.Env,
        repeat: int,
        from_pixels: bool = True,
        image_size: int = 64,
        seed: int | None = None,
    ) -> None:
        super().__init__(env)
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
            raise ValueError(f"repeat must be an int >= 1, got {repeat!r}")
        self.repeat = repeat
        self.from_pixels = from_pixels
        self.image_size = image_size
        self._pending_seed = seed
        n_obs = int(np.prod(env.observation_space.shape))
        obs_spaces = {"observation": spaces.Box(-np.inf, np.inf, (n_obs,), np.float32)}
        if from_pixels:
            obs_spaces["pixels"] = spaces.Box(0, 255, (3, image_size, image_size), np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = self._pending_seed if seed is None else seed
        self._pending_seed = None
        obs, _ = self.env.reset(seed=seed, options=options)
        return self._observe(obs), {}

    def step(self, action: np.ndarray):
        action = np.clip(action, self.action_space.low, self.action_space.high)
        total = 0.0
        for _ in range(self.repeat):
            obs, reward, terminated, truncated, _ = self.env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
        return self._observe(obs), total, terminated, truncated, {}

    def render_frame(self) -> np.ndarray:
        """One ``[3, S, S]`` uint8 frame of the current state (calls ``env.render()`` once).

        A Gymnasium MuJoCo renderer assumes its EGL context stays current; another
        renderer in the process (e.g. dm_control's) may have switched it, so make it
        current again first (cheap).
        """
        renderer = getattr(self.env.unwrapped, "mujoco_renderer", None)
        if renderer is not None and renderer.viewer is not None:
            renderer.viewer.make_context_current()
        frame = self.env.render()
        if renderer is not None:
            _keep_egl_display_for_dm_control()
        return frame_to_chw(frame, self.image_size)

    def _observe(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        out = {"observation": np.asarray(obs, dtype=np.float32).ravel()}
        if self.from_pixels:
            out["pixels"] = self.render_frame()
        return out


def _check_spaces(env: gymnasium.Env, env_id: str) -> None:
    """Raises the ``ValueError`` of spaces the planners and the world model cannot use:
    discrete or unbounded actions, observations that are not a float state vector."""
    box, observed = env.action_space, env.observation_space
    if not isinstance(box, spaces.Box) or not np.issubdtype(box.dtype, np.floating):
        raise ValueError(
            f"{env_id} has {type(box).__name__} actions; the planners search continuous "
            "(Box) action spaces."
        )
    if not isinstance(observed, spaces.Box):
        kind = f"a {type(observed).__name__}"
    elif len(observed.shape) >= 3:
        kind = f"images {observed.shape}"
    elif not np.issubdtype(observed.dtype, np.floating):
        kind = f"a Box of {observed.dtype} {observed.shape}, not floats"
    else:
        kind = None
    if kind is not None:
        raise ValueError(
            f"{env_id} observes {kind}; the world model reads a float state vector (a Box "
            "observation space), and renders its own frames with from_pixels."
        )
    if not (np.isfinite(box.low).all() and np.isfinite(box.high).all()):
        raise ValueError(
            f"{env_id} has unbounded actions ({box}): the planners' actions in [-1, 1] are "
            "rescaled onto the bounds, so they must be finite."
        )


def _make(env_id: str, extra: dict[str, Any], kwargs: dict[str, Any]) -> gymnasium.Env:
    """``gymnasium.make`` with the user's ``extra`` arguments and the factory's ``kwargs``; a
    missing package or an argument the env does not take is an error naming it."""
    try:
        return gymnasium.make(env_id, **extra, **kwargs)
    except gymnasium.error.DependencyNotInstalled as error:
        raise ImportError(f"{env_id} needs a package this install lacks: {error}") from None
    except TypeError as error:
        if not extra or "argument" not in str(error):
            raise
        raise ValueError(
            f"{env_id} does not take the gymnasium kwargs {extra!r}: {error}"
        ) from None


def make_gymnasium_env(
    env_id: str,
    *,
    action_repeat: int,
    max_episode_steps: int,
    from_pixels: bool = True,
    image_size: int = 64,
    seed: int = 0,
    device: torch.device | str | None = None,
    make_kwargs: Mapping[str, Any] | None = None,
) -> GymWrapper:
    """Builds the base (untransformed) TorchRL env of a Gymnasium task.

    The Gymnasium ``TimeLimit`` is set to ``max_episode_steps * action_repeat`` sub-steps so
    that it agrees with the ``StepCounter`` of :func:`~gradcem_torchrl.envs.make_env`.
    Actions are rescaled to ``[-1, 1]`` (``RescaleAction``; Pendulum's torque is ±2). For
    MuJoCo envs the shadow map is capped at :data:`MAX_SHADOW_SIZE` (faster frames under
    software rendering, no visible difference at 64×64).

    Args:
        env_id (str): Gymnasium id, e.g. ``"Pendulum-v1"`` or ``"HalfCheetah-v5"``.

    Keyword Args:
        action_repeat (int): sub-steps per env step.
        max_episode_steps (int): episode length in env steps (after repeat).
        from_pixels (bool): add ``"pixels"`` (``[3, S, S]`` uint8). Defaults to ``True``.
        image_size (int): ``S``. Defaults to 64.
        seed (int): seed of the first reset. Defaults to 0.
        device (torch.device, optional): device of the output tensors.
        make_kwargs (Mapping, optional): further ``gymnasium.make`` keyword arguments, e.g.
            ``{"terminate_when_unhealthy": False}`` (an argument the env does not take is a
            ``ValueError`` naming it).

    Examples:
        >>> env = make_gymnasium_env("Pendulum-v1", action_repeat=2, max_episode_steps=100)
        >>> td = env.reset()
        >>> td["pixels"].shape, td["pixels"].dtype, env.action_spec.space.high
        (torch.Size([3, 64, 64]), torch.uint8, tensor([1.]))
    """
    kwargs: dict = {"max_episode_steps": max_episode_steps * action_repeat}
    is_mujoco = "mujoco" in str(gymnasium_spec(env_id).entry_point)
    if from_pixels:
        kwargs["render_mode"] = "rgb_array"
        if is_mujoco:
            kwargs.update(width=image_size, height=image_size)
    env = _make(env_id, dict(make_kwargs or {}), kwargs)
    if is_mujoco:
        # HalfCheetah asks for a 4096² shadow map, slow under Mesa's software rendering;
        # dm_control's 2048 looks the same at 64×64.
        quality = env.unwrapped.model.vis.quality
        quality.shadowsize = min(int(quality.shadowsize), MAX_SHADOW_SIZE)
    try:
        _check_spaces(env, env_id)
    except ValueError:
        env.close()
        raise
    box = env.action_space
    if not (np.all(box.low == -1.0) and np.all(box.high == 1.0)):
        ones = np.ones(box.shape, dtype=box.dtype)
        env = RescaleAction(env, -ones, ones)
    if box.dtype != np.float32:  # the planners' float32 actions, in the env's own dtype
        unit = spaces.Box(-1.0, 1.0, box.shape, np.float32)
        env = TransformAction(env, lambda action: np.asarray(action, dtype=box.dtype), unit)
    env = ActionRepeatPixels(
        env, repeat=action_repeat, from_pixels=from_pixels, image_size=image_size, seed=seed
    )
    return GymWrapper(env, device=device)
