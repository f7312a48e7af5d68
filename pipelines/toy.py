"""Figure 3 of Bharadhwaj et al. (L4DC 2020): CEM vs Grad vs Grad+CEM on the toy task.

One command per figure::

    python -m pipelines.toy --experiment dims --out runs/fig3a        # Fig. 3a
    python -m pipelines.toy --experiment obstacles --out runs/fig3b   # Fig. 3b

Writes ``results.json`` (per planner and x: mean, std, standard error and wall time of
the total reward, plus the configuration), ``reward.png`` (the figure) and
``trajectories.png`` (executed paths at the first x, as in Figs. 2 and 4). Finished cells
are kept in ``OUT/cells`` until then: the same command run again after an interruption goes
on from them (another configuration or version of the code into the same ``--out`` is
refused); a finished experiment run again runs again.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
from dataclasses import asdict, replace
from pathlib import Path

import torch
import torchrl
from tqdm import tqdm

from gradcem_torchrl import __version__
from gradcem_torchrl.envs.point_mass_config import LAYOUTS
from gradcem_torchrl.experiments.plots import plot_sweep, plot_trajectories
from gradcem_torchrl.experiments.toy import (
    OPEN_LOOP_PLANNERS,
    CellResult,
    ToyConfig,
    ToyFolderError,
    check_cells,
    make_env,
    run_experiment,
)
from gradcem_torchrl.planners import PlannerConfig
from gradcem_torchrl.planners.settings import add_planner_arguments, planner_from_args
from pipelines.cli_types import out_folder, point_mass_dims, positive_int

PAPER = ToyConfig()
PRESETS: dict[str, ToyConfig] = {
    "paper": PAPER,
    # A few minutes on 2 CPU cores: every other D and N, 20 runs per point.
    "demo": replace(PAPER, dims=(2, 5, 10, 15, 20), grid_sizes=(5, 7, 9), runs=20),
    # Seconds: for tests and for checking an installation.
    "debug": replace(
        PAPER,
        dims=(2, 3),
        grid_sizes=(2, 3),
        runs=3,
        planner=PlannerConfig(planning_horizon=10, num_candidates=6, top_k=2, optim_steps=2),
    ),
}


def parse_args(argv: list[str] | None = None) -> tuple[ToyConfig, Path]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    parser.add_argument("--experiment", choices=("dims", "obstacles"), default="dims")
    parser.add_argument("--variant", choices=("reference", "paper"), default="reference")
    parser.add_argument("--mode", choices=("open_loop", "mpc"), default="open_loop")
    parser.add_argument("--dims", type=point_mass_dims, nargs="+", help="D values (Fig. 3a)")
    parser.add_argument("--num-obstacles", type=int, nargs="+", help="grid sizes N (Fig. 3b)")
    parser.add_argument(
        "--runs",
        type=positive_int,
        help="independent runs per point (the paper's seeds), planned as one batch",
    )
    parser.add_argument(
        "--planners",
        nargs="+",
        choices=OPEN_LOOP_PLANNERS,
        help="our planners only: open-loop runs execute the planned sequence, which TorchRL's "
        "planners do not expose",
    )
    parser.add_argument("--layout", choices=LAYOUTS, help="obstacle-grid jitter (Fig. 3b)")
    parser.add_argument("--seed", type=int, help="seed of the planners' sampling (each point's)")
    parser.add_argument(
        "--episode-horizon",
        type=positive_int,
        help="steps of an episode (default: the planning horizon); --mode mpc may plan fewer",
    )
    parser.add_argument("--out", type=out_folder, required=True, help="output folder")
    add_planner_arguments(parser, name=False, leave_out=("mppi_temperature",))  # ours only
    args = parser.parse_args(argv)
    unused = {"obstacles": ["--dims"], "dims": ["--num-obstacles", "--layout"]}[args.experiment]
    other = "obstacles" if args.experiment == "dims" else "dims"
    given = [flag for flag in unused if getattr(args, flag[2:].replace("-", "_")) is not None]
    if given:  # it would be recorded in results.json, though the experiment never reads it
        parser.error(f"{', '.join(given)} applies to --experiment {other} only")
    preset = PRESETS[args.preset]
    overrides = {
        "dims": tuple(args.dims) if args.dims else None,
        "grid_sizes": tuple(args.num_obstacles) if args.num_obstacles else None,
        "runs": args.runs,
        "planners": tuple(args.planners) if args.planners else None,
        "seed": args.seed,
        "layout": args.layout,
        "episode_horizon": args.episode_horizon,
    }
    try:  # a value the configs, an env or a planner refuse: named before anything runs
        config = replace(
            preset,
            experiment=args.experiment,
            variant=args.variant,
            mode=args.mode,
            planner=planner_from_args(preset.planner, args),
            **{k: v for k, v in overrides.items() if v is not None},
        )
        check_cells(config)
    except ValueError as error:
        parser.error(str(error))
    return config, args.out


def plot_title(config: ToyConfig) -> str:
    """The figure's title: the experiment and the planners' settings."""
    planner = config.planner
    layout = f", {config.layout} layout" if config.experiment == "obstacles" else ""
    return (
        f"{config.experiment}, {config.variant} variant{layout}, {config.mode}, "
        f"{config.runs} runs\n{planner.optimizer} lr {planner.lr}, rank {planner.rank}, "
        f"act on {planner.act_on}, redrawn state {'fresh' if planner.reset_redrawn else 'kept'}"
    )


def report(config: ToyConfig, results: list[CellResult]) -> dict:
    """The JSON document of a finished experiment."""
    summaries: dict[str, list] = {name: [] for name in config.planners}
    for result in results:
        summaries[result.planner].append(result.summary())
    return {
        "config": asdict(config),
        "x_name": config.x_name,
        "results": summaries,
        "environment": {
            "gradcem_torchrl": __version__,
            "torch": torch.__version__,
            "torchrl": torchrl.__version__,
            "python": platform.python_version(),
            "torch_threads": torch.get_num_threads(),
        },
    }


def main(argv: list[str] | None = None) -> dict:
    config, out = parse_args(argv)
    _refuse_another_finished_experiment(config, out)
    out.mkdir(parents=True, exist_ok=True)
    kept = len(list((out / "cells").glob("*.pt")))  # an interrupted run's, if checked below
    cells = len(config.x_values) * len(config.planners)
    with tqdm(total=cells, desc=f"{config.experiment}/{config.mode}", unit="cell") as bar:

        def on_cell(result: CellResult) -> None:
            summary = result.summary()
            bar.set_postfix_str(f"{result.planner}@{result.x}: {summary['mean']:.3f}")
            bar.update()

        try:
            results = run_experiment(config, on_cell, folder=out)
        except ToyFolderError as error:
            raise SystemExit(f"toy: error: {error}") from None
    document = report(config, results)
    (out / "results.json").write_text(json.dumps(document, indent=2))
    title = plot_title(config)
    plot_sweep(document["results"], config.x_name, out / "reward.png", title=title)
    first = config.x_values[0]
    paths = {r.planner: r.positions for r in results if r.x == first}
    plot_trajectories(make_env(config, first), paths, out / "trajectories.png")
    for name, points in document["results"].items():
        line = "  ".join(f"{p['x']}:{p['mean']:.3f}±{p['std']:.3f}" for p in points)
        print(f"{name:>8}  {line}")
    if kept:
        print(
            f"{kept} of {cells} cells were finished by an earlier, interrupted run of this "
            "experiment (their wall times are that run's)"
        )
    print(f"wrote {out / 'results.json'}, {out / 'reward.png'}, {out / 'trajectories.png'}")
    shutil.rmtree(out / "cells")  # all in results.json now: a run again is a new run
    return document


def _refuse_another_finished_experiment(config: ToyConfig, out: Path) -> None:
    """A folder's finished experiment (``results.json``) of another configuration is kept:
    this run would replace it and its figures."""
    path = out / "results.json"
    if not path.exists():
        return
    try:
        saved = json.loads(path.read_text()).get("config", {})
    except (json.JSONDecodeError, AttributeError):
        raise SystemExit(f"toy: error: {path} is unreadable: give another --out") from None
    ours = json.loads(json.dumps(asdict(config)))
    differ = sorted(key for key in {*saved, *ours} if saved.get(key) != ours.get(key))
    if differ:
        raise SystemExit(
            f"toy: error: {out} holds a finished experiment of another configuration (differs "
            f"in {', '.join(differ)}): give another --out, or delete {path.name} to replace it."
        )


if __name__ == "__main__":
    main(sys.argv[1:])
