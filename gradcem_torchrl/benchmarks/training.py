"""Where a training run's time goes: env steps, planning, updates, recording, checkpoints and
evaluation, measured on a real run of a preset.

:class:`PhaseClock` times the run's own methods while :func:`~gradcem_torchrl.training.train`
runs (the policy's call, the loop's updates, the recorder's writes, the checkpointer's saves,
the evaluation); the rest of the loop's wall time is the environment (stepping, rendering)
and the collector, buffer and logging around it. What comes before the loop (the run folder,
the agent, the envs and the collector built) and after it is ``setup``, once a run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from gradcem_torchrl.logging import CollectorRecorder
from gradcem_torchrl.training import run as training_run
from gradcem_torchrl.training.checkpointing import RunCheckpointer
from gradcem_torchrl.training.config import TrainConfig
from gradcem_torchrl.training.loop import Trainer
from gradcem_torchrl.world_model import PlaNetPolicy

__all__ = ["PHASES", "PhaseClock", "bench_config", "measure_training"]

PHASES = ("setup", "env", "plan", "update", "record", "checkpoint", "evaluate")
"""The phases, in the table's order: ``setup`` is the wall time outside the loop
(:meth:`Trainer.run <gradcem_torchrl.training.loop.Trainer.run>`), ``env`` what the timed
phases leave of the loop's."""

_DERIVED = ("setup", "env")
"""The phases that are not timed calls, but what the others leave of the wall time."""

_ABSORBING = ("evaluate", "checkpoint")
"""Phases that keep the time of what they call (evaluation's planning is evaluation's)."""


class PhaseClock:
    """Wall time split into phases; a call is charged to the innermost phase it runs in,
    except inside an absorbing one (``evaluate``, ``checkpoint``), which keeps it all.

    Examples:
        >>> clock = PhaseClock()
        >>> with clock.phase("update"):
        ...     with clock.phase("plan"):
        ...         pass
        >>> sorted(name for name, calls in clock.calls.items() if calls)
        ['plan', 'update']
    """

    def __init__(self) -> None:
        timed = [name for name in PHASES if name not in _DERIVED]
        self.seconds = dict.fromkeys(timed, 0.0)
        self.calls = dict.fromkeys(timed, 0)
        self.active = True
        """Whether calls are charged (off: they are another phase's, such as setup's)."""
        self._stack: list[str] = []
        self._since = 0.0

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        if not self.active or any(outer in _ABSORBING for outer in self._stack):
            yield
            return
        self._switch()
        self._stack.append(name)
        self.calls[name] += 1
        try:
            yield
        finally:
            self._switch()
            self._stack.pop()

    def _switch(self) -> None:
        now = time.perf_counter()
        if self._stack:
            self.seconds[self._stack[-1]] += now - self._since
        self._since = now

    @contextlib.contextmanager
    def timing(self, targets: list[tuple[str, object, str]]) -> Iterator[None]:
        """Charges every call of ``owner.attribute`` to ``phase``, for each
        ``(phase, owner, attribute)``, while inside."""
        originals = [getattr(owner, name) for _, owner, name in targets]
        for (phase, owner, name), original in zip(targets, originals, strict=True):
            setattr(owner, name, self._timed(phase, original))
        try:
            yield
        finally:
            for (_, owner, name), original in zip(targets, originals, strict=True):
                setattr(owner, name, original)

    def _timed(self, phase: str, function: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            with self.phase(phase):
                return function(*args, **kwargs)

        return timed


def bench_config(preset: TrainConfig, *, episodes: int, seed_episodes: int) -> TrainConfig:
    """``preset`` shortened to ``episodes`` (``seed_episodes`` of them random), evaluated
    once at the end, checkpointed on its own schedule, without TensorBoard or progress bar."""
    collect = dataclasses.replace(
        preset.collect, total_episodes=episodes, seed_episodes=seed_episodes
    )
    evaluation = dataclasses.replace(preset.eval, every_episodes=episodes)
    log = dataclasses.replace(preset.log, tensorboard=False, progress_bar=False)
    return dataclasses.replace(preset, collect=collect, eval=evaluation, log=log)


def measure_training(config: TrainConfig, run_dir: Path) -> dict[str, Any]:
    """Trains ``config`` in ``run_dir`` and returns each phase's seconds and calls, the
    run's counters, and the wall time."""
    clock = PhaseClock()
    targets = [
        ("plan", PlaNetPolicy, "forward"),
        ("update", Trainer, "update"),
        ("record", CollectorRecorder, "record_step"),
        ("record", CollectorRecorder, "record"),
        ("checkpoint", RunCheckpointer, "save"),
        ("evaluate", training_run, "_evaluate"),
    ]
    loop: list[float] = []  # the loop's start and end
    original_run = Trainer.run

    def timed_run(self: Trainer):
        loop.append(time.perf_counter())
        clock.active = True
        try:
            return original_run(self)
        finally:
            clock.active = False
            loop.append(time.perf_counter())

    # Calls before the loop (TorchRL's collector calls the policy once as it is built)
    # are setup's, not the phase of the method they call.
    clock.active = False
    begin = time.perf_counter()
    with clock.timing(targets), _replaced(Trainer, "run", timed_run):
        trainer = training_run.train(config, run_dir)
    wall = time.perf_counter() - begin
    in_loop = loop[1] - loop[0]
    seconds = {
        "setup": wall - in_loop,
        "env": in_loop - sum(clock.seconds.values()),
        **clock.seconds,
    }
    state = trainer.state
    return {
        "wall_s": wall,
        "seconds": seconds,
        "calls": clock.calls,
        "episodes": state.episodes,
        "frames": state.frames,
        "updates": state.updates,
        "evaluations": state.evaluations,
    }


@contextlib.contextmanager
def _replaced(owner: object, name: str, value: object) -> Iterator[None]:
    original = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield
    finally:
        setattr(owner, name, original)
