"""Killing a training run right after one of its checkpoints, as SIGKILL would."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from gradcem_torchrl.training import RunCheckpointer


class Killed(Exception):
    """Stands in for SIGKILL right after a checkpoint is written."""


def run_until_killed_after_checkpoint(
    monkeypatch: pytest.MonkeyPatch, job: Callable[[], Any], *, episodes: int
) -> None:
    """Runs ``job`` (a training) and dies right after its checkpoint at ``episodes``."""
    save = RunCheckpointer.save

    def save_then_die(self, state, *args):
        path = save(self, state, *args)
        if state.episodes == episodes:
            raise Killed
        return path

    monkeypatch.setattr(RunCheckpointer, "save", save_then_die)
    with pytest.raises(Killed):
        job()
    monkeypatch.setattr(RunCheckpointer, "save", save)
