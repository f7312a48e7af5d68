"""The learning-curve study: a grid of training runs (tasks × planners × seeds), compared.

    python -m pipelines.study --grid debug --out /tmp/study --runs /tmp/study-runs  # seconds
    python -m pipelines.study --grid paper-state                  # hours: rerun to continue
    python -m pipelines.study --grid paper-state --only-tasks cartpole-swingup pendulum
    python -m pipelines.study --grid paper-state --aggregate-only

Every cell trains the grid's preset on its task with its planner and seed (``--jobs``
one-thread processes at once), evaluates the final model with every planner of the grid,
and writes ``OUT/TASK/PLANNER/seed-N.csv`` (its learning curve, for git) and
``seed-N.cross.json`` (the cross-evaluation); run folders (checkpoints, buffers, logs) go
under ``RUNS/TASK/PLANNER/seed-N`` (git-ignored ``runs/``). A finished cell is skipped, an
interrupted one resumes from its checkpoints, a corrupt result file stops the study naming
it. Then ``OUT/table.md`` (printed too), ``OUT/summary.png`` and ``OUT/TASK.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from gradcem_torchrl.study.grid import GRIDS, Cell
from pipelines.cli_types import out_folder, positive_int


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", choices=sorted(GRIDS), required=True)
    parser.add_argument("--jobs", type=positive_int, default=2, help="cells at once (processes)")
    parser.add_argument("--only-tasks", nargs="+", metavar="TASK", help="run these tasks only")
    parser.add_argument(
        "--aggregate-only", action="store_true", help="train nothing: table and figures"
    )
    parser.add_argument(
        "--out", type=out_folder, help="results folder (default results/study/GRID)"
    )
    parser.add_argument("--runs", type=out_folder, help="run folders (default runs/study/GRID)")
    args = parser.parse_args(argv)
    grid = GRIDS[args.grid]
    unknown = [task for task in args.only_tasks or () if task not in grid.tasks]
    if unknown:
        parser.error(f"grid {grid.name!r} has no tasks {unknown}; its tasks: {grid.tasks}")
    args.out = args.out or Path("results/study") / grid.name
    args.runs = args.runs or Path("runs/study") / grid.name
    return args


def run(args: argparse.Namespace) -> None:
    """Finishes the chosen cells with a progress bar, printing a line per cell."""
    from gradcem_torchrl.study.curves import Curve
    from gradcem_torchrl.study.runner import result_line, run_cells

    grid = GRIDS[args.grid]
    cells = grid.cells(args.only_tasks)
    if args.jobs == 1:  # the cells train in this process
        import torch

        torch.set_num_threads(1)
    with tqdm(total=len(cells), unit="cell", desc=f"study {grid.name}") as bar:

        def on_result(cell: Cell, curve: Curve | None, how: str) -> None:
            line = result_line(cell, curve, how) if curve is not None else f"{cell.name}: {how}"
            bar.write(line)
            bar.update()

        run_cells(cells, args.out, args.runs, jobs=args.jobs, on_result=on_result)


def aggregate(args: argparse.Namespace) -> str:
    """Writes the table and the figures of every finished cell of the grid."""
    from gradcem_torchrl.study.aggregate import load_results, study_table
    from gradcem_torchrl.study.plots import plot_study

    results = load_results(GRIDS[args.grid], args.out, args.runs)
    if args.aggregate_only and not results.curves:  # a typo in --out, most likely
        raise SystemExit(
            f"study: error: {args.out} holds no finished cell of the grid {args.grid!r}: "
            "nothing to aggregate (run without --aggregate-only to train the cells)"
        )
    table = study_table(results)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(table)
    plot_study(results, args.out)
    return table


def _aggregate_finished(args: argparse.Namespace) -> None:
    """The table and figures of the cells that finished, when others failed (a result file
    that cannot be read is said, not raised: the failure of the cells comes first)."""
    from gradcem_torchrl.study.curves import ResultFileError

    try:
        aggregate(args)
    except ResultFileError as error:
        print(f"study: note: no table: {error}", file=sys.stderr)
    else:
        print(f"study: table and figures of the finished cells: {args.out}", file=sys.stderr)


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    from gradcem_torchrl.study.cells import CellError
    from gradcem_torchrl.study.curves import ResultFileError
    from gradcem_torchrl.study.runner import CellFailed

    try:
        if not args.aggregate_only:
            try:
                run(args)
            except CellFailed:
                _aggregate_finished(args)
                raise
        table = aggregate(args)
    except (ResultFileError, CellError, CellFailed) as error:
        raise SystemExit(f"study: error: {error}") from None
    except KeyboardInterrupt:  # the runner has stopped the running cells by now
        print(
            "study: interrupted: finished cells are kept, interrupted ones resume from their "
            "last checkpoint; run the same command to go on",
            file=sys.stderr,
        )
        raise SystemExit(130) from None
    print(table)
    print(f"results: {args.out}")
    return table


if __name__ == "__main__":
    main(sys.argv[1:])
