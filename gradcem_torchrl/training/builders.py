"""Builds the collaborators of a training run from its configuration."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.util
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import NestedKey
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    SliceSampler,
    TensorDictReplayBuffer,
    TensorSpec,
)
from torchrl.envs import EnvBase, SerialEnv, TransformedEnv
from torchrl.modules.planners import MPCPlannerBase
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger

from gradcem_torchrl.envs import EnvConfig, make_env
from gradcem_torchrl.logging import CollectorRecorder, RecorderConfig
from gradcem_torchrl.logging.transform import RecordSteps
from gradcem_torchrl.planners import PlannerConfig, make_planner
from gradcem_torchrl.training.checkpointing import RunCheckpointer
from gradcem_torchrl.training.config import LogConfig, OptimConfig, ReplayConfig, TrainConfig
from gradcem_torchrl.training.layout import RunFolder
from gradcem_torchrl.training.replay_storage import WrittenStepsCheckpointer
from gradcem_torchrl.training.trajectories import TRAJ_KEY
from gradcem_torchrl.world_model import (
    LatentImaginationEnv,
    PlaNetPolicy,
    PlaNetWorldModel,
    WorldModelConfig,
)

__all__ = [
    "TRAJ_KEY",
    "batched_env",
    "build_checkpointer",
    "build_env",
    "build_loggers",
    "build_optimizer",
    "build_planner",
    "build_replay_buffer",
    "build_world_model",
    "env_seed",
    "episode_steps",
    "model_config_for",
    "recorder_config",
    "replay_keys",
    "resolve_device",
]


def resolve_device(name: str | None) -> torch.device:
    """``name``, or CUDA when available and ``name`` is ``None``.

    Raises:
        ValueError: a name torch does not read as a device, or CUDA asked for (e.g. by a
            checkpoint trained on a GPU) where there is none.
    """
    if name is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as error:  # torch's own words on what a device string is
        raise ValueError(f"device {name!r} is not a device: {error}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"device {name!r} was asked for, but this machine has no CUDA device: pass "
            "--device cpu (or device='cpu')."
        )
    if (
        device.type == "cuda"
        and (device.index or 0) > 0
        and device.index >= torch.cuda.device_count()
    ):
        raise ValueError(
            f"device {name!r} was asked for, but this machine has "
            f"{torch.cuda.device_count()} CUDA device(s), numbered from 0."
        )
    if device.type not in ("cpu", "cuda", "meta"):  # meta: the tests' stand-in device
        try:
            torch.empty(0, device=device)
        except (RuntimeError, AssertionError, ImportError) as error:  # a missing backend
            first = str(error).strip().splitlines()[0] if str(error).strip() else type(error)
            raise ValueError(
                f"device {name!r} is not usable on this machine ({first}): pass --device "
                "cpu (or device='cpu')."
            ) from None
    return device


def build_env(
    config: EnvConfig,
    policy: PlaNetPolicy,
    *,
    seed: int,
    recorder: CollectorRecorder | None = None,
    render: bool = False,
    envs: int = 1,
    first_episode: int = 0,
) -> TransformedEnv:
    """The real environment, with the policy's belief carried from step to step, and every
    step written to ``recorder``'s episode files as it is made (when given). ``render``
    adds camera frames to a state-based env (for the episode logs); ``envs`` > 1 steps that
    many (seeded by :func:`env_seed`) together in a batched env, planned for in one
    call. Each env's first reset starts episode ``first_episode`` of its seed's sequence
    (:func:`~gradcem_torchrl.envs.make_env`): a resumed run's envs go on where its own left
    off."""
    env = batched_env(config, seed, render, envs, first_episode)
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    env.append_transform(policy.make_tensordict_primer())
    if recorder is not None:
        env.append_transform(RecordSteps(recorder))
    return env


def batched_env(
    config: EnvConfig, seed: int, render: bool, envs: int, first_episode: int = 0
) -> EnvBase:
    """One env, or a :class:`~torchrl.envs.SerialEnv` of ``envs`` differently seeded ones
    (env ``i`` seeded ``env_seed(seed, i)``), each starting at episode ``first_episode`` of
    its seed's sequence."""
    if envs == 1:
        return make_env(
            dataclasses.replace(config, seed=seed), render=render, first_episode=first_episode
        )
    makers = [
        functools.partial(
            make_env,
            dataclasses.replace(config, seed=env_seed(seed, i)),
            render=render,
            first_episode=first_episode,
        )
        for i in range(envs)
    ]
    return SerialEnv(envs, makers)


def env_seed(seed: int, index: int) -> int:
    """The seed of env ``index`` of a batch seeded ``seed``: ``seed`` itself for the first,
    a 31-bit hash of ``(seed, index)`` for the others.

    A run's other envs must not replay another run's: with ``seed + index``, the second env
    of seed 0 would be the first of seed 1, so the runs of a multi-seed study with two envs
    each would share half their episodes.

    Examples:
        >>> env_seed(7, 0)
        7
        >>> env_seed(0, 1) != env_seed(1, 0) and env_seed(0, 1) == env_seed(0, 1)
        True
    """
    if index < 0:
        raise ValueError(f"env index must be >= 0, got {index}.")
    if index == 0:
        return seed
    digest = hashlib.sha256(f"gradcem-torchrl env {seed} {index}".encode()).digest()
    return int.from_bytes(digest[:4], "little") >> 1


def episode_steps(config: EnvConfig) -> int:
    """Steps of one episode (the control tasks are fixed-length after action repeat)."""
    return config.resolved().max_episode_steps


