"""Checkpoints that resume a run exactly, on top of :mod:`torchrl.checkpoint`."""

from __future__ import annotations

import dataclasses
import json
import random
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn, optim
from torchrl.checkpoint import Checkpoint, CheckpointRotation, GlobalRNGState
from torchrl.data import ReplayBuffer

from gradcem_torchrl.training.checksums import (
    CHECKSUMS,
    CheckpointCorruptError,
    checkpoint_digest,
    has_checksums,
    newest_complete,
    verify_checksums,
    write_checksums,
)
from gradcem_torchrl.training.config import section_as_json, section_from_dict
from gradcem_torchrl.training.rotation import (
    checkpoint_step,
    refuse_unreadable_newer,
    remove_leftovers,
    replace_checkpoint,
)

__all__ = [
    "CHECKSUMS",
    "CheckpointCorruptError",
    "CheckpointMismatchError",
    "PortableRNGState",
    "RunCheckpointer",
    "TrainState",
    "checkpoint_digest",
    "seed_generators",
    "verify_checksums",
    "write_checksums",
]

AGENT_COMPONENT = "agent"
"""The checkpoint component holding the agent's environment facts (``AgentSpec``)."""


class CheckpointMismatchError(ValueError):
    """A checkpoint was written by a run with another configuration."""


@dataclass
class TrainState:
    """The counters of a run; everything else lives in the model, optimiser and buffer."""

    episodes: int = 0
    """Episodes collected (seed episodes included)."""
    frames: int = 0
    """Environment steps collected."""
    updates: int = 0
    """Gradient updates done."""
    pending_updates: int = 0
    """Updates owed for the last collected batch (a checkpoint sits between the two)."""
    evaluations: int = 0
    """Evaluations done."""
    pending_eval: bool = False
    """An evaluation is due after the owed updates (a checkpoint sits before it)."""
    trajectories: int = 0
    """The next free trajectory id of the replay buffer (ids are unique over the run)."""
    worker_episodes: dict[str, int] = dataclasses.field(default_factory=dict)
    """Episodes stored from each collection worker (by index), whose episode files a
    resume keeps (the rest it moves aside)."""
    log_sizes: dict[str, int] = dataclasses.field(default_factory=dict)
    """Bytes of each scalar log file (relative to the run's log folder) when the checkpoint
    was written: a resume cuts what came after, which the resumed run writes again."""

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class PortableRNGState(GlobalRNGState):
    """TorchRL's process-global RNG state, loadable where the accelerator it was saved
    with is missing: a run trained on a GPU resumes on a CPU machine (whose CUDA generators
    it does not use), with a warning that those streams were not restored, and one trained
    on more GPUs than this machine has resumes with the states of the first ones."""

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        if "torch_cuda" in state_dict and not torch.cuda.is_available():
            warnings.warn(
                "The checkpoint holds CUDA random-generator state but this machine has no "
                "CUDA device: the CPU, NumPy and Python generators are restored, the CUDA "
                "ones are not (they are not used here).",
                stacklevel=2,
            )
            state_dict = {k: v for k, v in state_dict.items() if k != "torch_cuda"}
        elif len(state_dict.get("torch_cuda", ())) > torch.cuda.device_count():
            # Saved on a machine with more GPUs: one state per device there.
            count = torch.cuda.device_count()
            warnings.warn(
                f"The checkpoint holds the random-generator states of "
                f"{len(state_dict['torch_cuda'])} CUDA devices, this machine has {count}: the "
                f"first {count} are restored.",
                stacklevel=2,
            )
            state_dict = {**state_dict, "torch_cuda": list(state_dict["torch_cuda"])[:count]}
        super().load_state_dict(state_dict)


