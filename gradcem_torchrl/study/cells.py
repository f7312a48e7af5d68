"""A cell's bookkeeping: skip it when finished, resume it when interrupted, else train it.

A cell is finished when its curve file exists (it is written last, atomically, with a
completion marker). Its run folder (checkpoints, buffers, logs) lives under a separate,
git-ignored runs folder; an interrupted cell resumes from its checkpoints. A curve file
that cannot be read, or that records another configuration, is a
:class:`~gradcem_torchrl.study.curves.ResultFileError`: never recomputed or overwritten; so is
a cross-evaluation file of another model (checkpoint counters and digest), planners or
episode count. A cell whose run folder another session trains in is refused (the run's
lock), and so is one whose run folder was trained with other settings than the cell's.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from gradcem_torchrl.files import free_name
from gradcem_torchrl.study.clock import EvalClock, read_clock
from gradcem_torchrl.study.curves import (
    Curve,
    CurvePoint,
    ResultFileError,
    read_cross,
    read_curve,
    write_cross,
    write_curve,
)
from gradcem_torchrl.study.grid import RESULT_SECTIONS, TRAINING_KEY, Cell, training_sections
from gradcem_torchrl.training import builders
from gradcem_torchrl.training.checkpointing import RunCheckpointer, TrainState
from gradcem_torchrl.training.checksums import checkpoint_digest
from gradcem_torchrl.training.config import (
    TrainConfig,
    config_from_dict,
    section_as_json,
    section_from_dict,
)
from gradcem_torchrl.training.evaluation import evaluate
from gradcem_torchrl.training.inference import load_agent
from gradcem_torchrl.training.layout import RunFolder
from gradcem_torchrl.training.run import train

__all__ = [
    "CROSS_EVAL_SEED",
    "CellError",
    "CellPaths",
    "LegacyCurveWarning",
    "cell_status",
    "run_cell",
]

CROSS_EVAL_SEED = 12345
"""Seed of the cross-evaluation env: every model of a task meets the same start states."""


class CellError(RuntimeError):
    """A cell that cannot be finished from what its run folder holds (the message says why)."""


class LegacyCurveWarning(UserWarning):
    """A finished cell's curve file predates the whole configuration in its header, and no
    run folder says what it trained with: it is checked on the header's summary only."""


@dataclass(frozen=True)
class CellPaths:
    """Where a cell's files go.

    Args:
        cell: the cell.
        results: the grid's results folder (small files, for git).
        runs: the grid's runs folder (run folders: checkpoints, buffers, logs); ``None``
            where only results are read (then :attr:`run_dir` is refused).

    Examples:
        >>> from gradcem_torchrl.study.grid import GRIDS
        >>> paths = CellPaths(GRIDS["debug"].cells()[0], Path("out"), Path("runs"))
        >>> paths.curve.as_posix(), paths.run_dir.as_posix()
        ('out/cartpole-swingup/cem/seed-0.csv', 'runs/cartpole-swingup/cem/seed-0')
    """

    cell: Cell
    """The cell."""
    results: Path
    """The grid's results folder."""
    runs: Path | None = None
    """The grid's runs folder."""

    @property
    def curve(self) -> Path:
        """The learning-curve file (its existence marks the cell finished)."""
        return self.results / f"{self.cell.name}.csv"

    @property
    def cross(self) -> Path:
        """The cross-evaluation file, next to the curve."""
        return self.results / f"{self.cell.name}.cross.json"

    @property
    def run_dir(self) -> Path:
        """The training run's folder."""
        if self.runs is None:
            raise ValueError(f"No runs folder was given for the cell {self.cell.name}.")
        return self.runs / self.cell.name


def cell_header(cell: Cell) -> dict[str, Any]:
    """What a result file records of its cell."""
    return {"grid": cell.grid.name, "task": cell.task, "planner": cell.planner, "seed": cell.seed}


