"""A whole training run: build the collaborators, hand them to the loop."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import json
import os
import shutil
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from uuid import uuid4

import torch
from torchrl.collectors import BaseCollector
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase
from tqdm import tqdm

from gradcem_torchrl.logging import CollectorRecorder, RecorderConfig, RunInfo
from gradcem_torchrl.training import builders
from gradcem_torchrl.training.agent import Agent, build_agent, loop_settings
from gradcem_torchrl.training.checkpointing import (
    RunCheckpointer,
    SavedRun,
    TrainState,
    seed_generators,
)
from gradcem_torchrl.training.collection import (
    CollectionPlan,
    build_collector,
    env_makers,
    worker_prefix,
)
from gradcem_torchrl.training.config import TrainConfig
from gradcem_torchrl.training.evaluation import evaluate
from gradcem_torchrl.training.layout import RunFolder, RunLock
from gradcem_torchrl.training.loop import Trainer
from gradcem_torchrl.training.rewind import rewind_run_episodes, rewind_scalars
from gradcem_torchrl.world_model import PlaNetLoss

__all__ = ["EVAL_SEED_OFFSET", "train"]

EVAL_SEED_OFFSET = 10_000
"""The evaluation env is seeded ``config.seed + EVAL_SEED_OFFSET`` (the collection env
``config.seed``); both go on through their seeds' episode sequences across resumes."""


def train(config: TrainConfig, run_dir: Path, *, resume: bool = False) -> Trainer:
    """Trains (or, with ``resume``, continues) the run in ``run_dir``; returns the loop.

    A run killed before its first checkpoint (its ``config.json`` written, no checkpoint)
    has nothing to continue: ``resume`` then starts it afresh, with the logs and episode
    files of the killed session moved aside (``*.after-checkpoint``) and its replay storage
    (a copy of those episodes) deleted. A fresh run moves aside the episode files a run that
    died at start-up left behind, so that its own are numbered from 0.

    Raises:
        FileExistsError: a fresh run (no ``resume``) in a folder that holds a run already
            (the two runs' checkpoints, logs and episodes would mix), or a folder that is a
            checkpoint.
        FileNotFoundError: ``resume`` in a folder that does not exist or holds no run.
        NotADirectoryError: ``run_dir`` is a file.
        ValueError: ``resume`` with a total of episodes the run has already collected (and
            no updates or evaluation owed by its last checkpoint), with episodes left that
            are not a whole number of collected batches, of an offline run, or of a run
            whose checkpoints hold no replay buffer.
        RunFolderBusyError: another session is training in ``run_dir``.
    """
    folder = RunFolder(run_dir)
    folder.refuse_unless_free(resume)  # before the lock: a refused folder gets no .lock
    builders.check_loggers_installed(config.log)
    with folder.lock() as lock:
        return _train(config, folder, resume, lock)


@dataclasses.dataclass
class _OpenedRun:
    """A run once its folder is locked and checked: the collaborators the loop trains with,
    the state it goes on from, and whether it resumes (a resume of a run killed before its
    first checkpoint starts afresh)."""

    agent: Agent
    buffer: ReplayBuffer
    optimizer: torch.optim.Optimizer
    checkpointer: RunCheckpointer
    state: TrainState
    resume: bool


