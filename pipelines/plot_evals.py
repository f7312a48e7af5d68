"""Evaluation returns side by side: one column of episodes per ``evaluate --json`` file
(or per files pooled).

    python -m pipelines.plot_evals runs/a/eval10.json runs/b/eval10.json \\
        --labels base "KL balance" --out docs/figures/eval.png
    python -m pipelines.plot_evals runs/a/eval5.json+runs/a/eval10.json ...   # pooled

Each column is one file, or several joined by ``+`` whose episodes are pooled (say, 5
episodes on the evaluation seed and 10 with ``--seed 1000``). Plots each column's returns
as dots with their mean ± standard error, and prints a markdown table of the same (the
standard error from the sample standard deviation).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

from pipelines.cli_types import add_figure_arguments, figure_labels


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_figure_arguments(
        parser,
        "files",
        "JSON files of pipelines.evaluate, FILE[+FILE...] pooled (labels: their folders' names)",
    )
    return parser.parse_args(argv)


def read_returns(path: Path) -> list[float]:
    """The episode returns of an ``evaluate --json`` file (``SystemExit`` naming a bad one)."""
    try:
        returns = json.loads(path.read_text())["returns"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as error:
        raise SystemExit(
            f"plot_evals: error: {path} is not a JSON file of pipelines.evaluate --json "
            f"({type(error).__name__}: {error})"
        ) from None
    if not isinstance(returns, list) or not returns:
        raise SystemExit(f"plot_evals: error: {path} holds no list of episode returns")
    if not all(isinstance(r, (int, float)) and math.isfinite(r) for r in returns):
        raise SystemExit(f"plot_evals: error: {path} holds no finite episode returns")
    return [float(r) for r in returns]


def pooled_returns(files: Path) -> list[float]:
    """The returns of ``FILE[+FILE...]``: each file's episodes in turn."""
    return [r for part in str(files).split("+") for r in read_returns(Path(part))]


def table(columns: dict[str, list[float]]) -> str:
    """``| label | episodes | return |`` with the mean ± standard error (``–``: one episode).

    Examples:
        >>> print(table({"a": [1.0, 3.0], "b": [2.0]}))
        | run | episodes | return (mean ± s.e.) |
        |---|---|---|
        | a | 2 | 2.0 ± 1.0 |
        | b | 1 | 2.0 ± – |
    """
    lines = ["| run | episodes | return (mean ± s.e.) |", "|---|---|---|"]
    for label, returns in columns.items():
        sem = _sem(returns)
        error = "–" if math.isnan(sem) else f"{sem:.1f}"
        lines.append(f"| {label} | {len(returns)} | {statistics.mean(returns):.1f} ± {error} |")
    return "\n".join(lines)


def _sem(values: list[float]) -> float:
    return statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else math.nan


def plot(columns: dict[str, list[float]], path: Path, *, title: str = "") -> Path:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(1.6 + 1.2 * len(columns), 4), layout="constrained")
    ax = figure.subplots()
    for index, returns in enumerate(columns.values()):
        spread = [index + 0.12 * ((k % 5) - 2) / 2 for k in range(len(returns))]
        ax.scatter(spread, returns, color=f"C{index}", alpha=0.5, s=14)
        sem = _sem(returns)
        ax.errorbar(
            index + 0.3,
            statistics.mean(returns),
            yerr=0 if math.isnan(sem) else sem,
            fmt="o",
            color=f"C{index}",
            capsize=4,
        )
    ax.set_xticks(range(len(columns)), list(columns), rotation=20, ha="right")
    ax.set_ylabel("episode return")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, axis="y")
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=130)
    return path


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    # each input's folder names it (a file in the current folder: its own name)
    firsts = [Path(str(files).split("+")[0]) for files in args.files]
    folders = [first.parent.name or first.stem for first in firsts]
    labels = figure_labels("plot_evals", args.labels, folders, "files")
    columns = {label: pooled_returns(arg) for label, arg in zip(labels, args.files, strict=True)}
    plot(columns, args.out, title=args.title)
    text = table(columns)
    print(text)
    print(f"figure: {args.out}")
    return text


if __name__ == "__main__":
    main(sys.argv[1:])