def cell_status(paths: CellPaths) -> str:
    """``finished``, ``interrupted`` (its run folder holds a run) or ``new``.

    Raises:
        ResultFileError: the curve file is corrupt, or of another cell or configuration.
    """
    if paths.curve.exists():
        finished_curve(paths)
        return "finished"
    return "interrupted" if RunFolder(paths.run_dir).holds_a_run() else "new"


def finished_curve(paths: CellPaths) -> Curve:
    """The curve file of a finished cell, checked against the cell and its configuration."""
    curve = read_curve(paths.curve)
    if curve.cell != cell_header(paths.cell):
        raise ResultFileError(paths.curve, f"it is the curve of another cell ({curve.cell})")
    expected = json.loads(json.dumps(paths.cell.summary()))
    recorded = curve.config
    if TRAINING_KEY not in recorded:  # written before the header held the whole configuration
        recorded = {**recorded, TRAINING_KEY: _legacy_training(paths, expected[TRAINING_KEY])}
    differ = _differing(recorded, expected)
    if differ:
        raise ResultFileError(
            paths.curve, f"it was computed with another configuration ({', '.join(differ)} differ)"
        )
    evaluations = paths.cell.grid.budget(paths.cell.task).evaluations
    if len(curve.points) != evaluations:
        raise ResultFileError(
            paths.curve, f"{len(curve.points)} evaluations, the budget makes {evaluations}"
        )
    return curve


def _differing(recorded: dict[str, Any], expected: dict[str, Any]) -> list[str]:
    """The header entries that differ, the training sections' fields by name
    (``training.optim.lr``)."""
    differ = []
    for key in sorted(expected.keys() | recorded.keys()):
        if recorded.get(key) == expected.get(key):
            continue
        if key != TRAINING_KEY or not isinstance(recorded.get(key), dict):
            differ.append(key)
            continue
        for section in sorted(expected[key].keys() | recorded[key].keys()):
            ours, theirs = recorded[key].get(section), expected[key].get(section)
            if ours == theirs:
                continue
            if isinstance(ours, dict) and isinstance(theirs, dict):
                fields = sorted(
                    f for f in ours.keys() | theirs.keys() if ours.get(f) != theirs.get(f)
                )
                differ += [f"{key}.{section}.{name}" for name in fields]
            else:
                differ.append(f"{key}.{section}")
    return differ


def _legacy_training(paths: CellPaths, expected: dict[str, Any]) -> dict[str, Any]:
    """The training sections of a curve file that does not record them: its run folder's
    ``config.json`` where a runs folder is given and the run folder is kept, else taken as
    ``expected`` with a :class:`LegacyCurveWarning` (only the header's summary fields were
    compared)."""
    saved = None if paths.runs is None else RunFolder(paths.run_dir).config_file
    if saved is not None and saved.is_file():
        try:
            config = config_from_dict(json.loads(saved.read_text()))
        except (json.JSONDecodeError, UnicodeDecodeError, ValueError, TypeError) as error:
            raise ResultFileError(
                paths.curve,
                f"its header records part of its configuration, and its run folder's {saved} "
                f"that would tell the rest is unreadable ({error})",
            ) from None
        return json.loads(json.dumps(training_sections(config)))
    warnings.warn(
        f"Curve files in {paths.results} were written before curve headers recorded the whole "
        "training configuration, and their run folders are gone: only their summaries "
        "(budget, model sizes, planner) are checked against the grid, not the other model, "
        "optimiser and replay settings.",
        LegacyCurveWarning,
        stacklevel=3,
    )
    return expected


