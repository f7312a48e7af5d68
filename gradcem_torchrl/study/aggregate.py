"""Aggregates a grid's curves: mean ± std over seeds, final return, AUC, t-tests, the table.

Only finished cells count; a cell not run is reported as not run, never estimated. Curves
of a task are compared at common env-step marks: the evaluation steps inside the range
every curve of the task covers (linear interpolation where a curve has no evaluation at a
mark; cells of one grid share their evaluation steps, so none is needed there).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gradcem_torchrl.study.cells import CellPaths, cell_header, finished_curve
from gradcem_torchrl.study.curves import Curve, read_cross
from gradcem_torchrl.study.grid import StudyGrid

__all__ = [
    "PAPER_CLAIMS",
    "Comparison",
    "PlannerSummary",
    "StudyResults",
    "compare",
    "load_results",
    "marks_of",
    "study_table",
    "summarize",
]

LABELS = {"cem": "CEM", "gradcem": "Grad+CEM", "grad": "Grad"}
PAPER_CLAIMS: dict[str, tuple[bool, float]] = {
    "pendulum": (True, 0.019),
    "halfcheetah": (True, 0.004),
    "cartpole-swingup": (False, 0.314),
    "walker-walk": (False, 0.103),
    "reacher-easy": (False, 0.121),
    "cartpole-balance": (False, 0.136),
}
"""Section 4.4, Grad+CEM against CEM: ``task -> (significantly better, pairwise t-test p)``;
``False``: equal or better, not significant (from pixels, 3 seeds, the paper's budgets)."""
ALPHA = 0.05


@dataclass(frozen=True)
class PlannerSummary:
    """One planner's finished cells on one task, at the task's marks.

    Args:
        seeds: the seeds of the finished cells.
        marks: env steps.
        returns: ``[seed][mark]`` eval returns.
        random_return: mean return of the random seed episodes over the cells.
    """

    seeds: tuple[int, ...]
    """Seeds of the finished cells."""
    marks: tuple[float, ...]
    """Env steps the returns are at."""
    returns: tuple[tuple[float, ...], ...]
    """Eval return per seed and mark."""
    random_return: float
    """Mean return of the random seed episodes (``nan``: none)."""

    @property
    def n(self) -> int:
        """Seeds."""
        return len(self.seeds)

    @property
    def mean(self) -> list[float]:
        """Mean over seeds at each mark."""
        return np.mean(self.returns, axis=0).tolist()

    @property
    def std(self) -> list[float]:
        """Sample standard deviation (``ddof=1``) over seeds at each mark (``nan``: one)."""
        if self.n < 2:
            return [math.nan] * len(self.marks)
        return np.std(self.returns, axis=0, ddof=1).tolist()

    @property
    def finals(self) -> dict[int, float]:
        """``seed -> return`` at the final mark."""
        return {seed: row[-1] for seed, row in zip(self.seeds, self.returns, strict=True)}

    @property
    def aucs(self) -> dict[int, float]:
        """``seed -> area under the curve / step range`` (trapezoid; one mark: its value)."""
        width = self.marks[-1] - self.marks[0]
        if width == 0:
            return self.finals
        steps = np.diff(self.marks)
        return {
            seed: float(np.sum(steps * (np.asarray(row[1:]) + np.asarray(row[:-1])) / 2)) / width
            for seed, row in zip(self.seeds, self.returns, strict=True)
        }


@dataclass(frozen=True)
class Comparison:
    """Grad+CEM against CEM on one task's final returns.

    Args:
        welch: Welch's t statistic and p-value (``nan``: fewer than 2 seeds a side).
        paired: the paired-by-seed t statistic, p-value and pairs.
        verdict: ``agree`` / ``disagree`` with the paper, ``not run`` or ``too few seeds``.
    """

    welch: tuple[float, float]
    """Welch's ``(t, p)`` (Grad+CEM minus CEM)."""
    paired: tuple[float, float, int]
    """Paired-by-seed ``(t, p, pairs)``."""
    verdict: str
    """Against :data:`PAPER_CLAIMS`."""


@dataclass(frozen=True)
class StudyResults:
    """A grid's finished cells: ``(task, planner) -> seed -> curve`` and cross-evaluations."""

    grid: StudyGrid
    """The grid."""
    curves: dict[tuple[str, str], dict[int, Curve]]
    """Finished curves."""
    cross: dict[tuple[str, str], dict[int, dict[str, dict[str, Any]]]]
    """``(task, trained with) -> seed -> planned with -> result``."""


def load_results(grid: StudyGrid, results: Path, runs: Path | None = None) -> StudyResults:
    """Reads every finished cell of ``grid`` under ``results``: a curve file that is corrupt,
    of another cell or configuration, or short of the budget's evaluations raises
    (:func:`~gradcem_torchrl.study.cells.finished_curve`). ``runs``, the grid's runs
    folder, tells the configuration of curve files that do not record all of it."""
    curves: dict[tuple[str, str], dict[int, Curve]] = {}
    cross: dict[tuple[str, str], dict[int, dict[str, dict[str, Any]]]] = {}
    for cell in grid.cells():
        paths = CellPaths(cell, results, runs)
        key = (cell.task, cell.planner)
        if paths.curve.exists():
            curves.setdefault(key, {})[cell.seed] = finished_curve(paths)
            if paths.cross.exists():
                header = cell_header(cell)
                cross.setdefault(key, {})[cell.seed] = read_cross(paths.cross, header)
    return StudyResults(grid, curves, cross)


def marks_of(curves: Sequence[Curve]) -> tuple[float, ...]:
    """The env steps of the curves' evaluations inside the range all of them cover."""
    low = max(curve.points[0].env_steps for curve in curves)
    high = min(curve.points[-1].env_steps for curve in curves)
    steps = {point.env_steps for curve in curves for point in curve.points}
    return tuple(float(step) for step in sorted(steps) if low <= step <= high)


def summarize(curves: Mapping[int, Curve], marks: Sequence[float]) -> PlannerSummary | None:
    """``seed -> curve`` at ``marks`` (``None``: no finished cell)."""
    if not curves:
        return None
    seeds = tuple(sorted(curves))
    returns = tuple(
        tuple(
            np.interp(marks, curves[s].column("env_steps"), curves[s].column("eval_return"))
            .astype(float)
            .tolist()
        )
        for s in seeds
    )
    randoms = [curves[s].random_return for s in seeds if not math.isnan(curves[s].random_return)]
    random_return = float(np.mean(randoms)) if randoms else math.nan
    return PlannerSummary(seeds, tuple(marks), returns, random_return)


def task_summaries(results: StudyResults, task: str) -> dict[str, PlannerSummary | None]:
    """``planner -> summary`` of one task, all planners at the task's common marks."""
    found = [c for p in results.grid.planners for c in results.curves.get((task, p), {}).values()]
    marks = marks_of(found) if found else ()
    return {p: summarize(results.curves.get((task, p), {}), marks) for p in results.grid.planners}


def compare(cem: PlannerSummary | None, gradcem: PlannerSummary | None, task: str) -> Comparison:
    """Welch's and the paired t-test on the final returns, and the verdict on the paper."""
    from scipy import stats

    nan = math.nan
    if cem is None or gradcem is None:
        return Comparison((nan, nan), (nan, nan, 0), "not run")
    a, b = list(gradcem.finals.values()), list(cem.finals.values())
    welch, paired = (nan, nan), (nan, nan, 0)
    with warnings.catch_warnings():  # zero variance: nan, shown as such
        warnings.simplefilter("ignore", RuntimeWarning)
        if len(a) >= 2 and len(b) >= 2:
            result = stats.ttest_ind(a, b, equal_var=False)
            welch = (float(result.statistic), float(result.pvalue))
        common = sorted(set(cem.finals) & set(gradcem.finals))
        x, y = [gradcem.finals[s] for s in common], [cem.finals[s] for s in common]
        if len(common) >= 2:
            result = stats.ttest_rel(x, y)
            paired = (float(result.statistic), float(result.pvalue), len(common))
    # The sign of the paired test's own seeds (a seed only one planner has would tip it).
    difference = float(np.mean(x) - np.mean(y)) if common else nan
    p, seeds = paired[1:]
    if math.isnan(p) and seeds and all(u == v for u, v in zip(x, y, strict=True)):
        p = 1.0  # identical finals: no t statistic, and no difference
    return Comparison(welch, paired, _verdict(task, difference, p, seeds))


def _verdict(task: str, difference: float, p: float, seeds: int) -> str:
    """Against the paper's claim, on the paired test (the paper's pairwise t-test) over
    ``seeds`` seeds both planners have."""
    if task not in PAPER_CLAIMS:
        return "no claim"
    if seeds < 2:
        return "too few seeds"
    if math.isnan(p):  # a final return that is not a number
        return "undefined (a final return is NaN)"
    significant, _ = PAPER_CLAIMS[task]
    if significant:  # Grad+CEM significantly better
        return "agree" if difference > 0 and p < ALPHA else "disagree"
    # equal or better: only CEM significantly better contradicts it
    return "disagree" if difference < 0 and p < ALPHA else "agree"


def _stat(values: Sequence[float]) -> str:
    if not values:
        return "not run"
    std = f"{np.std(values, ddof=1):.1f}" if len(values) > 1 else "—"
    return f"{np.mean(values):.1f} ± {std} (n={len(values)})"


def _p(value: float) -> str:
    return "—" if math.isnan(value) else f"{value:.3f}"


def study_table(results: StudyResults) -> str:
    """The Markdown tables: final returns, p-values and the paper's claim per task; then
    the cross-evaluation (each planner's models planned by every planner)."""
    planners = results.grid.planners
    head = ["task", "env steps", *(f"{LABELS.get(p, p)} final" for p in planners)]
    head += [*(f"{LABELS.get(p, p)} AUC" for p in planners), "random"]
    head += ["Welch p", "paired p", "paper", "verdict"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task in results.grid.tasks:
        summaries = task_summaries(results, task)
        comparison = compare(summaries.get("cem"), summaries.get("gradcem"), task)
        found = [s for s in summaries.values() if s is not None]
        steps = f"{found[0].marks[-1]:.0f}" if found else "—"
        finals = [_stat(list(s.finals.values())) if s else "not run" for s in summaries.values()]
        aucs = [_stat(list(s.aucs.values())) if s else "not run" for s in summaries.values()]
        randoms = [s.random_return for s in found if not math.isnan(s.random_return)]
        random = f"{np.mean(randoms):.1f}" if randoms else "—"
        row = [task, steps, *finals, *aucs, random, _p(comparison.welch[1])]
        row += [_p(comparison.paired[1]), _claim(task), _with_seeds(comparison, summaries, results)]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n\n" + cross_table(results)


def _with_seeds(
    comparison: Comparison, summaries: dict[str, PlannerSummary | None], results: StudyResults
) -> str:
    """The verdict, marked preliminary while CEM or Grad+CEM has fewer finished seeds than
    the grid's (the cells still to run can change it)."""
    if comparison.verdict in ("not run", "no claim", "too few seeds"):
        return comparison.verdict
    # The two compared planners' cells only: another planner still running changes nothing.
    compared = [summaries.get(p) for p in ("cem", "gradcem")]
    finished = min(len(s.seeds) if s else 0 for s in compared)
    wanted = len(results.grid.seeds)
    if finished < wanted:
        return f"{comparison.verdict} (preliminary: {finished} of {wanted} seeds)"
    return comparison.verdict


def _claim(task: str) -> str:
    if task not in PAPER_CLAIMS:
        return "—"
    significant, p = PAPER_CLAIMS[task]
    return f"{'better' if significant else 'equal or better, n.s.'} (p={p})"


def cross_table(results: StudyResults) -> str:
    """Mean over seeds of each finished model's cross-evaluation return, per planner."""
    planners = results.grid.planners
    head = ["task", "trained with", *(f"planned with {LABELS.get(p, p)}" for p in planners)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task in results.grid.tasks:
        for trained in planners:
            by_seed = results.cross.get((task, trained), {})
            cells = [
                _stat([r[p]["return_mean"] for r in by_seed.values() if p in r]) for p in planners
            ]
            lines.append(f"| {task} | {LABELS.get(trained, trained)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
