"""Typed configuration of a training run: one dataclass per concern (the presets are
:mod:`gradcem_torchrl.training.presets`)."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

import torch

from gradcem_torchrl.envs import EnvConfig
from gradcem_torchrl.logging import RecorderConfig
from gradcem_torchrl.planners import PlannerConfig
from gradcem_torchrl.precision import PRECISIONS, Precision
from gradcem_torchrl.world_model import WorldModelConfig

__all__ = [
    "COLLECTORS",
    "CheckpointConfig",
    "CollectConfig",
    "EvalConfig",
    "LogConfig",
    "OptimConfig",
    "ReplayConfig",
    "TrainConfig",
    "config_from_dict",
    "section_from_dict",
]


COLLECTORS = ("single", "multisync", "multiasync", "ray")
"""The collectors a run can use (:attr:`CollectConfig.collector`)."""


@dataclass(frozen=True)
class CollectConfig:
    """How experience is gathered in the real environment."""

    seed_episodes: int = 5
    """Episodes of uniformly random actions before training starts (PlaNet: 5)."""
    episodes_per_iteration: int = 1
    """Episodes collected between two rounds of model updates (PlaNet: 1)."""
    total_episodes: int = 1000
    """Episodes to collect in the whole run, seed episodes included."""
    exploration_noise: float = 0.3
    """Std of the Gaussian noise added to planned actions while collecting."""
    collector: str = "single"
    """How steps are collected (TorchRL's collectors): ``single`` (one ``Collector`` in the
    learner's process), ``multisync`` (``MultiSyncCollector``: every batch holds every
    worker's share), ``multiasync`` (``MultiAsyncCollector``: each batch is one worker's,
    the others keep collecting) or ``ray`` (``RayCollector`` on a Ray cluster, asynchronous
    as ``multiasync``; ``pip install -e ".[ray]"``)."""
    workers: int = 1
    """Collection processes (``multisync``, ``multiasync``) or Ray actors (``ray``); each
    plans with the learner's weights, sent after every round of updates."""
    envs_per_worker: int = 1
    """Environments each worker steps together (one batched planner call for all of them);
    with ``single``, environments in the learner's process."""

    def __post_init__(self) -> None:
        _check_at_least(
            1,
            **{
                "collect.episodes_per_iteration": self.episodes_per_iteration,
                "collect.total_episodes": self.total_episodes,
            },
        )
        _check_positive_float("collect.exploration_noise", self.exploration_noise, zero=True)
        if self.collector not in COLLECTORS:
            raise ValueError(
                f"collect.collector must be one of {', '.join(COLLECTORS)}, got {self.collector!r}."
            )
        if self.workers < 1 or self.envs_per_worker < 1:
            raise ValueError(
                f"collect.workers and collect.envs_per_worker must be at least 1, got "
                f"{self.workers} and {self.envs_per_worker}."
            )
        if self.collector == "single" and self.workers != 1:
            raise ValueError(
                f"collect.workers={self.workers} needs a multi-worker collector "
                "(--collector multisync, multiasync or ray); 'single' has one."
            )
        share = self.envs_per_batch
        if self.episodes_per_iteration % share:
            raise ValueError(
                f"collect.episodes_per_iteration ({self.episodes_per_iteration}) must be a "
                f"multiple of the {share} environments that fill one batch with whole "
                f"episodes ({self._batch_envs_text()}): e.g. --episodes-per-iteration {share}."
            )

    @property
    def envs_per_batch(self) -> int:
        """Environments whose episodes make one collected batch: every worker's with
        ``multisync``, one worker's with the asynchronous collectors."""
        if self.collector == "multisync":
            return self.workers * self.envs_per_worker
        return self.envs_per_worker

    def _batch_envs_text(self) -> str:
        if self.collector == "multisync":
            return f"{self.workers} workers x {self.envs_per_worker} envs per worker"
        return f"{self.envs_per_worker} envs per worker, one worker per batch"


@dataclass(frozen=True)
class ReplayConfig:
    """The replay buffer of trajectories."""

    capacity: int = 1_000_000
    """Transitions kept (oldest dropped first). Online training only: offline training
    (``--offline``) samples every step of the logs it converted."""
    batch_sequences: int = 50
    """Sequences per training batch."""
    sequence_length: int = 50
    """Steps per sequence; slices never cross episodes."""
    memmap: bool = True
    """Store on disk with memory-mapped tensors (large buffers); else in RAM. Online
    training only: offline training's converted logs are always memory-mapped."""

    def __post_init__(self) -> None:
        _check_at_least(
            1, **{"replay.capacity": self.capacity, "replay.batch_sequences": self.batch_sequences}
        )
        _check_at_least(2, **{"replay.sequence_length": self.sequence_length})


