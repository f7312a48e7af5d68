"""Offline training: the world model from logged MCAP episodes, with no environment steps."""

from __future__ import annotations

import dataclasses
import os
import shutil
import warnings
from pathlib import Path

from torchrl.data import ReplayBuffer, SliceSampler
from tqdm import tqdm

from gradcem_torchrl.envs import canonical_task
from gradcem_torchrl.logging import (
    LeftOutEntriesWarning,
    converted_episodes,
    episodes_to_replay_buffer,
    list_episode_files,
    summarize,
)
from gradcem_torchrl.training import builders
from gradcem_torchrl.training.agent import Agent, build_agent, loop_settings
from gradcem_torchrl.training.checkpointing import TrainState, seed_generators
from gradcem_torchrl.training.config import TrainConfig
from gradcem_torchrl.training.layout import RunFolder, RunLock
from gradcem_torchrl.training.loop import Trainer
from gradcem_torchrl.training.rewind import rewind_scalars
from gradcem_torchrl.world_model import PlaNetLoss

__all__ = ["train_offline"]

PROGRESS_EVERY = 10
"""Updates between two refreshes of the progress bar."""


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
        resume (bool): continue from the last checkpoint in ``run_dir`` (a run stopped
            before its first checkpoint starts afresh, with a warning).

    Raises:
        RunFolderBusyError: another session is training in ``run_dir``.
    """
    if updates < 1:
        raise ValueError(f"updates must be positive, got {updates}.")
    # Normalised ("a/../b" is "b"), so that a refusal takes away exactly the folders made.
    folder = RunFolder(Path(os.path.abspath(run_dir)))
    folder.refuse_unless_free(resume)  # before the lock: a refused folder gets no .lock
    builders.check_loggers_installed(config.log)
    with folder.lock() as lock:
        return _train_offline(config, episodes, folder, updates, checkpoint_every, resume, lock)


def _train_offline(
    config: TrainConfig,
    episodes: Path,
    folder: RunFolder,
    updates: int,
    checkpoint_every: int,
    resume: bool,
    lock: RunLock,
) -> Trainer:
    run_dir = folder.root
    folder.refuse_unless_free(resume)
    if resume and not folder.has_complete_checkpoint() and folder.config_file.exists():
        warnings.warn(
            f"{run_dir} has no complete checkpoint yet (its offline run was stopped before "
            "or while saving the first one): starting it afresh; the earlier session's logs "
            "are moved aside.",
            stacklevel=2,
        )
        resume = False
    if not list_episode_files(episodes):  # before the run folder is made
        raise FileNotFoundError(f"{episodes}: no episode files (.mcap) to train on")
    _check_logs_task(config, episodes)
    seed_generators(config.seed)
    agent = build_agent(config)
    # No buffer in the checkpoints: the buffer is the logs, converted again at will.
    checkpointer = builders.build_checkpointer(
        config, run_dir, agent=agent.spec.to_dict(), include_buffer=False, step_by="updates"
    )
    if resume:
        _check_resumable(checkpointer.read_state(), run_dir, updates)
    made = _new_paths(folder)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock.acquire()  # before anything in the folder changes
    if not folder.config_file.exists():  # a kill while converting (minutes) leaves a run
        folder.config_file.write_text(config.to_json())  # that --resume starts afresh
    buffer = _checked_logs(config, episodes, folder, agent, made)
    folder.config_file.write_text(config.to_json())  # a resume's, once it is not refused
    optimizer = builders.build_optimizer(config.optim, agent.model)
    state = checkpointer.load_latest(agent.model, optimizer, None) if resume else TrainState()
    # The rows a killed run logged after its checkpoint.
    rewind_scalars(folder, state.log_sizes, tensorboard=config.log.tensorboard)
    trainer = Trainer(
        collector=[],
        buffer=buffer,
        model=agent.model,
        loss=PlaNetLoss(agent.model),
        optimizer=optimizer,
        loggers=builders.build_loggers(config.log, run_dir),
        settings=dataclasses.replace(loop_settings(config), step_by="updates"),
        state=state,
        store_keys=[],
        checkpointer=checkpointer,
    )
    step = checkpoint_every if checkpoint_every > 0 else updates
    _update_to(trainer, updates, step, progress=config.log.progress_bar)
    return trainer


def _update_to(trainer: Trainer, updates: int, step: int, *, progress: bool) -> None:
    """Updates until ``trainer`` has made ``updates``, checkpointed every ``step`` and at the
    end, with a progress bar over the updates."""
    with tqdm(
        total=updates, initial=trainer.state.updates, unit="update", disable=not progress
    ) as bar:
        while trainer.state.updates < updates:
            due = min(trainer.state.updates + step, updates)  # the next checkpoint's
            while trainer.state.updates < due:
                trainer.update(min(PROGRESS_EVERY, due - trainer.state.updates))
                bar.n = trainer.state.updates
                bar.refresh()
            trainer.checkpointer.save(trainer.state, trainer.model, trainer.optimizer, None)


def _check_resumable(done: TrainState, run_dir: Path, updates: int) -> None:
    """Refuses to resume an online run's folder, or one that made ``updates`` already."""
    if done.frames > 0:
        raise ValueError(
            f"{run_dir} holds an online run (its checkpoints have collected frames): offline "
            "training goes in a folder of its own."
        )
    if done.updates >= updates:
        raise ValueError(
            f"{run_dir} has made {done.updates} updates already: --updates is the run's "
            f"total, so give more than {done.updates} to go on."
        )


