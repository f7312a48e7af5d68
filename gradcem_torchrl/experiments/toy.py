"""Figure 3 of the paper: CEM vs Grad vs Grad+CEM on the point-mass toy environment.

Fig. 3a sweeps the dimension ``D`` with one obstacle; Fig. 3b sweeps the obstacle grid
size ``N`` (``N²`` hard-contact obstacles) at ``D = 2``. Each point is ``runs`` independent
planning runs, batched: the planners plan for all runs at once (batch ``[runs]``), which
is exactly ``runs`` separate runs with other random draws.

Two ways to act (``mode``): ``open_loop`` plans once from the start and executes the
whole plan (what the authors did); ``mpc`` replans at every step, warm started unless the
planner's ``warm_start`` is off (``--no-warm-start``, the ``authors`` and ``paper``
settings), and executes only the first action (receding horizon).

Given a folder, :func:`run_experiment` keeps each finished cell there
(``cells/<planner>_<x>.pt``, with the experiment's ``cells/config.json``), so that an
interrupted experiment, run again into the same folder with the same configuration, runs
only the cells it had not finished.
"""

from __future__ import annotations

import io
import json
import pickle
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase

from gradcem_torchrl.envs import PointMassEnv
from gradcem_torchrl.files import write_atomic
from gradcem_torchrl.planners import PlannerConfig, SequencePlanner, make_planner

__all__ = [
    "OPEN_LOOP_PLANNERS",
    "CellResult",
    "ToyConfig",
    "ToyFolderError",
    "check_cells",
    "execute",
    "make_env",
    "run_cell",
    "run_experiment",
    "sweep",
]

Experiment = Literal["dims", "obstacles"]
Mode = Literal["open_loop", "mpc"]

OPEN_LOOP_PLANNERS: tuple[str, ...] = ("cem", "grad", "gradcem")
"""The planners whose whole plan open loop can execute (ours; TorchRL's return one action)."""
Variant = Literal["paper", "reference"]