def _train(config: TrainConfig, folder: RunFolder, resume: bool, lock: RunLock) -> Trainer:
    run = _open_run(config, folder, resume, lock)
    run_dir, agent, checkpointer, state = folder.root, run.agent, run.checkpointer, run.state
    record, info = builders.recorder_config(config, run_dir), _run_info(config, run_dir)
    _rewind(run_dir, record, state, config)
    starts = _recorder_starts(state, config)
    with contextlib.ExitStack() as stack:
        # Steps are recorded by the env as they are made (a crash keeps the flushed ones).
        episodes = stack.enter_context(CollectorRecorder(record, info, start_index=starts[0]))
        evaluations = stack.enter_context(
            CollectorRecorder(record, info, prefix="eval", start_index=starts[1])
        )
        eval_env = _eval_env(config, agent, evaluations, first_episode=starts[1])
        collector = _collector(
            dataclasses.replace(config, record=record), agent, state, episodes, info
        )
        if isinstance(collector, BaseCollector):
            stack.callback(collector.shutdown)
        sync_weights = _weight_sync(collector, config)
        if run.resume:  # last: it restores the global RNG too
            state = checkpointer.load_latest(agent.model, run.optimizer, run.buffer)
            if sync_weights is not None:  # the workers copied the weights before the load
                sync_weights()
        trainer = Trainer(
            collector=collector,
            buffer=run.buffer,
            model=agent.model,
            loss=PlaNetLoss(agent.model),
            optimizer=run.optimizer,
            loggers=builders.build_loggers(config.log, run_dir),
            settings=loop_settings(config),
            state=state,
            store_keys=builders.replay_keys(agent.model.config),
            checkpointer=checkpointer,
            evaluator=lambda: _evaluate(agent, eval_env, config),
            on_batch=_progress(config, state),
            collect_metrics=lambda batch: {
                "collect/planning_ms": agent.policy.batch_planning_ms(batch)
            },
            sync_weights=sync_weights,
        )
        trainer.run()
    folder.state_file.write_text(json.dumps(trainer.state.as_dict()))
    return trainer


def _open_run(config: TrainConfig, folder: RunFolder, resume: bool, lock: RunLock) -> _OpenedRun:
    """Checks the folder and the config, builds the agent, takes the lock, reads the saved
    state of a resume, and only then changes the folder (stale buffers, ``config.json``)."""
    run_dir = folder.root
    resume = _check_folder(folder, resume)
    if not resume:
        _check_env_seed(config)
    _check_recording_installed(config)
    seed_generators(config.seed)
    agent = build_agent(config)  # first: an env that cannot be built leaves no folder
    run_dir.mkdir(parents=True, exist_ok=True)
    lock.acquire()  # before anything in the folder changes
    buffers, session = folder.buffers, _session_dir(folder.buffers)
    buffer = builders.build_replay_buffer(config.replay, session, agent.model.device)
    optimizer = builders.build_optimizer(config.optim, agent.model)
    checkpointer = builders.build_checkpointer(config, run_dir, agent=agent.spec.to_dict())
    state = TrainState()
    if resume:
        saved = checkpointer.read_latest()
        _check_resumable(saved, config, run_dir)
        state = saved.state
    _check_budget(state, config, run_dir)
    _remove_stale_buffers(buffers, keep=session)  # once every refusal has had its say
    folder.config_file.write_text(config.to_json())
    return _OpenedRun(agent, buffer, optimizer, checkpointer, state, resume)


def _eval_env(
    config: TrainConfig, agent: Agent, recorder: CollectorRecorder, *, first_episode: int
) -> EnvBase:
    """The evaluation env (seed ``config.seed + EVAL_SEED_OFFSET``), its episodes recorded
    from ``first_episode`` on, with camera frames where a state-based run records them."""
    return builders.build_env(
        config.env,
        agent.policy,
        seed=config.seed + EVAL_SEED_OFFSET,
        recorder=recorder,
        render=config.record.enabled and config.record.render_frames,
        first_episode=first_episode,
    )


def _check_recording_installed(config: TrainConfig) -> None:
    """Refuses, before anything is made, a recording run without the MCAP library (the
    ``[logs]`` extra): it would fail at its first episode's file."""
    if config.record.enabled and importlib.util.find_spec("mcap") is None:
        raise ImportError(
            "Recording episodes to MCAP needs the mcap package: pip install "
            "'gradcem-torchrl[logs]', or train with record.enabled=False (--no-record)."
        )


