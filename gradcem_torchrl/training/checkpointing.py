"""Checkpoints that resume a run exactly, on top of :mod:`torchrl.checkpoint`."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import nn, optim
from torchrl.checkpoint import Checkpoint, CheckpointRotation, GlobalRNGState
from torchrl.data import ReplayBuffer

__all__ = ["CheckpointMismatchError", "RunCheckpointer", "TrainState"]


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

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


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
    """

    def __init__(
        self,
        directory: Path,
        config: dict[str, Any],
        *,
        keep_last: int = 2,
        include_buffer: bool = True,
    ) -> None:
        self.rotation = CheckpointRotation(directory, keep_last=keep_last)
        self.config = json.loads(json.dumps(config))  # as it reads back (tuples → lists)
        self.include_buffer = include_buffer

    def _checkpoint(
        self,
        model: nn.Module,
        optimizer: optim.Optimizer,
        buffer: ReplayBuffer | None,
        state: dict[str, Any],
        config: dict[str, Any],
    ) -> Checkpoint:
        components: dict[str, Any] = {
            "model": model,
            "optimizer": optimizer,
            "rng": GlobalRNGState(),
            "state": state,
            "config": config,
        }
        if buffer is not None and self.include_buffer:
            components["buffer"] = buffer
        return Checkpoint(**components)

    def save(
        self,
        state: TrainState,
        model: nn.Module,
        optimizer: optim.Optimizer,
        buffer: ReplayBuffer | None,
    ) -> Path:
        """Writes a checkpoint at ``state.frames`` and prunes old ones; returns its path."""
        checkpoint = self._checkpoint(model, optimizer, buffer, state.as_dict(), self.config)
        return self.rotation.save(checkpoint, step=state.frames)

    def latest(self) -> Path | None:
        return self.rotation.latest()

    def _latest_checked(self) -> Path:
        path = self.latest()
        if path is None:
            raise FileNotFoundError(f"No checkpoint to resume from in {self.rotation.directory}.")
        saved: dict[str, Any] = {}
        Checkpoint(config=saved).load(path, components=["config"])
        check_config(saved, self.config, path)
        return path

    def read_state(self) -> TrainState:
        """The counters of the newest checkpoint (its configuration checked), nothing loaded."""
        state: dict[str, Any] = {}
        Checkpoint(state=state).load(self._latest_checked(), components=["state"])
        return TrainState(**state)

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
        config: dict[str, Any] = {}
        self._checkpoint(model, optimizer, buffer, state, config).load(path)
        return TrainState(**state)


RESUME_SECTIONS = ("env", "model", "replay", "optim", "seed")
"""Configuration sections a resumed run must share with its checkpoint (the others, such
as the planner, the episode budget or logging, may change between sessions)."""


def check_config(saved: dict[str, Any], current: dict[str, Any], path: Path) -> None:
    """Raises :class:`CheckpointMismatchError` naming the sections that differ."""
    differing = [k for k in RESUME_SECTIONS if saved.get(k) != current.get(k)]
    if not differing:
        return
    raise CheckpointMismatchError(
        f"The checkpoint {path} was written by a run with another configuration "
        f"(differs in: {', '.join(differing)}). Resume with the same configuration, or "
        "start a new run directory."
    )