def _new_paths(folder: RunFolder) -> list[Path]:
    """What a session is about to make, innermost first: the run folder and its missing
    parents, else the buffer folder and config file that do not exist yet."""
    missing = [p for p in (folder.root, *folder.root.parents) if not p.exists()]
    return missing or [p for p in (folder.buffers, folder.config_file) if not p.exists()]


def _remove_made(made: list[Path]) -> None:
    """Takes away what :func:`_new_paths` listed: files, and the first folder (the run
    folder, or its buffer folder) whole; a parent only while empty (another session may have
    started a run beside this one)."""
    for index, path in enumerate(made):
        if path.is_file():
            path.unlink()
        elif index == 0:
            shutil.rmtree(path, ignore_errors=True)
        else:
            try:
                path.rmdir()
            except OSError:  # not empty: another session's, or gone
                return


def _checked_logs(
    config: TrainConfig, episodes: Path, folder: RunFolder, agent: Agent, made: list[Path]
) -> ReplayBuffer:
    """The logs converted (:func:`_logged_buffer`), then checked: a refusal takes away what
    this session ``made`` (:func:`_new_paths`), and only that."""
    try:
        buffer = _logged_buffer(config, episodes, folder)
        _check_logs_fit(buffer, agent, config, episodes)
        _check_logs_long_enough(config, episodes, folder)
    except Exception:  # a refusal; a kill leaves the folder to --resume (afresh)
        _remove_made(made)
        raise
    return buffer


def _logged_buffer(config: TrainConfig, episodes: Path, folder: RunFolder) -> ReplayBuffer:
    """The episode logs as a trajectory buffer (converted once into ``folder.buffers``)."""
    sampler = SliceSampler(
        slice_len=config.replay.sequence_length, traj_key=builders.TRAJ_KEY, strict_length=True
    )
    batch = config.replay.batch_sequences * config.replay.sequence_length
    with warnings.catch_warnings():  # the planner diagnostics only some episodes hold:
        warnings.simplefilter("ignore", LeftOutEntriesWarning)  # training never reads them
        return episodes_to_replay_buffer(
            episodes,
            folder.buffers,
            sampler=sampler,
            batch_size=batch,
            progress=config.log.progress_bar,
        )


def _check_logs_task(config: TrainConfig, logs: Path) -> None:
    """Refuses logs recorded on another env or task than the run's (their ``episode_start``
    metadata; files that do not record one are left to :func:`_check_logs_fit`)."""

    wanted = (config.env.backend, config.env.task)
    recorded = {(s.env, s.task) for s in summarize(logs) if s.task}
    same = (wanted[0], canonical_task(wanted[1]))  # "pendulum" logs fit "Pendulum-v1"
    others = sorted(run for run in recorded if (run[0], canonical_task(run[1])) != same)
    if others:
        named = ", ".join(f"{task} ({env})" for env, task in others)
        raise ValueError(
            f"The episode logs in {logs} were recorded on {named}; this run trains "
            f"{wanted[1]} ({wanted[0]}): give that --task, or logs of {wanted[1]}."
        )


def _check_logs_long_enough(config: TrainConfig, logs: Path, folder: RunFolder) -> None:
    """Refuses logs without an episode as long as ``replay.sequence_length``: the sampler
    draws whole sequences inside episodes, and would fail at the first update."""
    longest = max((episode["steps"] for episode in converted_episodes(folder.buffers)), default=0)
    wanted = config.replay.sequence_length
    if longest < wanted:
        raise ValueError(
            f"The episode logs in {logs} are at most {longest} steps long, shorter than the "
            f"sequences an update samples (replay.sequence_length {wanted}): train on logs "
            f"of longer episodes, or with a config whose replay.sequence_length is at most "
            f"{longest}."
        )


def _check_logs_fit(buffer: ReplayBuffer, agent: Agent, config: TrainConfig, logs: Path) -> None:
    """Refuses logs whose entries the model cannot train on (another task or observation):
    each entry it reads must be there, with the shape of the configuration's env."""
    model = agent.spec.model
    size = config.env.resolved().image_size
    observation = (3, size, size) if model.observation == "pixels" else (model.observation_dim,)
    wanted = {
        "action": (model.action_dim,),
        ("next", model.observation_key): observation,
        ("next", "reward"): (1,),
        ("next", "done"): (1,),
    }
    step = buffer.storage[0]
    for key, shape in wanted.items():
        if key not in step.keys(True, True):
            raise KeyError(
                f"The episode logs in {logs} have no {key!r} entry, which the model trains "
                f"on ({config.env.task}, observation {model.observation!r})."
            )
        if tuple(step[key].shape) != shape:
            raise ValueError(
                f"The episode logs in {logs} hold {key!r} of shape {tuple(step[key].shape)}; "
                f"the model of {config.env.task} ({model.observation}) trains on {shape}."
            )
