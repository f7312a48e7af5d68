"""Learning curves of training runs from their CSV logs: one figure, one table.

    python -m pipelines.plot_runs runs/cpu --out runs/cpu/curves.png
    python -m pipelines.plot_runs runs/pixels-cpu-float32 runs/pixels-cpu-bfloat16 \\
        --labels float32 bfloat16 --title "pixels-cpu" --out docs/figures/pixels-cpu.png \\
        --csv docs/results/pixels-cpu

Plots the evaluation returns (and, faint, each collected episode's) and the world-model
loss against env steps, one colour per run, and prints the evaluation returns as a markdown
table. ``--csv DIR`` also writes each run's ``eval_return.csv`` and ``collect_return.csv``
to ``DIR/<label>/``.
"""

from __future__ import annotations

import argparse
import sys

from gradcem_torchrl.training.run_plots import (
    curves_table,
    plot_runs,
    read_run_curves,
    write_curve_csvs,
)
from pipelines.cli_types import add_figure_arguments, figure_labels, out_folder


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_figure_arguments(parser, "runs", "run folders of pipelines.train (labels: their names)")
    parser.add_argument("--csv", type=out_folder, help="also write each run's curves here")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    labels = figure_labels("plot_runs", args.labels, [run.name for run in args.runs], "runs")
    if args.csv is not None:  # each label names a folder under --csv
        bad = [label for label in labels if label in ("", ".", "..") or "/" in label]
        if bad:
            raise SystemExit(
                f"plot_runs: error: with --csv each label names a folder under {args.csv}: "
                f"{', '.join(map(repr, bad))} would not (give --labels without '/' or '..')"
            )
    try:
        runs = {label: read_run_curves(run) for label, run in zip(labels, args.runs, strict=True)}
    except (FileNotFoundError, ValueError, TypeError) as error:  # no run, or unreadable logs
        raise SystemExit(f"plot_runs: error: {error}") from None
    plot_runs(runs, args.out, title=args.title)
    if args.csv is not None:
        for label, curves in runs.items():
            write_curve_csvs(curves, args.csv / label)
    table = curves_table(runs)
    if any(curves.eval_return for curves in runs.values()):
        print(table)
    else:  # offline runs, or runs stopped before their first evaluation: the loss panel
        print(
            "no evaluations in these runs yet (an offline run makes none: evaluate its model "
            "with `python -m pipelines.evaluate RUN`)"
        )
    print(f"figure: {args.out}")
    return table


if __name__ == "__main__":
    main(sys.argv[1:])