def run_cell(paths: CellPaths) -> tuple[Curve, bool]:
    """Finishes the cell: trains (or resumes) it, cross-evaluates it, writes its curve.

    Returns:
        the curve and whether it was finished already (then nothing ran).
    """
    if cell_status(paths) == "finished":
        return finished_curve(paths), True
    config, run_dir = paths.cell.config(), paths.run_dir
    with RunFolder(run_dir).lock():  # a live session's folder is refused, never moved aside
        state = _checkpoint_state(config, run_dir)
    owed = state is not None and (state.pending_updates > 0 or state.pending_eval)
    if state is None or state.episodes < config.collect.total_episodes or owed:
        # A run killed after its last checkpoint resumes and makes the updates it owed.
        run_dir.mkdir(parents=True, exist_ok=True)
        with EvalClock(run_dir, kept_below=_kept_below(state)):
            train(config, run_dir, resume=state is not None)
    episodes = paths.cell.grid.cross_episodes
    if episodes:
        model = model_record(config, run_dir)
        if not paths.cross.exists():
            results = cross_evaluate(paths, episodes)
            write_cross(paths.cross, cell_header(paths.cell), results, model=model)
        else:  # corrupt or stale: an error here, not later
            _check_cross(paths, model, episodes)
    write_curve(build_curve(paths.cell, config, run_dir), paths.curve)
    return read_curve(paths.curve), False


def _kept_below(state: TrainState | None) -> int:
    """The env step below which a resume keeps the evaluation rows of its checkpoint
    ``state``: the checkpoint's frames, and those too when its evaluation there had run
    before it was saved (the last checkpoint of a finished run, trained on to a larger
    budget); 0 for a fresh run."""
    if state is None:
        return 0
    return state.frames + (0 if state.pending_eval else 1)


def model_record(config: TrainConfig, run_dir: Path) -> dict[str, int | str]:
    """What a cross-evaluation records of the model it evaluated: the counters of the run's
    newest checkpoint (a run trained further makes another model) and the checkpoint's
    digest (a run trained again, to the same counters, makes another one too)."""
    checkpointer = RunCheckpointer(RunFolder(run_dir).checkpoints, config.to_dict())
    state = checkpointer.read_state()
    return {
        "episodes": state.episodes,
        "frames": state.frames,
        "updates": state.updates,
        "checkpoint": checkpoint_digest(checkpointer.latest()),
    }


def _check_cross(paths: CellPaths, model: dict[str, int], episodes: int) -> None:
    """Refuses a cross-evaluation file of another model, planners or episode count than the
    cell's now (e.g. a run resumed to a larger budget after its curve file was deleted)."""
    results = read_cross(paths.cross, cell_header(paths.cell), model=model)
    planners = set(paths.cell.grid.planners)
    if set(results) != planners:
        problem = f"it holds the planners {sorted(results)}, the grid has {sorted(planners)}"
        raise ResultFileError(paths.cross, problem)
    counts = sorted({result.get("episodes") for result in results.values()}, key=str)
    if counts != [episodes]:
        problem = f"its planners ran {counts} episodes, the grid's cross_episodes is {episodes}"
        raise ResultFileError(paths.cross, problem)


def _checkpoint_state(config: TrainConfig, run_dir: Path) -> TrainState | None:
    """The counters of the run's newest checkpoint (``None``: nothing to resume)."""
    folder = RunFolder(run_dir)
    if not folder.holds_a_run():
        return None
    checkpointer = RunCheckpointer(folder.checkpoints, config.to_dict())
    if checkpointer.latest() is None:
        # Logs of a run killed before its first checkpoint: neither a fresh run (the folder
        # holds one) nor a resume (no checkpoint) can go on there. Moved aside, not deleted.
        aside = free_name(run_dir, ".no-checkpoint")
        run_dir.rename(aside)
        return None
    saved = checkpointer.read_latest()
    _check_trained_as(config, saved.config, run_dir)
    return saved.state