def seed_generators(seed: int) -> None:
    """Seeds the generators a checkpoint saves (:class:`PortableRNGState`): torch's (the CPU's
    and every CUDA device's), NumPy's global one (with ``seed`` modulo 2**32, what it takes)
    and Python's, so that two runs of one seed save the same states, as TorchRL's trainers
    seed them."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


class RunCheckpointer:
    """Saves and restores world model, optimiser, replay buffer, RNG, counters and config.

    Checkpoints are written atomically by :class:`~torchrl.checkpoint.Checkpoint` into a
    :class:`~torchrl.checkpoint.CheckpointRotation` that keeps the newest ``keep_last``.

    Args:
        directory (Path): the rotation folder (``RUN_DIR/checkpoints``).
        config (dict): the run's configuration, stored with every checkpoint and compared
            on load.

    Keyword Args:
        keep_last (int): checkpoints kept. Defaults to ``2``.
        include_buffer (bool): save the replay buffer. Defaults to ``True``.
        logs (Path, optional): the run's scalar log folder; the size of every ``.csv`` in it
            goes into the checkpoint's ``state.log_sizes``.
        agent (dict, optional): what the agent knows of its environment
            (:meth:`~gradcem_torchrl.training.agent.AgentSpec.to_dict`), written with every
            checkpoint as the component ``agent`` so that loading one builds no environment.
        step_by (str): the counter that numbers the checkpoints: ``"frames"`` (online
            training) or ``"updates"`` (offline training, which collects no frames).
            Defaults to ``"frames"``.
    """

    def __init__(
        self,
        directory: Path,
        config: dict[str, Any],
        *,
        keep_last: int = 2,
        include_buffer: bool = True,
        logs: Path | None = None,
        agent: dict[str, Any] | None = None,
        step_by: Literal["frames", "updates"] = "frames",
    ) -> None:
        if step_by not in ("frames", "updates"):
            raise ValueError(f"step_by must be 'frames' or 'updates', got {step_by!r}.")
        self.step_by = step_by
        self.rotation = CheckpointRotation(directory, keep_last=keep_last)
        # Saves through a rotation that keeps one more, pruned once the new checkpoint has
        # its checksums: a kill while hashing leaves the previous one to resume from.
        self._saving = CheckpointRotation(directory, keep_last=keep_last + 1)
        self.agent = agent
        self.logs = logs
        self.config = json.loads(json.dumps(config))  # as it reads back (tuples → lists)
        self.include_buffer = include_buffer
        # The checkpoint a resume reads and then loads, checked once (one warning about a
        # passed-over checkpoint, one pass over its checksums) while the folder is unchanged.
        self._checked: tuple[tuple[Path, ...], Path] | None = None

    def _checkpoint(
        self,
        model: nn.Module,
        optimizer: optim.Optimizer,
        buffer: ReplayBuffer | None,
        state: dict[str, Any],
        config: dict[str, Any] | None,
    ) -> Checkpoint:
        """The components of a checkpoint, under the names every checkpoint was written
        with; ``config=None`` leaves the configuration out (loading: it was checked).
        ``buffer`` is one of them when given (the caller applies ``include_buffer``)."""
        components: dict[str, Any] = {
            "model": model,
            "optimizer": optimizer,
            "rng": PortableRNGState(),
            "state": state,
        }
        if config is not None:
            components["config"] = config
        if buffer is not None:
            components["buffer"] = buffer
        return Checkpoint(**components)

    def save(
        self,
        state: TrainState,
        model: nn.Module,
        optimizer: optim.Optimizer,
        buffer: ReplayBuffer | None,
    ) -> Path:
        """Writes a checkpoint at ``state.frames`` (or ``updates``, see ``step_by``) with its
        checksums, then prunes old ones; returns its path.

        First, what a killed session left is removed
        (:func:`~gradcem_torchrl.training.rotation.remove_leftovers`): TorchRL's rotation
        prunes inside its save, so leftovers counted there could prune the only checkpoint
        with checksums."""
        self._checked = None
        remove_leftovers(self.rotation)
        counters = {**state.as_dict(), "log_sizes": log_sizes(self.logs)}
        kept = buffer if self.include_buffer else None
        checkpoint = self._checkpoint(model, optimizer, kept, counters, self.config)
        if self.agent is not None:
            checkpoint.register(AGENT_COMPONENT, self.agent)
        step = getattr(state, self.step_by)
        prefix = f"{self.rotation.prefix}-"
        same_step = [p for p in self.rotation.checkpoints() if checkpoint_step(p, prefix) == step]
        if same_step:  # the end-of-run save after a checkpoint batch's updates
            path = replace_checkpoint(same_step[-1], checkpoint)
        else:
            path = self._saving.save(checkpoint, step=step)
            write_checksums(path)
        self.rotation.prune()
        return path

    def latest(self) -> Path | None:
        return self.rotation.latest()

    def _latest_checked(self) -> Path:
        """The checkpoint to resume from: the newest with its checksums. A newer one without
        them was killed while being saved (its step is collected again), and is passed
        over with a warning; it is replaced when the run saves that step again."""
        found = self.rotation.checkpoints()
        if self._checked is not None and self._checked[0] == tuple(found):
            return self._checked[1]
        refuse_unreadable_newer(self.rotation, found[-1] if found else None, "resume")
        if not found:
            raise FileNotFoundError(f"No checkpoint to resume from in {self.rotation.directory}.")
        path = newest_complete(found, stacklevel=3)
        if not has_checksums(path) and len(found) == 1:
            raise CheckpointCorruptError(
                f"{path} has no {CHECKSUMS}: the run was stopped while saving its first "
                "checkpoint, so it has none to resume from (train's --resume starts such a "
                "run afresh in its folder)."
            )
        verify_checksums(path)
        saved: dict[str, Any] = {}
        Checkpoint(config=saved).load(path, components=["config"])
        check_config(saved, self.config, path)
        self._checked = (tuple(found), path)
        return path

    def read_state(self) -> TrainState:
        """The counters of the newest checkpoint (its configuration checked), nothing loaded."""
        return self.read_latest().state

    def read_latest(self) -> SavedRun:
        """The newest checkpoint's counters, configuration and component names (its
        configuration checked, its checksums verified once), nothing loaded."""
        path = self._latest_checked()
        state: dict[str, Any] = {}
        config: dict[str, Any] = {}
        Checkpoint(state=state, config=config).load(path, components=["state", "config"])
        components = frozenset(Checkpoint.manifest(path)["components"])
        return SavedRun(TrainState(**state), config, components)

    def load_latest(
        self, model: nn.Module, optimizer: optim.Optimizer, buffer: ReplayBuffer | None
    ) -> TrainState:
        """Restores the newest checkpoint into the given objects and returns its counters.

        The configuration is checked first, so a checkpoint of another run leaves the
        objects untouched. The global RNG is restored too: call this last, once everything
        that draws random numbers while being built exists.
        """
        path = self._latest_checked()
        state: dict[str, Any] = {}
        # The buffer a checkpoint holds is loaded whatever include_buffer says now (the
        # checkpoint section may change between sessions): it is the data the run trained on.
        if "buffer" not in Checkpoint.manifest(path)["components"]:
            buffer = None
        # Parameters and moments go to the model's device, wherever they were saved from (a
        # run may resume on another machine); the RNG states are set from CPU copies and
        # the buffer loads into its own storage, whatever the map.
        device = next(model.parameters()).device
        self._checkpoint(model, optimizer, buffer, state, None).load(path, map_location=device)
        _steps_on_the_host(optimizer)
        return TrainState(**state)


@dataclass(frozen=True)
class SavedRun:
    """What the newest checkpoint of a run says of it (:meth:`RunCheckpointer.read_latest`)."""

    state: TrainState
    """Its counters."""
    config: dict[str, Any]
    """The configuration it was written with, as saved."""
    components: frozenset[str]
    """What it holds (``"buffer"`` among them when it holds the replay buffer)."""


def _steps_on_the_host(optimizer: optim.Optimizer) -> None:
    """Puts an optimiser's ``step`` counters back on the CPU, where torch keeps them unless
    the optimiser is ``capturable`` or ``fused``: loaded with ``map_location`` they went to
    the model's device, and each update would then read every one back (a GPU sync per
    parameter)."""
    for group in optimizer.param_groups:
        if group.get("capturable") or group.get("fused"):
            continue
        for param in group["params"]:
            step = optimizer.state.get(param, {}).get("step")
            if isinstance(step, torch.Tensor) and step.device.type != "cpu":
                optimizer.state[param]["step"] = step.cpu()


def log_sizes(folder: Path | None) -> dict[str, int]:
    """Bytes of every ``.csv`` under ``folder`` (by relative path); empty without one."""
    if folder is None or not folder.is_dir():
        return {}
    return {str(p.relative_to(folder)): p.stat().st_size for p in sorted(folder.rglob("*.csv"))}


RESUME_SECTIONS = ("env", "model", "replay", "optim", "seed")
"""Configuration sections a resumed run must share with its checkpoint (the others, such
as the planner, the episode budget or logging, may change between sessions)."""


def check_config(saved: dict[str, Any], current: dict[str, Any], path: Path) -> None:
    """Raises :class:`CheckpointMismatchError` naming the sections, and the fields in them,
    that differ (:data:`RESUME_SECTIONS` only: the others may change between sessions).

    Each of the checkpoint's sections is read as :func:`config_from_dict` reads it, so a field
    added since it was written counts with its default (and a renamed one under its new name).
    """
    differing, changes = [], []
    for name in RESUME_SECTIONS:
        try:
            old = section_as_json(section_from_dict(name, saved[name])) if name in saved else None
        except (TypeError, ValueError) as error:
            raise CheckpointMismatchError(
                f"The checkpoint {path} holds a configuration this version cannot read "
                f"({error}): resume it with the version that wrote it, or start a new run "
                "directory."
            ) from None
        new = section_as_json(current.get(name))  # a to_dict() holds tuples where JSON has lists
        if old != new:
            differing.append(name)
            changes.extend(_changed_fields(name, old, new))
    if not differing:
        return
    raise CheckpointMismatchError(
        f"The checkpoint {path} was written by a run with another configuration "
        f"(differs in: {', '.join(differing)}). {_describe(changes)}Resume with the same "
        "configuration, or start a new run directory."
    )


def _changed_fields(name: str, old: Any, new: Any) -> list[tuple[str, Any, Any]]:
    """``(section.field, checkpoint's value, this run's value)`` of each differing field."""
    if not (isinstance(old, dict) and isinstance(new, dict)):
        return [(name, old, new)]
    keys = sorted(set(old) | set(new))
    return [(f"{name}.{k}", old.get(k), new.get(k)) for k in keys if old.get(k) != new.get(k)]


def _describe(changes: list[tuple[str, Any, Any]]) -> str:
    """``'The checkpoint has model.free_nats=3.0; this run model.free_nats=1.0. '``."""
    if not changes:
        return ""
    had = ", ".join(f"{key}={old!r}" for key, old, _ in changes)
    has = ", ".join(f"{key}={new!r}" for key, _, new in changes)
    return f"The checkpoint has {had}; this run {has}. "
