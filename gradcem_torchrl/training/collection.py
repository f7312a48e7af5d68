"""Collection through TorchRL's collectors: one process, several processes, or a Ray cluster.

A run's ``collect.collector`` picks :class:`~torchrl.collectors.Collector` (``single``),
:class:`~torchrl.collectors.MultiSyncCollector` (``multisync``),
:class:`~torchrl.collectors.MultiAsyncCollector` (``multiasync``) or
:class:`~torchrl.collectors.distributed.RayCollector` (``ray``). Every worker builds its own
environments from a :class:`WorkerEnvs` factory (a picklable recipe), records the steps it
makes to its own episode files (``episode-w{worker}_{index}.mcap``) and stamps every step
with its worker index (:data:`WORKER_KEY`), so that the learner counts each worker's
episodes (what a resume needs to rewind each worker's files) and the tests can check where
a sequence came from. The learner sends its weights to the workers after every round of
updates (:meth:`~torchrl.collectors.BaseCollector.update_policy_weights_`).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.collectors import (
    BaseCollector,
    Collector,
    MultiAsyncCollector,
    MultiSyncCollector,
)
from torchrl.data import Unbounded
from torchrl.envs import EnvBase, TensorDictPrimer, TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.weight_update import SharedMemWeightSyncScheme

from gradcem_torchrl.envs import EnvConfig
from gradcem_torchrl.logging import CollectorRecorder, RecorderConfig, RunInfo
from gradcem_torchrl.logging.transform import RecordSteps
from gradcem_torchrl.training.builders import batched_env, build_env, env_seed
from gradcem_torchrl.training.checkpointing import seed_generators
from gradcem_torchrl.training.config import CollectConfig, TrainConfig

__all__ = [
    "WORKER_KEY",
    "CollectionPlan",
    "WorkerEnvs",
    "WorkerStamp",
    "build_collector",
    "collection_seeds",
    "env_makers",
    "worker_prefix",
]

from gradcem_torchrl.training.trajectories import WORKER_KEY

WORKER_SEED_STRIDE = 1_000_003
"""Worker ``w``'s environments are seeded from ``seed + w * WORKER_SEED_STRIDE`` (a prime
well above any run's episode count, so that no two workers replay the same seeds)."""


def worker_prefix(worker: int) -> str:
    """The episode-file prefix of a worker: ``episode-w{worker}``."""
    return f"episode-w{worker}"


