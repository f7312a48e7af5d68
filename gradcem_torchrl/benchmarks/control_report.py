"""The receding-horizon control benchmark's report: one row per spec (returns, their paired
difference to the baseline spec, ms per action, the model's predicted against realised
returns), a Markdown table and figures."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gradcem_torchrl.benchmarks.control import ControlSpec

__all__ = ["control_rows", "control_table", "plot_control", "plot_prediction"]


def control_rows(
    specs: Sequence[ControlSpec],
    results: dict[str, dict[str, Any]],
    timing: dict[str, float] | None = None,
) -> list[dict[str, Any]]:
    """One row per spec: return, its standard error, the paired difference to the first
    spec (episode ``i`` of every spec starts from the same environment seed), ms per action,
    and the ratios."""
    baseline = specs[0].text
    base_returns = (results.get(baseline) or {}).get("returns") or []
    rows = []
    for spec in specs:
        result = results.get(spec.text)
        if result is None:
            rows.append({"spec": spec.text, "missing": True})
            continue
        returns = result.get("returns") or []
        prediction = result.get("prediction", {})
        row = {
            "spec": spec.text,
            "episodes": len(returns),
            "return_mean": result["return_mean"],
            "return_sem": _mean_and_sem(returns)[1],
            "episode_ms": result["planning_ms"],
            # evaluate's JSON holds null for what was not measured
            **{key: _number(prediction.get(f"{key}_mean")) for key in _PREDICTED},
            **_paired(returns, base_returns),
        }
        if timing is not None:
            row["call_ms"] = timing[spec.text]
            row["ms_ratio"] = timing[spec.text] / timing[baseline]
        rows.append(row)
    return rows


_PREDICTED = ("predicted", "realized", "gap")
"""Row fields from the ``prediction`` summary's ``<field>_mean`` entries."""


def _number(value: float | None) -> float:
    return float("nan") if value is None else float(value)


def _mean_and_sem(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (sample standard deviation, n - 1); NaN where undefined."""
    count = len(values)
    if count == 0:
        return float("nan"), float("nan")
    mean = sum(values) / count
    if count < 2:
        return mean, float("nan")
    variance = sum((v - mean) ** 2 for v in values) / (count - 1)
    return mean, math.sqrt(variance / count)


def _paired(returns: Sequence[float], base: Sequence[float]) -> dict[str, float]:
    """Mean and standard error of the per-episode difference to the baseline's returns."""
    count = min(len(returns), len(base))
    diffs = [a - b for a, b in zip(returns[:count], base[:count], strict=True)]
    mean, sem = _mean_and_sem(diffs)
    return {"diff_mean": mean, "diff_sem": sem}


def _cell(value: float, spec: str) -> str:
    """A table figure; ``–`` for one not measured (NaN)."""
    return format(value, spec) if math.isfinite(value) else "–"


def control_table(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a markdown table (missing results are shown as not run)."""
    timed = any("ms_ratio" in row for row in rows)
    head = "| spec | return (± s.e.) | − baseline, paired (± s.e.) | ms/action in episodes |"
    head += " ms/call, one process | × baseline |" if timed else ""
    head += " predicted H-step | real H-step | gap |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for row in rows:
        if row.get("missing"):
            cells = (head.count("|") - 2) * " not run |"
            lines.append(f"| `{row['spec']}` |{cells}")
            continue
        line = (
            f"| `{row['spec']}` | {_cell(row['return_mean'], '.1f')} ± "
            f"{_cell(row['return_sem'], '.1f')} | {_cell(row['diff_mean'], '+.1f')} ± "
            f"{_cell(row['diff_sem'], '.1f')} | {_cell(row['episode_ms'], '.1f')} |"
        )
        if timed:
            line += f" {row['call_ms']:.1f} | {row['ms_ratio']:.2f} |"
        line += (
            f" {_cell(row['predicted'], '.1f')} | {_cell(row['realized'], '.1f')} "
            f"| {_cell(row['gap'], '+.1f')} |"
        )
        lines.append(line)
    return "\n".join(lines)


def plot_control(rows: Sequence[dict[str, Any]], path: Path, *, title: str = "") -> None:
    """Real return (± s.e.) against planning ms per action, one point per spec."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for row in rows:
        if row.get("missing"):
            continue
        ms = row.get("call_ms", row["episode_ms"])
        colour = "tab:blue" if row["spec"].startswith("cem") else "tab:red"
        if row["spec"].startswith("grad:") or row["spec"] == "grad":
            colour = "tab:green"
        ax.errorbar(ms, row["return_mean"], yerr=row["return_sem"], fmt="o", color=colour)
        ax.annotate(
            row["spec"],
            (ms, row["return_mean"]),
            fontsize=6,
            alpha=0.8,
            xytext=(3, 3),
            textcoords="offset points",
        )
    ax.set_xscale("log")
    ax.set_xlabel("planning time per action (ms, one thread)")
    ax.set_ylabel("real episode return")
    ax.set_title(title or "receding-horizon control: return against time per action")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_prediction(
    specs: Sequence[ControlSpec], results: dict[str, dict[str, Any]], path: Path
) -> None:
    """Predicted against real H-step return at every step, one panel per spec."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def compared(spec: ControlSpec) -> int:  # steps with a predicted and a real return
        return (results.get(spec.text, {}).get("prediction") or {}).get("steps", 0)

    shown = [spec for spec in specs if compared(spec)]
    if not shown:
        return
    columns = min(len(shown), 4)
    rows = -(-len(shown) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 3.0 * rows), squeeze=False)
    for ax, spec in zip(axes.flat, shown, strict=False):
        episodes = results[spec.text]["prediction_per_episode"]
        predicted = [value for episode in episodes for value in episode["predicted"]]
        realized = [value for episode in episodes for value in episode["realized"]]
        ax.scatter(realized, predicted, s=2, alpha=0.3)
        low, high = min(realized + predicted), max(realized + predicted)
        ax.plot([low, high], [low, high], color="k", linewidth=0.8)
        gap = results[spec.text]["prediction"]["gap_mean"]
        ax.set_title(f"{spec.text}\ngap {gap:+.1f}", fontsize=6)
        ax.set_xlabel("real H-step return", fontsize=7)
        ax.set_ylabel("predicted", fontsize=7)
        ax.tick_params(labelsize=6)
    for ax in list(axes.flat)[len(shown) :]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
