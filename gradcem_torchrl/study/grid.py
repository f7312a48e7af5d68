"""A study grid: tasks × planners × seeds, one training configuration per cell.

Every cell of a grid trains the same model with the same data budget and evaluation
protocol; only the task, the planner and the seed change.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from gradcem_torchrl.envs import check_task
from gradcem_torchrl.planners import PLANNER_NAMES
from gradcem_torchrl.training.config import CheckpointConfig, EvalConfig, TrainConfig
from gradcem_torchrl.training.presets import PRESETS
from gradcem_torchrl.world_model import WorldModelConfig

__all__ = ["GRIDS", "Cell", "StudyGrid", "TaskBudget"]


@dataclass(frozen=True)
class TaskBudget:
    """The data and evaluation budget of one task (the same for every planner and seed).

    Args:
        task: a task :func:`~gradcem_torchrl.envs.check_task` accepts.
        episodes: episodes collected in total, the preset's seed episodes included.
        eval_every: evaluate (and checkpoint) after every this many episodes; ``episodes``
            must be a multiple of it, so that the last evaluation is the final model's.
        eval_episodes: deterministic episodes per evaluation.
        updates_per_episode: world-model updates after each collected episode.
        max_episode_steps: episode length in env steps; ``None``: the preset's.

    Examples:
        >>> TaskBudget("pendulum", episodes=20, eval_every=10).evaluations
        2
    """

    task: str
    """The task's name."""
    episodes: int
    """Episodes collected in total (seed episodes included)."""
    eval_every: int
    """Evaluate and checkpoint after every this many episodes."""
    eval_episodes: int = 1
    """Deterministic episodes per evaluation (their mean is the curve's eval return)."""
    updates_per_episode: int | None = None
    """World-model updates after each collected episode; ``None``: the preset's."""
    max_episode_steps: int | None = None
    """Episode length in env steps after action repeat; ``None``: the preset's."""

    def __post_init__(self) -> None:
        check_task(self.task)
        if self.eval_every < 1 or self.eval_episodes < 1:
            raise ValueError(f"{self.task}: eval_every and eval_episodes must be at least 1.")
        for name in ("updates_per_episode", "max_episode_steps"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
                raise ValueError(f"{self.task}: {name} must be an integer or None, got {value!r}.")
            if value is not None and value < 1:
                raise ValueError(
                    f"{self.task}: {name} must be at least 1 (None: the preset's), got {value}."
                )
        if self.episodes < self.eval_every or self.episodes % self.eval_every:
            raise ValueError(
                f"{self.task}: episodes ({self.episodes}) must be a positive multiple of "
                f"eval_every ({self.eval_every}), so that the final model is evaluated."
            )

    @property
    def evaluations(self) -> int:
        """Evaluations of a finished cell (rows of its curve)."""
        return self.episodes // self.eval_every


@dataclass(frozen=True)
class StudyGrid:
    """Tasks × planners × seeds trained on one preset's model, budget and protocol.

    Args:
        name: the grid's name (its results go to ``results/study/NAME``).
        budgets: one :class:`TaskBudget` per task, in the order the tasks are run.
        planners: planner names (:class:`~gradcem_torchrl.planners.PlannerConfig` ``name``),
            each with the preset's planning budget (H, T, G, K and settings).
        seeds: training seeds.
        preset: the :data:`~gradcem_torchrl.training.PRESETS` entry every cell starts from.
        model: world-model sizes; ``None``: the preset's.
        cross_episodes: deterministic episodes of each finished model with every planner of
            the grid ("better data" against "better planning"; 0: none).
        record_episodes: MCAP logs of every episode (off: they cost time and disk).

    Examples:
        >>> grid = GRIDS["debug"]
        >>> [cell.name for cell in grid.cells()][:2]
        ['cartpole-swingup/cem/seed-0', 'cartpole-swingup/cem/seed-1']
        >>> grid.cells()[0].config().collect.total_episodes
        4
    """

    name: str
    """The grid's name."""
    budgets: tuple[TaskBudget, ...]
    """One budget per task, in running order."""
    planners: tuple[str, ...] = ("cem", "gradcem")
    """Planner names."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds."""
    preset: str = "cpu"
    """The preset every cell starts from."""
    model: WorldModelConfig | None = None
    """World-model sizes (``None``: the preset's)."""
    cross_episodes: int = 3
    """Episodes of each final model with every planner of the grid (0: none)."""
    record_episodes: bool = False
    """MCAP episode logs (off: time and disk)."""

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; presets: {', '.join(PRESETS)}")
        unknown = [name for name in self.planners if name not in PLANNER_NAMES]
        if unknown:
            raise ValueError(f"unknown planners {unknown}; planners: {', '.join(PLANNER_NAMES)}")
        for what, values in (("tasks", self.tasks), ("planners", self.planners)):
            if len(set(values)) != len(values) or not values:
                raise ValueError(f"grid {self.name!r}: {what} must be distinct and non-empty.")
        if len(set(self.seeds)) != len(self.seeds) or not self.seeds:
            raise ValueError(f"grid {self.name!r}: seeds must be distinct and non-empty.")

    @property
    def tasks(self) -> tuple[str, ...]:
        """The tasks, in running order."""
        return tuple(budget.task for budget in self.budgets)

    def budget(self, task: str) -> TaskBudget:
        """The budget of ``task``."""
        for budget in self.budgets:
            if budget.task == task:
                return budget
        raise KeyError(f"grid {self.name!r} has no task {task!r}; tasks: {', '.join(self.tasks)}")

    def cells(self, tasks: Sequence[str] | None = None) -> list[Cell]:
        """Every cell (of ``tasks`` only, when given), task by task, then planner, then seed."""
        chosen = self.tasks if tasks is None else tasks
        for task in chosen:
            self.budget(task)  # an unknown task is an error, not an empty list
        return [
            Cell(self, task, planner, seed)
            for task in self.tasks
            if task in chosen
            for planner in self.planners
            for seed in self.seeds
        ]

    def cell(self, name: str) -> Cell:
        """The cell named ``TASK/PLANNER/seed-N`` (:attr:`Cell.name`)."""
        for cell in self.cells():
            if cell.name == name:
                return cell
        raise KeyError(f"grid {self.name!r} has no cell {name!r}")


@dataclass(frozen=True)
class Cell:
    """One training run of a grid: a task, a planner and a seed.

    Args:
        grid: the grid it belongs to (its preset, budgets and model).
        task: the task.
        planner: the planner's name.
        seed: the training seed.
    """

    grid: StudyGrid
    """The grid."""
    task: str
    """The task."""
    planner: str
    """The planner's name."""
    seed: int
    """The training seed."""

    @property
    def name(self) -> str:
        """``TASK/PLANNER/seed-N``: also the cell's path below the results and runs folders."""
        return f"{self.task}/{self.planner}/seed-{self.seed}"

    def config(self) -> TrainConfig:
        """The preset with this cell's task (from state vectors), planner, seed and budget."""
        preset = PRESETS[self.grid.preset]
        budget = self.grid.budget(self.task)
        steps = _or_preset(budget.max_episode_steps, preset.env.max_episode_steps)
        env = dataclasses.replace(
            preset.env, task=self.task, from_pixels=False, max_episode_steps=steps
        )
        updates = _or_preset(budget.updates_per_episode, preset.optim.updates_per_iteration)
        return dataclasses.replace(
            preset,
            env=env,
            model=self.grid.model or preset.model,
            planner=dataclasses.replace(preset.planner, name=self.planner),
            collect=dataclasses.replace(preset.collect, total_episodes=budget.episodes),
            optim=dataclasses.replace(preset.optim, updates_per_iteration=updates),
            eval=EvalConfig(every_episodes=budget.eval_every, episodes=budget.eval_episodes),
            checkpoint=CheckpointConfig(every_episodes=budget.eval_every, keep_last=2),
            log=dataclasses.replace(preset.log, tensorboard=False, progress_bar=False),
            record=dataclasses.replace(preset.record, enabled=self.grid.record_episodes),
            seed=self.seed,
        )

    def summary(self) -> dict[str, Any]:
        """The configuration a curve file's header records (what makes two cells comparable)."""
        config = self.config()
        model = config.model
        return {
            "preset": self.grid.preset,
            "episodes": config.collect.total_episodes,
            "seed_episodes": config.collect.seed_episodes,
            "eval_every": config.eval.every_episodes,
            "eval_episodes": config.eval.episodes,
            "updates_per_episode": config.optim.updates_per_iteration,
            "episode_steps": config.env.resolved().max_episode_steps,
            "action_repeat": config.env.resolved().action_repeat,
            "model": [model.belief_size, model.state_size, model.hidden_size, model.embedding_size],
            "planner": dataclasses.asdict(config.planner),
            TRAINING_KEY: training_sections(config),
        }


RESULT_SECTIONS = ("env", "model", "planner", "collect", "replay", "optim", "eval", "seed")
"""The :class:`TrainConfig` sections a cell's results depend on (not its checkpoints, logs,
recording or device)."""
TRAINING_KEY = "training"
"""The curve header's entry of the whole training configuration (:data:`RESULT_SECTIONS`)."""


def training_sections(config: TrainConfig) -> dict[str, Any]:
    """The :data:`RESULT_SECTIONS` of ``config``, as :meth:`TrainConfig.to_dict` gives them."""
    data = config.to_dict()
    return {name: data[name] for name in RESULT_SECTIONS}


# The paper-state budgets were sized before any cell ran, for at most ~30 min a cell on one
# core: 4-8 thousand env steps a task (a small fraction of the paper's, Figs. 4-5). The first
# full run (2026-12-16, two one-thread cells at a time on the 2-core Intel machine, with
# other work beside them) took 3-15 min a CEM cell and 7-21 min a Grad+CEM cell; each
# cell's training time is the last `wall_s` of its curve file (its final save and
# cross-evaluation after that are not counted).
#   task              steps/episode  eval       episodes
#   cartpole-swingup  125            2 per 10   50
#   pendulum          100            2 per 10   60
#   reacher-easy      250            2 per 10   30
#   cartpole-balance  125            2 per 10   50
#   halfcheetah       250            2 per 10   30
#   walker-walk       500            2 per 5    15
_PAPER_STATE = (
    TaskBudget("cartpole-swingup", episodes=50, eval_every=10, eval_episodes=2),
    TaskBudget("pendulum", episodes=60, eval_every=10, eval_episodes=2),
    TaskBudget("reacher-easy", episodes=30, eval_every=10, eval_episodes=2),
    TaskBudget("cartpole-balance", episodes=50, eval_every=10, eval_episodes=2),
    TaskBudget("halfcheetah", episodes=30, eval_every=10, eval_episodes=2),
    TaskBudget("walker-walk", episodes=15, eval_every=5, eval_episodes=2),
)

GRIDS: dict[str, StudyGrid] = {
    # Seconds a cell: the pipeline end to end (the tests run it).
    "debug": StudyGrid(
        name="debug",
        budgets=(TaskBudget("cartpole-swingup", episodes=4, eval_every=2, eval_episodes=1),),
        seeds=(0, 1),
        preset="debug",
        cross_episodes=1,
    ),
    # The paper's six tasks (Section 4.4) from state vectors, in the order, on the
    # cpu preset's model and planner budget (H=12, T=2, G=200, K=20), 3 seeds.
    "paper-state": StudyGrid(
        name="paper-state", budgets=_PAPER_STATE, seeds=(0, 1, 2), preset="cpu"
    ),
}
"""The study grids by name (``python -m pipelines.study --grid NAME``)."""


def _or_preset(value: int | None, preset: int) -> int:
    """A budget's setting, or the preset's where the budget leaves it ``None``."""
    return preset if value is None else value