@dataclass(frozen=True)
class ToyConfig:
    """One Figure 3 experiment. Defaults are the paper's (T=10, G=20, K=4, J=1, H=50)."""

    experiment: Experiment = "dims"
    """``dims`` (Fig. 3a: single obstacle, sweep D) or ``obstacles`` (Fig. 3b: D=2, sweep N)."""
    variant: Variant = "reference"
    """``reference`` (the authors' released code) or ``paper`` (the paper's linear spring)."""
    mode: Mode = "open_loop"
    """``open_loop``: one plan per run, executed whole; ``mpc``: replan every step."""
    dims: tuple[int, ...] = tuple(range(2, 21))
    """D values of the ``dims`` experiment."""
    grid_sizes: tuple[int, ...] = tuple(range(5, 11))
    """N values of the ``obstacles`` experiment (N×N obstacles)."""
    runs: int = 50
    """Independent runs per point (the paper's seeds)."""
    planners: tuple[str, ...] = ("cem", "grad", "gradcem")
    """Planners compared, each with the budget ``planner``."""
    planner: PlannerConfig = field(
        default_factory=lambda: PlannerConfig(
            planning_horizon=50, num_candidates=20, top_k=4, optim_steps=10
        )
    )
    """Shared budget and gradient settings; its ``name`` is replaced per planner."""
    obstacle_seed: int = 0
    """Seed of the obstacle-grid jitter: in ``[0, 2**64)``; the ``authors`` layout seeds
    NumPy's generator with it, which takes ``[0, 2**32)``."""
    layout: str = "seeded"
    """Obstacle-grid jitter: ``seeded`` (per centre, torch generator) or ``authors`` (the
    released code's accumulating jitter from NumPy's RNG seeded with ``obstacle_seed``)."""
    seed: int = 0
    """Seed of the planners' sampling; each (point, planner) starts from it. In
    ``[0, 2**64)``, what :func:`torch.manual_seed` takes."""
    episode_horizon: int | None = None
    """Steps of an episode, the env's H (``dt = 2.5/H``, the reward on its last step);
    ``None``: the planner's ``planning_horizon`` (the paper's 50 for both). Only ``mpc``
    may plan over fewer steps than an episode has (open loop executes the one plan whole);
    the reward is paid on the last step only, so until that step is within the planning
    horizon every imagined return is 0 and the planners search without a signal."""

    def __post_init__(self) -> None:
        if self.experiment not in ("dims", "obstacles"):
            raise ValueError(f"Unknown experiment {self.experiment!r}: use 'dims' or 'obstacles'.")
        if self.mode not in ("open_loop", "mpc"):
            raise ValueError(f"Unknown mode {self.mode!r}: use 'open_loop' or 'mpc'.")
        if self.runs < 1:
            raise ValueError(f"runs must be positive, got {self.runs}.")
        if not self.x_values:
            raise ValueError(f"No {self.x_name} values to sweep.")
        if not self.planners:
            raise ValueError("No planners to compare.")
        for name, values in ((self.x_name, self.x_values), ("planners", self.planners)):
            repeated = sorted({str(v) for v in values if values.count(v) > 1})
            if repeated:  # each would be run and reported twice, in the table and the plot
                raise ValueError(f"{name} repeats {', '.join(repeated)}: give each value once.")
        numpy_seeded = self.experiment == "obstacles" and self.layout == "authors"
        for name, bits in (("seed", 64), ("obstacle_seed", 32 if numpy_seeded else 64)):
            value = getattr(self, name)
            if not 0 <= value < 2**bits:  # a traceback in the first cell, after the folder
                raise ValueError(f"{name} must be in [0, 2**{bits}), got {value}.")
        if self.episode_horizon is not None and self.episode_horizon < 1:
            raise ValueError(f"episode_horizon must be positive, got {self.episode_horizon}.")
        planned = self.planner.planning_horizon
        if self.mode == "open_loop" and self.horizon != planned:
            raise ValueError(
                f"open_loop executes its one plan whole: episode_horizon ({self.horizon}) must "
                f"be the planning_horizon ({planned}); replanning over fewer steps is mode mpc."
            )

    @property
    def horizon(self) -> int:
        """The env's episode length H: :attr:`episode_horizon`, or the planner's horizon."""
        return (
            self.planner.planning_horizon if self.episode_horizon is None else self.episode_horizon
        )

    @property
    def x_name(self) -> str:
        return "dims" if self.experiment == "dims" else "grid_size"

    @property
    def x_values(self) -> tuple[int, ...]:
        return self.dims if self.experiment == "dims" else self.grid_sizes


@dataclass(frozen=True)
class CellResult:
    """The runs of one planner at one point of the sweep."""

    planner: str
    x: int
    returns: list[float]
    wall_time_s: float
    positions: torch.Tensor = field(repr=False)
    """Executed trajectories ``[runs, H + 1, D]``."""
    actions: torch.Tensor = field(repr=False)
    """Executed actions ``[runs, H, D]``."""

    def summary(self) -> dict[str, float | int | list[float] | None]:
        """Mean, the runs' spread (``std``, over the runs as a population) and the mean's
        standard error (``sem``, from the sample standard deviation; ``None``, JSON's
        ``null``, for one run: NaN is no JSON)."""
        returns = torch.tensor(self.returns, dtype=torch.float64)
        runs = len(self.returns)
        sem = float(returns.std(correction=1)) / runs**0.5 if runs > 1 else None
        return {
            "x": self.x,
            "mean": float(returns.mean()),
            "std": float(returns.std(correction=0)),
            "sem": sem,
            "wall_time_s": self.wall_time_s,
            "returns": self.returns,
        }


def make_env(config: ToyConfig, x: int) -> PointMassEnv:
    """The environment at point ``x`` of the sweep (D, or the grid size N)."""
    horizon = config.horizon
    if config.experiment == "dims":
        return PointMassEnv.single_obstacle(dims=x, variant=config.variant, horizon=horizon)
    return PointMassEnv.obstacle_grid(
        x,
        variant=config.variant,
        seed=config.obstacle_seed,
        layout=config.layout,
        horizon=horizon,
    )


