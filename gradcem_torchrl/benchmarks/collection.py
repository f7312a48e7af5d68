"""Collection throughput of TorchRL's collectors with the PlaNet policy, and the learner's
update time beside it: what scaling out buys, and where the learner becomes the bottleneck.

A case collects planned episodes (the run's planner, exploration on) with one collector
kind and worker count; the first batch (process or actor start-up, first plans) is timed
apart, and the throughput is taken over the batches after it.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

from gradcem_torchrl.benchmarks.updates import synthetic_batch, update_step
from gradcem_torchrl.logging import RunInfo
from gradcem_torchrl.training import build_agent
from gradcem_torchrl.training.agent import update_dtype
from gradcem_torchrl.training.builders import episode_steps
from gradcem_torchrl.training.collection import CollectionPlan, build_collector, env_makers
from gradcem_torchrl.training.config import TrainConfig

__all__ = ["CollectionCase", "case_config", "learner_bound_workers", "measure_case", "time_updates"]


@dataclass(frozen=True)
class CollectionCase:
    """One way of collecting: a collector kind, its workers, and the observation kind."""

    collector: str
    """``single``, ``multisync``, ``multiasync`` or ``ray``."""
    workers: int
    """Worker processes or actors (1 for ``single``)."""
    pixels: bool
    """64×64 pixel observations (rendered every step) instead of state vectors."""

    @property
    def name(self) -> str:
        kind = "pixels" if self.pixels else "state"
        return f"{kind} {self.collector} x{self.workers}"


def case_config(base: TrainConfig, case: CollectionCase) -> TrainConfig:
    """``base`` collected as ``case`` says, one episode per worker and batch (``multisync``:
    one batch holds every worker's), episode logs off."""
    per_batch = case.workers if case.collector == "multisync" else 1
    collect = dataclasses.replace(
        base.collect,
        collector=case.collector,
        workers=case.workers,
        envs_per_worker=1,
        episodes_per_iteration=per_batch,
    )
    env = dataclasses.replace(base.env, from_pixels=case.pixels)
    record = dataclasses.replace(base.record, enabled=False)
    return dataclasses.replace(base, env=env, collect=collect, record=record, device="cpu")


def measure_case(config: TrainConfig, episodes: int) -> dict[str, Any]:
    """Collects warm-up batches, then at least ``episodes`` planned episodes; returns the
    start-up seconds (to the end of the warm-up), env steps per second and seconds per
    episode after it.

    The warm-up is every worker's first batch: one batch with ``single`` and ``multisync``
    (which holds every worker's), one per worker with the asynchronous collectors (their
    first batches arrive together, so timing from the first alone would count the second
    as made in no time).
    """
    agent = build_agent(config)
    steps = episode_steps(config.env)
    collect = config.collect
    per_batch = collect.episodes_per_iteration
    warmup = 1 if collect.collector in ("single", "multisync") else collect.workers
    batches = warmup + -(-episodes // per_batch)
    plan = CollectionPlan(episodes=batches * per_batch, random=0, steps=steps)
    started = time.perf_counter()
    collector = build_collector(
        config,
        plan,
        agent.policy,
        env_makers(config, agent.policy, seed=config.seed, run=RunInfo("bench")),
        device="cpu",
    )
    try:
        stamps, frames = [], []
        for batch in collector:
            stamps.append(time.perf_counter())
            frames.append(batch.numel())
    finally:
        collector.shutdown()
    seconds = stamps[-1] - stamps[warmup - 1]
    measured = sum(frames[warmup:])
    return {
        "startup_s": stamps[warmup - 1] - started,
        "steps_per_s": measured / seconds,
        "s_per_episode": seconds / (measured / steps),
        "episodes": measured // steps,
    }


def time_updates(config: TrainConfig, updates: int) -> float:
    """Milliseconds per world-model update (loss, backward, Adam) of ``config``'s model and
    batch at its update precision, on synthetic sequences of the right shapes (the cost does
    not depend on the data)."""
    model = build_agent(config).model
    step = update_step(
        model, synthetic_batch(config, model), lr=config.optim.lr, dtype=update_dtype(config)
    )
    step()  # warm-up
    started = time.perf_counter()
    for _ in range(updates):
        step()
    return 1000.0 * (time.perf_counter() - started) / updates


def learner_bound_workers(
    s_per_episode: float, update_ms: float, updates_per_episode: int
) -> float:
    """Workers (each collecting one episode in ``s_per_episode``) at which one learner making
    ``updates_per_episode`` updates of ``update_ms`` per collected episode is saturated:
    beyond it, more workers only make data the learner cannot train on in time.

    Examples:
        >>> learner_bound_workers(10.0, update_ms=50.0, updates_per_episode=100)
        2.0
    """
    return s_per_episode / (updates_per_episode * update_ms / 1000.0)