@dataclass(frozen=True)
class OptimConfig:
    """World-model optimisation (PlaNet's defaults)."""

    lr: float = 1e-3
    """Adam learning rate."""
    eps: float = 1e-4
    """Adam epsilon."""
    grad_clip: float = 1000.0
    """Gradient-norm clip."""
    updates_per_iteration: int = 100
    """Gradient updates after each collection round."""
    precision: Precision = "float32"
    """What the updates' forward pass computes in: ``float32``, ``bfloat16`` (under
    ``torch.autocast``; weights, gradients, Adam's moments and the loss terms computed
    from the networks' outputs stay float32) or ``auto``
    (bf16 where the device has bf16 matrix units and the model gains from them: pixel
    models; vector models :data:`~gradcem_torchrl.precision.AUTO_MIN_WIDTH` wide)."""

    def __post_init__(self) -> None:
        _check_positive_float("optim.lr", self.lr)
        _check_positive_float("optim.eps", self.eps)
        _check_positive_float("optim.grad_clip", self.grad_clip, infinite=True)
        _check_at_least(0, **{"optim.updates_per_iteration": self.updates_per_iteration})
        if self.precision not in PRECISIONS:
            raise ValueError(
                f"optim.precision must be one of {PRECISIONS}, got {self.precision!r}."
            )


@dataclass(frozen=True)
class EvalConfig:
    """Deterministic evaluation episodes (no exploration noise)."""

    every_episodes: int = 10
    """Evaluate after every this many collected episodes (0: never)."""
    episodes: int = 1
    """Episodes per evaluation."""

    def __post_init__(self) -> None:
        _check_at_least(0, **{"eval.every_episodes": self.every_episodes})
        _check_at_least(1, **{"eval.episodes": self.episodes})


@dataclass(frozen=True)
class CheckpointConfig:
    """Checkpoints that resume a run exactly."""

    every_episodes: int = 10
    """Checkpoint after every this many collected episodes (0: only at the end)."""
    keep_last: int = 2
    """Checkpoints kept by rotation."""
    include_buffer: bool = True
    """Save the replay buffer too (large for pixel runs); without it a run cannot be
    resumed (:func:`~gradcem_torchrl.training.train` refuses), only continued offline."""

    def __post_init__(self) -> None:
        _check_at_least(0, **{"checkpoint.every_episodes": self.every_episodes})
        _check_at_least(1, **{"checkpoint.keep_last": self.keep_last})


@dataclass(frozen=True)
class LogConfig:
    """Scalars to CSV and TensorBoard."""

    tensorboard: bool = True
    """Also write TensorBoard event files under ``RUN_DIR/tensorboard``."""
    every_updates: int = 25
    """Log the losses every this many updates."""
    progress_bar: bool = True
    """Show a progress bar over episodes."""

    def __post_init__(self) -> None:
        _check_at_least(1, **{"log.every_updates": self.every_updates})


MAX_SEED = 2**31
"""Seeds are below this: env seeds add episode and evaluation offsets to them."""


