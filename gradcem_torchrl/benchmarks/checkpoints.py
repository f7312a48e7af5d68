"""Checkpoint saves of a run's replay buffer: TorchRL's storage checkpointer (the whole
capacity) against :class:`~gradcem_torchrl.training.replay_storage.WrittenStepsCheckpointer`
(the steps written), in one process, on synthetic steps of a preset's shape."""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers.checkpointers import TensorStorageCheckpointer

from gradcem_torchrl.benchmarks.updates import synthetic_batch
from gradcem_torchrl.training import TrainConfig, TrainState, build_agent, builders
from gradcem_torchrl.training.trajectories import TRAJ_KEY

__all__ = ["CHECKPOINTERS", "measure_checkpoints", "synthetic_steps"]

CHECKPOINTERS = ("torchrl", "written")
"""``torchrl``: TorchRL's ``TensorStorageCheckpointer``; ``written``: the runs' own."""


def synthetic_steps(config: TrainConfig, steps: int) -> TensorDict:
    """``steps`` stored steps ``[steps]`` as a run of ``config`` stores them (action, next
    observation, reward, done, trajectory id; random frames or vectors), episodes of the
    env's length one after another."""
    model = build_agent(config).model
    batch = synthetic_batch(config, model, (steps,))
    episode = builders.episode_steps(config.env)
    batch.set(TRAJ_KEY, torch.arange(steps, device=batch.device) // episode)
    return batch


def measure_checkpoints(
    config: TrainConfig, fills: list[int], *, repeats: int, folder: Path | None = None
) -> list[dict[str, Any]]:
    """Per fill (steps written) and checkpointer, the best of ``repeats`` whole-run saves
    (:meth:`RunCheckpointer.save <gradcem_torchrl.training.RunCheckpointer.save>`: model,
    optimiser, RNG, buffer, the files synced and hashed) and one checkpoint's bytes. The
    two checkpointers save the same buffer, round by round, interleaved."""
    agent = build_agent(config)
    optimizer = builders.build_optimizer(config.optim, agent.model)
    rows = []
    with tempfile.TemporaryDirectory(dir=folder) as scratch:
        for fill in fills:
            steps = synthetic_steps(config, fill)
            runs = {
                name: _saver(config, Path(scratch) / name, steps, torchrl=name == "torchrl")
                for name in CHECKPOINTERS
            }
            seconds: dict[str, list[float]] = {name: [] for name in CHECKPOINTERS}
            for round_ in range(repeats):
                for name, (checkpointer, buffer) in runs.items():
                    state = TrainState(episodes=round_, frames=fill + round_)
                    begin = time.perf_counter()
                    checkpointer.save(state, agent.model, optimizer, buffer)
                    seconds[name].append(time.perf_counter() - begin)
            row: dict[str, Any] = {"steps": fill, "capacity": config.replay.capacity}
            for name, (checkpointer, _) in runs.items():
                row[f"{name}_s"] = min(seconds[name])
                row[f"{name}_mb"] = _bytes(checkpointer.latest()) / 1e6
            row["time_ratio"] = row["written_s"] / row["torchrl_s"]
            row["size_ratio"] = row["written_mb"] / row["torchrl_mb"]
            rows.append(row)
            for name in CHECKPOINTERS:
                shutil.rmtree(Path(scratch) / name)
    return rows


def _saver(config: TrainConfig, run_dir: Path, steps: TensorDict, *, torchrl: bool):
    """A run's checkpointer in ``run_dir`` and the run's buffer holding ``steps``, saved by
    TorchRL's storage checkpointer where ``torchrl``."""
    buffer = builders.build_replay_buffer(config.replay, run_dir / "buffer")
    if torchrl:
        buffer = TensorDictReplayBuffer(
            storage=buffer.storage,
            sampler=buffer.sampler,
            batch_size=buffer.batch_size,
            checkpointer=TensorStorageCheckpointer(),
        )
    buffer.extend(steps)
    return builders.build_checkpointer(config, run_dir, agent={}), buffer


def _bytes(folder: Path | None) -> int:
    if folder is None:
        return 0
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())