def execute(planner: torch.nn.Module, env: PointMassEnv, mode: Mode, runs: int) -> TensorDictBase:
    """Runs ``runs`` episodes in the real environment; returns the rollout ``[runs, H]``."""
    start = env.reset(TensorDict(batch_size=[runs]))
    planner.reset()
    with torch.no_grad():
        if mode == "mpc":
            return env.rollout(env.horizon, planner, auto_reset=False, tensordict=start)
        planner(start.clone())
        plan = planner.last_plan["action_sequence"]  # [runs, H, D]
        steps = list(plan.unbind(-2))
        return env.rollout(env.horizon, actions=steps, auto_reset=False, tensordict=start)


def run_cell(config: ToyConfig, name: str, x: int) -> CellResult:
    """All runs of planner ``name`` at point ``x``."""
    env = make_env(config, x)
    # One call per run in open loop: a warm start would carry nothing. In mpc, the planner's.
    warm_start = config.mode == "mpc" and config.planner.warm_start
    planner = make_planner(replace(config.planner, name=name, warm_start=warm_start), env)
    torch.manual_seed(config.seed)
    begin = time.perf_counter()
    rollout = execute(planner, env, config.mode, config.runs)
    wall = time.perf_counter() - begin
    returns = rollout["next", "reward"].sum((-2, -1))  # [runs]
    positions = torch.cat([rollout["position"][:, :1], rollout["next", "position"]], dim=1)
    return CellResult(name, x, returns.tolist(), wall, positions, rollout["action"])


def sweep(config: ToyConfig) -> Iterator[tuple[str, int]]:
    """The (planner, x) cells of an experiment, in run order."""
    for x in config.x_values:
        for name in config.planners:
            yield name, x


def check_cells(config: ToyConfig) -> None:
    """Builds every cell's environment and planner (cheap), so that a value either refuses
    (:class:`ValueError`) does so before any cell runs. Open loop executes the planner's
    whole plan, which only our planners keep (:attr:`SequencePlanner.last_plan`)."""
    for name, x in sweep(config):
        planner = make_planner(replace(config.planner, name=name), make_env(config, x))
        if config.mode == "open_loop" and not isinstance(planner, SequencePlanner):
            raise ValueError(
                f"Planner {name!r} ({type(planner).__name__}) returns one action, not the "
                "plan that open_loop executes whole: use mode 'mpc' for it, or one of "
                f"{', '.join(OPEN_LOOP_PLANNERS)}."
            )


class ToyFolderError(ValueError):
    """A folder holding the cells of another experiment (or unreadable ones)."""


def run_experiment(
    config: ToyConfig,
    on_cell: Callable[[CellResult], None] | None = None,
    folder: Path | None = None,
) -> list[CellResult]:
    """Runs every cell of the experiment (all checked first: :func:`check_cells`);
    ``on_cell`` sees each result as it arrives, those kept from an earlier run first.

    Args:
        config (ToyConfig): the experiment.
        on_cell (callable, optional): called with each cell's result.
        folder (Path, optional): keeps each finished cell in ``folder/cells`` and reuses the
            cells an earlier run of the same configuration (and versions of the code)
            finished there; the caller removes ``folder/cells`` once it has written the
            results (``pipelines.toy`` does), so that a finished experiment run again is run
            again.

    Raises:
        ToyFolderError: ``folder`` holds the cells of another configuration or version, or a
            cell that cannot be read (nothing in it is changed).
    """
    check_cells(config)
    cells = None if folder is None else _cell_folder(config, Path(folder))
    results = []
    for name, x in sweep(config):
        path = None if cells is None else cells / f"{name}_{x}.pt"
        if path is not None and path.is_file():
            result = _load_cell(path, name, x)
        else:
            result = run_cell(config, name, x)
            if path is not None:
                _save_cell(result, path)
        results.append(result)
        if on_cell is not None:
            on_cell(result)
    return results