def _session_dir(buffers: Path) -> Path:
    """This call's replay-buffer folder, unique per process and call: a resume in the same
    second must not meet the old files."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return buffers / f"session-{stamp}-{os.getpid()}-{uuid4().hex[:8]}"


def _check_folder(folder: RunFolder, resume: bool) -> bool:
    """Refuses a folder a run cannot go in; returns whether there is a checkpoint to resume."""
    folder.refuse_unless_free(resume)
    unverified = folder.checkpoints_without_checksums()
    if resume and not folder.has_complete_checkpoint() and len(unverified) > 1:
        # A kill while saving the first checkpoint leaves one: these predate checksums.
        raise ValueError(
            f"The {len(unverified)} checkpoints in {folder.checkpoints} have no checksums.json "
            "(written before checkpoints had them), so a resume cannot verify them; it "
            "refuses rather than start afresh over them. To resume from the newest, write "
            "its checksums (gradcem_torchrl.training.checksums.write_checksums(FOLDER)); to "
            "start afresh, move the run folder aside."
        )
    if resume and not folder.has_complete_checkpoint() and folder.config_file.exists():
        warnings.warn(
            f"{folder.root} has no complete checkpoint yet (its run was stopped before or "
            "while saving the first one): starting it afresh; the earlier session's logs and "
            "episodes are moved aside.",
            stacklevel=3,
        )
        return False
    return resume


def _check_env_seed(config: TrainConfig) -> None:
    """Refuses a new run's ``env.seed`` other than 0: it would be recorded, and never read."""
    if config.env.seed != 0:
        raise ValueError(
            f"env.seed is {config.env.seed}, but a run seeds its environments from its own "
            "seed (collection from seed, evaluation from seed + 10000): set seed instead and "
            "leave env.seed at 0."
        )


def _check_resumable(saved: SavedRun, config: TrainConfig, run_dir: Path) -> None:
    """The last checkpoint must be an online run's, with its replay buffer, and the session
    must lay out its envs as the run did (:data:`LAYOUT_FIELDS`)."""
    if saved.state.episodes == 0 and saved.state.updates > 0:  # offline checkpoints only
        raise ValueError(
            f"{run_dir} holds an offline training run (updates, no episodes): online "
            "training goes in a folder of its own."
        )
    if "buffer" not in saved.components:
        raise ValueError(
            f"The last checkpoint of {run_dir} holds no replay buffer (it was written with "
            "checkpoint.include_buffer False), so the run cannot go on with the episodes it "
            "trained on: continue the model offline from its episode logs (--offline "
            "RUN/episodes), or start anew."
        )
    asked, changed = config.to_dict(), []
    for section, name in LAYOUT_FIELDS:
        before, now = saved.config.get(section, {}).get(name), asked[section][name]
        if before is not None and before != now:
            changed.append(f"{section}.{name}={before!r} (now {now!r})")
    if changed:
        raise ValueError(
            f"The run in {run_dir} was collected with {', '.join(changed)}: its env seeds and "
            "episode files are numbered by these, so a resumed run keeps them (the other "
            "collection and evaluation settings may change)."
        )


LAYOUT_FIELDS = (
    ("collect", "collector"),
    ("collect", "workers"),
    ("collect", "envs_per_worker"),
    ("eval", "episodes"),
)
"""The settings a resumed run keeps: which env makes which episode, and its file's number."""


def _check_budget(state: TrainState, config: TrainConfig, run_dir: Path) -> None:
    """A resumed run must have episodes left to collect, or updates and an evaluation owed
    by its last checkpoint (a run killed right after its final checkpoint), and the
    episodes left must fill whole batches."""
    total = config.collect.total_episodes
    owed = state.pending_updates > 0 or state.pending_eval
    if state.episodes > total or (state.episodes == total and not owed):
        raise ValueError(
            f"The run in {run_dir} has collected {state.episodes} episodes already; ask for "
            f"more than that in total (collect.total_episodes / --episodes, got {total})."
        )
    # total is a multiple of a batch (TrainConfig checks), so the episodes left are if these are.
    per_batch = config.collect.episodes_per_iteration
    if state.episodes % per_batch:
        raise ValueError(
            f"The run in {run_dir} has collected {state.episodes} episodes, not a multiple of "
            f"the {per_batch} episodes a batch collects (collect.episodes_per_iteration / "
            "--episodes-per-iteration): the collector would round the episodes left up. "
            f"Resume with a batch size that divides {state.episodes}."
        )


