"""Offline training: the world model from logged MCAP episodes, with no environment steps."""

from __future__ import annotations

from pathlib import Path

import torch
from torchrl.data import SliceSampler

from gradcem_torchrl.logging import episodes_to_replay_buffer
from gradcem_torchrl.training import builders
from gradcem_torchrl.training.agent import build_agent, loop_settings
from gradcem_torchrl.training.checkpointing import TrainState
from gradcem_torchrl.training.config import TrainConfig
from gradcem_torchrl.training.layout import RunFolder
from gradcem_torchrl.training.loop import Trainer
from gradcem_torchrl.world_model import PlaNetLoss

__all__ = ["train_offline"]


def train_offline(
    config: TrainConfig,
    episodes: Path,
    run_dir: Path,
    *,
    updates: int,
    checkpoint_every: int = 0,
    resume: bool = False,
) -> Trainer:
    """``updates`` world-model updates on the episodes logged under ``episodes``.

    The same loss, optimiser and checkpoints as online training; the logs are converted
    once into a memory-mapped buffer under ``run_dir/buffer`` (reused by later calls).

    Args:
        config (TrainConfig): sizes, replay and optimisation settings (the env is only
            built to read its observation and action sizes).
        episodes (Path): an episode file or a folder of them (e.g. ``RUN/episodes``).
        run_dir (Path): where logs and checkpoints go.
        updates (int): the total number of updates (a resumed run does the rest).
        checkpoint_every (int): checkpoint every this many updates (0: only at the end).
        resume (bool): continue from the last checkpoint in ``run_dir``.
    """
    if updates < 1:
        raise ValueError(f"updates must be positive, got {updates}.")
    run_dir.mkdir(parents=True, exist_ok=True)
    RunFolder(run_dir).config_file.write_text(config.to_json())
    torch.manual_seed(config.seed)
    agent = build_agent(config)
    sampler = SliceSampler(
        slice_len=config.replay.sequence_length, traj_key=builders.TRAJ_KEY, strict_length=True
    )
    batch = config.replay.batch_sequences * config.replay.sequence_length
    buffer = episodes_to_replay_buffer(
        episodes, RunFolder(run_dir).buffers, sampler=sampler, batch_size=batch
    )
    optimizer = builders.build_optimizer(config.optim, agent.model)
    # No buffer in the checkpoints: the buffer is the logs, converted again at will.
    checkpointer = builders.build_checkpointer(
        config, run_dir, agent=agent.spec.to_dict(), include_buffer=False, step_by="updates"
    )
    state = checkpointer.load_latest(agent.model, optimizer, None) if resume else TrainState()
    trainer = Trainer(
        collector=[],
        buffer=buffer,
        model=agent.model,
        loss=PlaNetLoss(agent.model),
        optimizer=optimizer,
        loggers=builders.build_loggers(config.log, run_dir),
        settings=loop_settings(config),
        state=state,
        store_keys=[],
        checkpointer=checkpointer,
    )
    step = checkpoint_every if checkpoint_every > 0 else updates
    while trainer.state.updates < updates:
        trainer.update(min(step, updates - trainer.state.updates))
        checkpointer.save(trainer.state, agent.model, optimizer, None)
    return trainer