def _cell_folder(config: ToyConfig, folder: Path) -> Path:
    """``folder/cells``, made for ``config`` or checked to hold its cells, computed by these
    versions of the code (:func:`_versions`)."""
    cells = folder / "cells"
    written = cells / "config.json"
    wanted = {"config": _as_json(config), "versions": _versions()}
    if not written.is_file():
        cells.mkdir(parents=True, exist_ok=True)
        write_atomic(written, json.dumps(wanted, indent=2))
        return cells
    try:
        found = json.loads(written.read_text())
        found_config = _as_json(_config_from_json(found["config"]))
        found_versions = found["versions"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as error:
        raise ToyFolderError(
            f"{written} cannot be read as a toy experiment's ({type(error).__name__}: {error}): "
            f"use another --out, or delete {cells} to start this one over."
        ) from None
    differing = _differing(found_config, wanted["config"])
    if differing:
        raise ToyFolderError(
            f"{folder} holds the cells of another experiment (differs in: "
            f"{', '.join(differing)}): use another --out, or the same settings to go on with it."
        )
    if found_versions != wanted["versions"]:
        raise ToyFolderError(
            f"The finished cells in {cells} were computed by {found_versions}, not this "
            f"{wanted['versions']}: delete {cells} to run them again with this version, or "
            "use another --out."
        )
    return cells


def _as_json(config: ToyConfig) -> dict:
    return json.loads(json.dumps(asdict(config)))


def _config_from_json(data: dict) -> ToyConfig:
    """A :class:`ToyConfig` from its JSON form (fields added since at their defaults)."""
    fields_ = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    planner = PlannerConfig(**fields_.pop("planner", {}))
    return ToyConfig(**fields_, planner=planner)


_TOY_FLAGS = {"grid_sizes": "--num-obstacles", "obstacle_seed": None}
"""Fields whose flag is not ``--<the field, dashed>`` (None: no flag)."""


def _differing(found: dict, wanted: dict) -> list[str]:
    """``field (--flag): found here, asked`` for each field (planner fields one by one)."""
    rows = []
    for key in sorted(set(found) | set(wanted)):
        if key == "planner":
            pairs = [(f"planner.{k}", k) for k in sorted(set(found[key]) | set(wanted[key]))]
            values = [(name, found[key].get(k), wanted[key].get(k)) for name, k in pairs]
            flags = {name: "--" + k.replace("_", "-") for name, k in pairs}
        else:
            values = [(key, found.get(key), wanted.get(key))]
            flags = {key: _TOY_FLAGS.get(key, "--" + key.replace("_", "-"))}
        for name, old, new in values:
            if old != new:
                flag = f" ({flags[name]})" if flags[name] else ""
                rows.append(f"{name}{flag}: {old} here, {new} asked")
    return rows


def _versions() -> dict[str, str]:
    """The code that computes a cell: this package, torch and TorchRL."""
    import torchrl

    from gradcem_torchrl import __version__

    return {
        "gradcem_torchrl": __version__,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
    }


def _save_cell(result: CellResult, path: Path) -> None:
    data = io.BytesIO()
    torch.save({f.name: getattr(result, f.name) for f in fields(CellResult)}, data)
    write_atomic(path, data.getvalue())


def _load_cell(path: Path, name: str, x: int) -> CellResult:
    """The finished cell of planner ``name`` at ``x`` kept in ``path``."""
    try:
        result = CellResult(**torch.load(path, weights_only=True))
    except (OSError, RuntimeError, EOFError, TypeError, pickle.UnpicklingError) as error:
        raise ToyFolderError(
            f"The finished cell {path} cannot be read ({error}): delete it to run it again."
        ) from None
    if (result.planner, result.x) != (name, x):
        raise ToyFolderError(
            f"The finished cell {path} holds {result.planner} at {result.x}, not {name} at {x}: "
            "delete it to run it again."
        )
    return result