def _collector(
    config: TrainConfig, agent: Agent, state: TrainState, recorder: CollectorRecorder, info: RunInfo
) -> BaseCollector | list:
    """The collector of the episodes left (``single``: recording through ``recorder``;
    workers: each continuing its own episode files), or nothing to collect (``[]``) when the
    run only owes the updates and evaluation of its last checkpoint."""
    left = config.collect.total_episodes - state.episodes
    if left == 0:
        return []
    envs = env_makers(
        config,
        agent.policy,
        seed=config.seed,
        run=info,
        recorder=recorder,
        start_indices=state.worker_episodes,
        episodes=state.episodes,
        render=config.record.enabled and config.record.render_frames,
    )
    plan = CollectionPlan(
        episodes=left,
        random=max(config.collect.seed_episodes - state.episodes, 0),
        steps=builders.episode_steps(config.env),
    )
    return build_collector(config, plan, agent.policy, envs, device=agent.model.device)


def _weight_sync(collector: BaseCollector | list, config: TrainConfig) -> Callable[[], None] | None:
    """The learner's weights to the workers after each round of updates (``single``: the
    collector plans with the learner's own policy object, nothing to send)."""
    if config.collect.collector == "single" or not isinstance(collector, BaseCollector):
        return None
    return collector.update_policy_weights_


def _recorder_starts(state: TrainState, config: TrainConfig) -> tuple[int, int]:
    """The first episode and evaluation file indices after the checkpoint ``state``."""
    return state.episodes, state.evaluations * config.eval.episodes


def _rewind(run_dir: Path, record: RecorderConfig, state: TrainState, config: TrainConfig) -> None:
    """Moves aside the files written after the checkpoint ``state`` (see ``rewind``): by a
    killed run, by workers this session may not have, or, for a fresh ``state``, by a run
    that stopped before its first checkpoint."""
    first_episode, first_eval = _recorder_starts(state, config)
    keep = {"episode": first_episode, "eval": first_eval}
    keep.update({worker_prefix(int(w)): n for w, n in state.worker_episodes.items()})
    rewind_run_episodes(Path(record.folder), keep)
    rewind_scalars(RunFolder(run_dir), state.log_sizes, tensorboard=config.log.tensorboard)


def _run_info(config: TrainConfig, run_dir: Path) -> RunInfo:
    return RunInfo(
        run_dir.name,
        env=config.env.backend,
        task=config.env.task,
        planner=config.planner.name,
        planner_settings=dataclasses.asdict(config.planner),
        seed=config.seed,
        config=config.to_dict(),
    )


def _remove_stale_buffers(folder: Path, keep: Path) -> None:
    """Earlier sessions' memory-mapped storage: superseded by the checkpoint a resume loads
    (which holds the buffer), or, on a fresh start, left by a session killed before its
    first checkpoint (a copy of the episodes it recorded, which are kept)."""
    for stale in folder.glob("session-*"):
        if stale != keep and stale.is_dir():
            shutil.rmtree(stale)


def _evaluate(agent: Agent, env, config: TrainConfig) -> dict[str, float]:
    """Deterministic episodes in ``env`` (which records them, step by step)."""
    steps = builders.episode_steps(config.env)
    metrics, _ = evaluate(agent.policy, env, episodes=config.eval.episodes, max_steps=steps)
    return metrics


def _progress(config: TrainConfig, state: TrainState):
    if not config.log.progress_bar:
        return None
    bar = tqdm(total=config.collect.total_episodes, initial=state.episodes, unit="episode")

    def on_batch(batch, state: TrainState) -> None:
        bar.n = state.episodes
        bar.set_postfix(frames=state.frames, updates=state.updates)
        bar.refresh()
        if state.episodes >= config.collect.total_episodes:
            bar.close()

    return on_batch