def _check_trained_as(config: TrainConfig, saved: dict[str, Any], run_dir: Path) -> None:
    """Refuses a run folder whose newest checkpoint was trained with other settings than the
    cell's (a resume checks only what the model and buffer need; the planner, collection
    and evaluation may change there, not in a cell whose curve records them). Only the
    budget, ``collect.total_episodes``, may differ: a run trains on to a larger one."""
    try:  # these sections only: what else the checkpoint holds is not this check's concern
        recorded = {
            name: section_as_json(section_from_dict(name, saved[name])) for name in RESULT_SECTIONS
        }
    except (ValueError, TypeError, KeyError) as error:
        raise CellError(
            f"{run_dir}: its checkpoint's configuration is unreadable ({error})."
        ) from None
    expected = section_as_json(training_sections(config))
    for sections in (recorded, expected):
        sections["collect"] = {**sections["collect"], "total_episodes": None}
    differ = _differing({TRAINING_KEY: recorded}, {TRAINING_KEY: expected})
    if differ:
        raise CellError(
            f"{run_dir} holds a run trained with other settings than the cell's "
            f"({', '.join(differ)} differ): its results would be recorded under settings "
            "they were not computed with. Move the run folder aside to train the cell afresh."
        )


def read_log(run_dir: Path, name: str) -> list[tuple[int, float]]:
    """``(env step, value)`` rows of the run's CSV log ``name`` (e.g. ``eval/return_mean``)."""
    return RunFolder(run_dir).scalars(name)


def _at(rows: list[tuple[int, float]], step: int) -> float:
    """The value of the last row at or before ``step`` (``nan``: none)."""
    values = [value for at, value in rows if at <= step]
    return values[-1] if values else math.nan


def build_curve(cell: Cell, config: TrainConfig, run_dir: Path) -> Curve:
    """The cell's curve from its run's CSV logs and evaluation clock.

    Raises:
        CellError: the logs hold fewer evaluations than the budget makes.
    """
    returns = read_log(run_dir, "eval/return_mean")
    expected = cell.grid.budget(cell.task).evaluations
    if len(returns) != expected:
        raise CellError(f"{run_dir}: {len(returns)} evaluations logged, expected {expected}.")
    planning = dict(read_log(run_dir, "eval/planning_ms"))
    episodes = read_log(run_dir, "collect/episodes")
    collected = read_log(run_dir, "collect/episode_return")
    clock = read_clock(run_dir)
    points = tuple(
        CurvePoint(
            env_steps=step,
            episodes=int(_at(episodes, step)),
            eval_return=value,
            train_return=_at(collected, step),
            wall_s=clock.get(step, math.nan),
            planning_ms=planning.get(step, math.nan),
        )
        for step, value in returns
    )
    # A row per collected batch (its episodes' mean): the random ones are the rows up to the
    # seed episodes' count, however many episodes a batch holds.
    seed_episodes = config.collect.seed_episodes
    seeds = [value for step, value in collected if _at(episodes, step) <= seed_episodes]
    random_return = sum(seeds) / len(seeds) if seeds else math.nan
    return Curve(cell_header(cell), json.loads(json.dumps(cell.summary())), random_return, points)


def cross_evaluate(paths: CellPaths, episodes: int) -> dict[str, dict[str, Any]]:
    """The final model of the cell planned by every planner of its grid, ``episodes``
    deterministic episodes each, from the same start states (:data:`CROSS_EVAL_SEED`)."""
    base = paths.cell.config().planner
    results: dict[str, dict[str, Any]] = {}
    for name in paths.cell.grid.planners:
        config, agent = load_agent(paths.run_dir, planner=dataclasses.replace(base, name=name))
        env = builders.build_env(config.env, agent.policy, seed=CROSS_EVAL_SEED)
        steps = builders.episode_steps(config.env)
        # The planners sample from the global generator: each from the same seed, so that a
        # result does not depend on the process it ran in or on the planners before it.
        torch.manual_seed(CROSS_EVAL_SEED)
        metrics, rollouts = evaluate(agent.policy, env, episodes=episodes, max_steps=steps)
        env.close()
        returns = [float(rollout["next", "reward"].sum()) for rollout in rollouts]
        results[name] = {
            "returns": returns,
            "return_mean": metrics["return_mean"],
            "return_std": metrics["return_std"],
            "planning_ms": metrics["planning_ms"],
            "episodes": episodes,
            "env_seed": CROSS_EVAL_SEED,
        }
    return results