PIXEL_SIZE = 64
"""The frame size TorchRL's ``ObsEncoder`` / ``ObsDecoder`` (PlaNet's networks) take."""


def model_config_for(
    config: WorldModelConfig, env_config: EnvConfig, env: EnvBase
) -> WorldModelConfig:
    """The world-model config with the observation kind and sizes of ``env`` filled in."""
    action_dim = env.action_spec.shape[-1]
    if env_config.from_pixels:
        size = env_config.resolved().image_size
        if size != PIXEL_SIZE:
            raise ValueError(
                f"The PlaNet pixel encoder and decoder take {PIXEL_SIZE}×{PIXEL_SIZE} frames; "
                f"got image_size={size} (env.image_size)."
            )
        return dataclasses.replace(config, observation="pixels", action_dim=action_dim)
    obs_dim = env.observation_spec["observation"].shape[-1]
    return dataclasses.replace(
        config, observation="vector", observation_dim=obs_dim, action_dim=action_dim
    )


def build_world_model(config: WorldModelConfig, device: torch.device) -> PlaNetWorldModel:
    return PlaNetWorldModel(config).to(device)


def build_planner(
    config: PlannerConfig, model: PlaNetWorldModel, action_spec: TensorSpec
) -> MPCPlannerBase:
    """A planner over the latent imagination env of ``model`` with the real ``action_spec``,
    imagining in ``config.precision``."""
    env = LatentImaginationEnv(model, action_spec, precision=config.precision)
    return make_planner(config, env)


def replay_keys(model_config: WorldModelConfig) -> list[NestedKey]:
    """What the buffer stores: what training reads, and the trajectory id. Root pixels are
    dropped: the model only encodes ``("next", obs)``, so storing both would double memory."""
    obs = model_config.observation_key
    return ["action", ("next", obs), ("next", "reward"), ("next", "done"), TRAJ_KEY]


def build_replay_buffer(
    config: ReplayConfig, scratch_dir: Path | None, device: torch.device | str = "cpu"
) -> TensorDictReplayBuffer:
    """Trajectory slices of ``sequence_length`` that never cross episodes.

    A RAM storage lives on ``device`` (the model's), so samples need no copy; a memory-mapped
    one is on the CPU's disk, and the training loop moves its samples to the model. Either
    is checkpointed by :class:`WrittenStepsCheckpointer`: the steps written, not the capacity.
    """
    if config.memmap:
        storage = LazyMemmapStorage(config.capacity, scratch_dir=scratch_dir, device="cpu")
    else:
        storage = LazyTensorStorage(config.capacity, device=device)
    sampler = SliceSampler(slice_len=config.sequence_length, traj_key=TRAJ_KEY, strict_length=True)
    return TensorDictReplayBuffer(
        storage=storage,
        sampler=sampler,
        batch_size=config.batch_sequences * config.sequence_length,
        checkpointer=WrittenStepsCheckpointer(),
    )


def check_loggers_installed(config: LogConfig) -> None:
    """Refuses, before a run makes anything, TensorBoard logging without its package."""
    if config.tensorboard and importlib.util.find_spec("tensorboard") is None:
        raise ImportError(_NO_TENSORBOARD)


_NO_TENSORBOARD = (
    "log.tensorboard=True needs the 'tensorboard' package: pip install "
    "'gradcem-torchrl[tensorboard]', or train with log.tensorboard=False (--no-tensorboard)."
)


def build_loggers(config: LogConfig, run_dir: Path) -> list[Logger]:
    """CSV always; TensorBoard when asked (with a clear error if it is not installed)."""
    loggers: list[Logger] = [CSVLogger(RunFolder.LOGS, log_dir=str(run_dir))]
    if config.tensorboard:
        try:
            loggers.append(TensorboardLogger(RunFolder.TENSORBOARD, log_dir=str(run_dir)))
        except ImportError as error:
            raise ImportError(_NO_TENSORBOARD) from error
    return loggers


def recorder_config(config: TrainConfig, run_dir: Path) -> RecorderConfig:
    """The episode-log settings with the folder inside ``run_dir`` and the env's pixels key."""
    return dataclasses.replace(
        config.record,
        folder=str(run_dir / config.record.folder),
        pixels_key="pixels" if config.env.from_pixels or config.record.render_frames else None,
    )


def build_optimizer(config: OptimConfig, model: torch.nn.Module) -> torch.optim.Adam:
    """PlaNet's Adam over the world model's parameters."""
    return torch.optim.Adam(model.parameters(), lr=config.lr, eps=config.eps)


def build_checkpointer(
    config: TrainConfig,
    run_dir: Path,
    *,
    agent: dict[str, Any] | None = None,
    include_buffer: bool | None = None,
    step_by: Literal["frames", "updates"] = "frames",
) -> RunCheckpointer:
    """Rotated checkpoints under ``run_dir/checkpoints`` that carry the whole config, and
    ``agent`` (:meth:`AgentSpec.to_dict <gradcem_torchrl.training.agent.AgentSpec.to_dict>`),
    numbered by ``step_by``."""
    keep = config.checkpoint.include_buffer if include_buffer is None else include_buffer
    return RunCheckpointer(
        RunFolder(run_dir).checkpoints,
        config.to_dict(),
        keep_last=config.checkpoint.keep_last,
        include_buffer=keep,
        logs=RunFolder(run_dir).logs,
        agent=agent,
        step_by=step_by,
    )