@dataclass(frozen=True)
class TrainConfig:
    """A whole training run."""

    env: EnvConfig = field(default_factory=lambda: EnvConfig(task="cartpole-swingup"))
    """The real environment."""
    model: WorldModelConfig = field(default_factory=WorldModelConfig)
    """World-model sizes; observation kind and sizes are filled in from the env."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """The planner and its budget (PlaNet: H=12, T=10, G=1000, K=100)."""
    collect: CollectConfig = field(default_factory=CollectConfig)
    """Collection."""
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    """Replay buffer."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Optimisation."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Evaluation."""
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    """Checkpointing."""
    log: LogConfig = field(default_factory=LogConfig)
    """Logging."""
    record: RecorderConfig = field(
        default_factory=lambda: RecorderConfig(observation_keys=("observation",))
    )
    """MCAP episode logs of every collected and evaluation episode (``folder`` is relative
    to the run folder; ``enabled=False`` switches them off)."""
    seed: int = 0
    """Seeds torch, the environments and the replay sampler (``env.seed`` is not read: a
    new run refuses one other than 0)."""
    device: str | None = None
    """``cpu``, ``cuda``, ...; ``None`` picks CUDA when available."""

    def __post_init__(self) -> None:
        if self.collect.seed_episodes < 1:
            raise ValueError("collect.seed_episodes must be at least 1 (the buffer starts empty).")
        if self.collect.total_episodes < self.collect.seed_episodes:
            raise ValueError(
                f"collect.total_episodes ({self.collect.total_episodes}) must include the "
                f"{self.collect.seed_episodes} seed episodes."
            )
        if self.collect.total_episodes % self.collect.episodes_per_iteration:
            raise ValueError(
                f"collect.total_episodes ({self.collect.total_episodes}) must be a multiple of "
                f"collect.episodes_per_iteration ({self.collect.episodes_per_iteration}): "
                "batches hold whole sets of episodes."
            )
        renders = self.env.from_pixels or (self.record.enabled and self.record.render_frames)
        if self.collect.collector == "ray" and renders:
            raise ValueError(
                "collect.collector='ray' cannot render (pixel observations or recorded "
                "frames): MuJoCo's EGL context is made current on a Ray actor's main thread "
                "when its env is built, and Ray runs the collection on another thread. Use "
                "--collector multisync or multiasync for pixels."
            )
        episode_steps = self.env.resolved().max_episode_steps
        if self.replay.capacity < episode_steps:
            raise ValueError(
                f"replay.capacity ({self.replay.capacity}) holds less than one episode "
                f"({episode_steps} steps, env.max_episode_steps): no whole episode to sample "
                "sequences from."
            )
        if self.replay.sequence_length > episode_steps:
            raise ValueError(
                f"replay.sequence_length ({self.replay.sequence_length}) is longer than an "
                f"episode ({episode_steps} steps, env.max_episode_steps): the buffer samples "
                "slices within episodes."
            )
        if self.device is not None:
            try:
                torch.device(self.device)
            except (RuntimeError, TypeError) as error:
                raise ValueError(f"device {self.device!r} is not a device: {error}") from None
        if not 0 <= self.seed < MAX_SEED:
            raise ValueError(
                f"seed must be in [0, 2**31) (the environments' NumPy seeds are offset from "
                f"it and must stay below 2**32), got {self.seed}."
            )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


_RENAMED: dict[str, dict[str, str]] = {
    "planner": {
        "horizon": "planning_horizon",
        "iterations": "optim_steps",
        "candidates": "num_candidates",
    },
}
"""Fields renamed since checkpoints were first written (old name → new), per section."""


def config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """Rebuilds a :class:`TrainConfig` from :meth:`TrainConfig.to_dict` (e.g. a checkpoint's).

    Checkpoints written before a field was renamed (:data:`_RENAMED`) load under the new name;
    a field added since takes its default.

    Raises:
        ValueError: an unknown section or field (a configuration written by a newer version),
            a section that is not a mapping, or a value the section refuses.
    """
    if not isinstance(data, dict):
        raise ValueError(f"A configuration is a mapping of sections, got {type(data).__name__}.")
    return TrainConfig(**{name: section_from_dict(name, value) for name, value in data.items()})


def section_from_dict(name: str, value: Any) -> Any:
    """One section of :func:`config_from_dict`: its dataclass (renamed fields under their new
    names, added ones at their defaults), or the plain value of ``seed`` and ``device``."""
    parts = {f.name for f in dataclasses.fields(TrainConfig)}
    if name not in parts:
        raise ValueError(f"Unknown configuration section {name!r}.")
    default = getattr(TrainConfig(), name)
    if not dataclasses.is_dataclass(default):
        return value
    if not isinstance(value, dict):
        raise ValueError(
            f"The configuration section {name!r} must be a mapping, got {type(value).__name__}."
        )
    renamed = _RENAMED.get(name, {})
    fields = {renamed.get(k, k): _tuples(v) for k, v in value.items()}
    known = {f.name for f in dataclasses.fields(default)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(
            f"Unknown field(s) {', '.join(map(repr, unknown))} in the configuration section "
            f"{name!r} (written by a newer version?)."
        )
    return type(default)(**fields)


def section_as_json(section: Any) -> Any:
    """A section as :meth:`TrainConfig.to_dict` then JSON give it (tuples → lists), to
    compare with one read back from a file."""
    value = dataclasses.asdict(section) if dataclasses.is_dataclass(section) else section
    return json.loads(json.dumps(value))


def _check_at_least(minimum: int, **values: int) -> None:
    """Each value is an int (not a bool) of at least ``minimum``, else a ``ValueError``
    naming its field."""
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise ValueError(f"{name} must be an integer of at least {minimum}, got {value!r}.")


def _check_positive_float(
    name: str, value: float, *, zero: bool = False, infinite: bool = False
) -> None:
    """``value`` is a real number above 0 (``zero``: or 0), finite unless ``infinite``
    (``grad_clip=inf``: no clipping); else a ``ValueError`` naming the field. A negative
    clip would flip the gradients, a zero one erase them."""
    real = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not real or math.isnan(value) or (math.isinf(value) and not infinite):
        raise ValueError(f"{name} must be a finite number, got {value!r}.")
    if value < 0 or (value == 0 and not zero):
        bound = "at least 0" if zero else "above 0"
        raise ValueError(f"{name} must be {bound}, got {value!r}.")


def _tuples(value: Any) -> Any:
    """JSON lists back to the tuples the dataclasses hold (NestedKeys, key lists)."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value