class WorkerStamp(Transform):
    """Writes the worker index into every reset and step (:data:`WORKER_KEY`).

    Args:
        worker (int): the index.

    Examples:
        >>> from gradcem_torchrl.envs import EnvConfig, make_env
        >>> env = TransformedEnv(make_env(EnvConfig("pendulum", max_episode_steps=3)),
        ...                      WorkerStamp(1))
        >>> env.rollout(3)["next", "worker"].flatten().tolist()
        [1, 1, 1]
    """

    def __init__(self, worker: int) -> None:
        super().__init__(in_keys=[], out_keys=[WORKER_KEY])
        self.worker = worker

    def _stamp(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = (*tensordict.batch_size, 1)
        value = torch.full(shape, self.worker, dtype=torch.int64, device=tensordict.device)
        tensordict.set(WORKER_KEY, value)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._stamp(next_tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._stamp(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        shape = (*observation_spec.shape, 1)
        observation_spec[WORKER_KEY] = Unbounded(
            shape, dtype=torch.int64, device=observation_spec.device
        )
        return observation_spec


@dataclass(frozen=True)
class WorkerEnvs:
    """The recipe of one worker's environments (picklable: it travels to the worker).

    Called in the worker, it builds ``envs`` environments of ``env`` (one, or a
    :class:`~torchrl.envs.SerialEnv` of them, planned for in one batched call), with the
    policy's ``primer``, the worker's :class:`WorkerStamp` and, when ``record`` is on, a
    :class:`~gradcem_torchrl.logging.RecordSteps` writing the worker's episode files (closed
    with the env, when the collector shuts down).

    Args:
        env (EnvConfig): the task.
        primer (TensorDictPrimer): the policy's carried entries (its belief).
        seed (int): the seed of the worker's first environment (the others follow).
        worker (int): the worker's index.
        envs (int): environments stepped together.
        record (RecorderConfig): the episode logs (``enabled=False``: none).
        run (RunInfo): the run's metadata for the episode files.
        start_index (int): the index of the worker's first episode file: the episodes the
            worker has made, ``envs`` at a time (each env starts at episode
            ``start_index // envs`` of its seed's sequence).
        render (bool): add camera frames to state observations (for the logs).
    """

    env: EnvConfig
    primer: TensorDictPrimer
    seed: int
    worker: int
    envs: int
    record: RecorderConfig
    run: RunInfo
    start_index: int = 0
    render: bool = False
    creator: int = field(default_factory=os.getpid)
    """The process that wrote the recipe: called in another one (a worker), it seeds that
    process's torch RNG (the random seed episodes, exploration noise and the planner's
    samples), which TorchRL seeds only in ``set_seed``, with the envs."""

    def __call__(self) -> TransformedEnv:
        if os.getpid() != self.creator:  # the learner's own stream is left alone
            seed_generators(env_seed(self.seed, self.start_index))
        first = self.start_index // self.envs
        env = TransformedEnv(batched_env(self.env, self.seed, self.render, self.envs, first))
        env.append_transform(self.primer.clone())
        env.append_transform(WorkerStamp(self.worker))
        if self.record.enabled:
            prefix = worker_prefix(self.worker)
            recorder = CollectorRecorder(
                self.record, self.run, prefix=prefix, start_index=self.start_index
            )
            env.append_transform(RecordSteps(recorder, owns_recorder=True))
        return env


def collection_seeds(config: TrainConfig) -> list[int]:
    """The seeds of every env a run of ``config`` collects from (its episodes start from
    these seeds' states): ``env_seed(seed + w * WORKER_SEED_STRIDE, i)`` for worker ``w``
    (one, the learner's, with ``single``) and its env ``i``, as :func:`env_makers` seeds them.

    Examples:
        >>> from gradcem_torchrl.training import PRESETS
        >>> collection_seeds(PRESETS["debug"])
        [0]
    """
    collect = config.collect
    workers = 1 if collect.collector == "single" else collect.workers
    return [
        env_seed(config.seed + worker * WORKER_SEED_STRIDE, index)
        for worker in range(workers)
        for index in range(collect.envs_per_worker)
    ]


def env_makers(
    config: TrainConfig,
    policy,
    *,
    seed: int,
    run: RunInfo,
    recorder: CollectorRecorder | None = None,
    start_indices: dict[str, int] | None = None,
    episodes: int = 0,
    render: bool = False,
) -> list[Callable[[], EnvBase]]:
    """What :func:`build_collector` collects from: for ``single``, one maker of the learner's
    env (``config.collect.envs_per_worker`` envs, recording through ``recorder``), going on
    after the ``episodes`` it has made; else one :class:`WorkerEnvs` recipe per worker,
    seeded ``seed + worker * WORKER_SEED_STRIDE``, each continuing its episodes and files
    at ``start_indices[str(worker)]`` (default 0)."""
    collect = config.collect
    if collect.collector == "single":
        env = build_env(
            config.env,
            policy,
            seed=seed,
            recorder=recorder,
            render=render,
            envs=collect.envs_per_worker,
            first_episode=episodes // collect.envs_per_worker,
        )
        return [lambda: env]
    primer = policy.make_tensordict_primer()
    starts = start_indices or {}
    return [
        WorkerEnvs(
            config.env,
            primer,
            seed=seed + worker * WORKER_SEED_STRIDE,
            worker=worker,
            envs=collect.envs_per_worker,
            record=config.record,
            run=run,
            start_index=starts.get(str(worker), 0),
            render=render,
        )
        for worker in range(collect.workers)
    ]


@dataclass(frozen=True)
class CollectionPlan:
    """What one collector must gather: ``episodes`` whole episodes per env row, the first
    ``random`` of them with random actions, in batches of ``config.episodes_per_iteration``.
    """

    episodes: int
    """Episodes left to collect."""
    random: int
    """Of which random (the seed episodes not yet collected)."""
    steps: int
    """Steps of one episode."""


def build_collector(
    config: TrainConfig,
    plan: CollectionPlan,
    policy: torch.nn.Module,
    envs: list[Callable[[], EnvBase]],
    *,
    device: torch.device | str,
) -> BaseCollector:
    """The collector of ``config.collect.collector`` over ``envs`` (one maker per worker;
    for ``single``, one maker of the learner's env).

    Each batch holds ``config.collect.episodes_per_iteration`` whole episodes (of every
    worker with ``multisync``, of one worker otherwise). The policy runs on ``device``, the
    envs on the CPU (the simulators), and batches are stored on the CPU (what the replay
    buffer and the episode logs read): the collectors move each step between the two.
    """
    collect = config.collect
    if plan.random % collect.episodes_per_iteration:
        random = -(-plan.random // collect.episodes_per_iteration) * collect.episodes_per_iteration
        warnings.warn(
            f"{plan.random} seed episodes to collect (of collect.seed_episodes="
            f"{collect.seed_episodes}) are not a whole number of batches of "
            f"{collect.episodes_per_iteration} (collect.episodes_per_iteration): the collector "
            f"acts at random for whole batches, so {random} episodes will be random. Make the "
            "seed episodes a multiple of the batch to plan sooner.",
            stacklevel=2,
        )
    common: dict[str, Any] = {
        "frames_per_batch": plan.steps * collect.episodes_per_iteration,
        "total_frames": plan.steps * plan.episodes,
        "init_random_frames": _init_random_frames(collect, plan),
        "env_device": "cpu",
        "policy_device": device,
        "storing_device": "cpu",
    }
    if collect.collector == "single":
        return Collector(envs[0], policy, **common)
    if collect.collector == "ray":
        from gradcem_torchrl.training.ray_collection import build_ray_collector

        return build_ray_collector(envs, policy, common)
    workers = {
        # The learner keeps its thread setting, each worker plans on one thread.
        "num_threads": torch.get_num_threads(),
        "num_sub_threads": 1,
        # Each worker plans with a private copy of the weights, replaced as a whole by
        # update_policy_weights_(): never a mix of two versions while the learner steps.
        "weight_sync_schemes": {"policy": SharedMemWeightSyncScheme(atomic=True)},
    }
    if collect.collector == "multisync":
        return MultiSyncCollector(envs, policy, cat_results="stack", **workers, **common)
    return MultiAsyncCollector(envs, policy, **workers, **common)


def _init_random_frames(collect: CollectConfig, plan: CollectionPlan) -> int:
    """TorchRL's ``init_random_frames`` for ``plan.random`` random episodes.

    A :class:`~torchrl.collectors.MultiAsyncCollector` starts every one of its W workers
    at random while it has collected fewer frames than that, then decides each worker's
    next batch as that worker's batch comes in: R random batches take ``(R - W + 1)``
    batches' frames, and fewer than W cannot be asked (every worker's first batch is
    random, with a warning). TorchRL's ``RayCollector`` gives each of its W actors
    ``init_random_frames // W``, and each acts at random for whole batches while short of
    it: every actor collects ``ceil(R / W)`` random batches, ``W * ceil(R / W)`` in all,
    with a warning when that is more than R."""
    frames = plan.steps * collect.episodes_per_iteration
    batches = -(-plan.random // collect.episodes_per_iteration)
    if collect.collector == "ray" and batches % collect.workers:
        each = -(-batches // collect.workers)
        warnings.warn(
            f"{batches} random batches asked of {collect.workers} Ray actors: each actor "
            f"collects the same number at random, so {each * collect.workers} will be "
            f"({(each * collect.workers - batches) * collect.episodes_per_iteration} more "
            f"random episodes than collect.seed_episodes). Give seed_episodes a multiple of "
            f"{collect.workers * collect.episodes_per_iteration}.",
            stacklevel=3,
        )
        return each * collect.workers * frames
    if collect.collector != "multiasync" or batches == 0:
        return plan.steps * plan.random
    if batches < collect.workers:
        warnings.warn(
            f"{batches} random batches asked of {collect.workers} asynchronous workers: each "
            f"worker's first batch is random, so {collect.workers} will be. Give "
            "collect.seed_episodes at least one batch per worker.",
            stacklevel=3,
        )
        return frames
    return (batches - collect.workers + 1) * frames
