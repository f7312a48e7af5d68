"""Markdown tables and PNG figures of the planner benchmarks (matplotlib Figure API)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from gradcem_torchrl.benchmarks.quality import pareto_front

__all__ = [
    "latency_table",
    "matched_table",
    "matmul_table",
    "memory_table",
    "plan_return_table",
    "plot_latency",
    "plot_precision",
    "plot_quality",
    "precision_groups",
    "precision_table",
    "quality_table",
    "target_table",
]

LABELS = {
    "gradcem": "Grad+CEM",
    "cem": "CEM",
    "grad": "Grad",
    "torchrl_cem": "TorchRL CEM",
    "torchrl_mppi": "TorchRL MPPI",
}


def label(spec: str) -> str:
    """``gradcem+compile`` → ``Grad+CEM (compile)``."""
    name, _, variant = spec.partition("+")
    return LABELS.get(name, name) + (f" ({variant})" if variant else "")


def latency_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """One line per case: ms per call and the ratio to TorchRL CEM per planner.

    Examples:
        >>> rows = [dict(candidates=10, horizon=12, action_dim=1, batch=1, planner=p, ms=m,
        ...              ratio=r, peak_mb=1.0) for p, m, r in [("cem", 1.0, 0.5),
        ...              ("torchrl_cem", 2.0, 1.0)]]
        >>> print(latency_table(rows).splitlines()[2])
        | 10 | 12 | 1 | 1 | 1.0 (0.50×) | 2.0 (1.00×) |
    """
    return _case_table(rows, _latency_cell)


def memory_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Peak memory (MB) per case and planner."""
    return _case_table(
        rows, lambda row: "–" if row.get("peak_mb") is None else f"{row['peak_mb']:.1f}"
    )


def matmul_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """ms in matrix products per case and planner, and that time over TorchRL CEM's.

    Examples:
        >>> rows = [dict(candidates=10, horizon=12, action_dim=1, batch=1, planner="cem",
        ...              matmul_ms=3.0, matmul_ratio=0.4)]
        >>> print(matmul_table(rows).splitlines()[2])
        | 10 | 12 | 1 | 1 | 3.0 (0.40×) |
    """
    return _case_table(rows, _matmul_cell)


def plan_return_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The planned sequences' model return (float32, mean ± s.e. over the timed calls) per
    case and planner; ``–`` for planners that expose no plan.

    Examples:
        >>> rows = [dict(candidates=10, horizon=12, action_dim=1, batch=1, planner="cem",
        ...              plan_return=1.25, plan_return_se=0.05)]
        >>> print(plan_return_table(rows).splitlines()[2])
        | 10 | 12 | 1 | 1 | 1.250 ± 0.050 |
    """
    return _case_table(rows, _plan_return_cell)


def _plan_return_cell(row: Mapping[str, Any]) -> str:
    if row.get("plan_return") is None:
        return "–"
    return f"{row['plan_return']:.3f} ± {row['plan_return_se']:.3f}"


def _latency_cell(row: Mapping[str, Any]) -> str:
    ratio = f" ({row['ratio']:.2f}×)" if row.get("ratio") is not None else ""
    return f"{row['ms']:.1f}{ratio}"


def _matmul_cell(row: Mapping[str, Any]) -> str:
    if row.get("matmul_ms") is None:
        return "–"
    ratio = f" ({row['matmul_ratio']:.2f}×)" if row.get("matmul_ratio") is not None else ""
    return f"{row['matmul_ms']:.1f}{ratio}"


def _case_table(rows: Sequence[Mapping[str, Any]], cell: Callable[[Mapping], str]) -> str:
    """A markdown table: one line per case (G, H, A, envs), one column per planner."""
    planners = list(dict.fromkeys(row["planner"] for row in rows))
    keys = ("candidates", "horizon", "action_dim", "batch")
    lines = [
        "| G | H | A | envs | " + " | ".join(label(p) for p in planners) + " |",
        "|---|---|---|---|" + "---|" * len(planners),
    ]
    for case in dict.fromkeys(tuple(row[k] for k in keys) for row in rows):
        cells = {row["planner"]: row for row in rows if tuple(row[k] for k in keys) == case}
        values = [cell(cells[p]) if p in cells else "–" for p in planners]
        lines.append("| " + " | ".join(str(v) for v in case) + " | " + " | ".join(values) + " |")
    return "\n".join(lines)


def quality_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Mean ± std return and ms per planner, G and T."""
    lines = ["| planner | G | T | return | ms |", "|---|---|---|---|---|"]
    for row in rows:
        lines.append(
            f"| {label(row['planner'])} | {row['candidates']} | {row['iterations']} | "
            f"{row['return_mean']:.3f} ± {row['return_std']:.3f} | {row['ms']:.1f} |"
        )
    return "\n".join(lines)


def precision_table(pairs: Sequence[Mapping[str, Any]]) -> str:
    """Each bf16 planner's plans against its float32 twin's (paired, float32-scored).

    Examples:
        >>> pairs = [dict(planner="cem", candidates=10, iterations=2, float32=1.0,
        ...               bfloat16=0.9, difference=-0.1, difference_sem=0.05, runs=8,
        ...               ms_ratio=0.5)]
        >>> print(precision_table(pairs).splitlines()[2])
        | CEM | 10 | 2 | 1.000 | 0.900 | -0.100 ± 0.050 | 8 | 0.50× |
    """
    lines = [
        "| planner | G | T | float32 | bf16 | bf16 − float32 (paired) | runs | bf16 time |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for p in pairs:
        lines.append(
            f"| {label(p['planner'])} | {p['candidates']} | {p['iterations']} | "
            f"{p['float32']:.3f} | {p['bfloat16']:.3f} | {p['difference']:+.3f} ± "
            f"{p['difference_sem']:.3f} | {p['runs']} | {p['ms_ratio']:.2f}× |"
        )
    return "\n".join(lines)


def target_table(results: Sequence[Mapping[str, Any]]) -> str:
    """Time to reach each target return, per planner (and the budget that does it)."""
    lines = ["| target (fraction) | planner | ms | G | T | return |", "|---|---|---|---|---|---|"]
    for r in results:
        reached = r["ms"] is not None
        lines.append(
            f"| {r['target']:.3f} ({r['fraction']:.2f}) | {label(r['planner'])} | "
            + (
                f"{r['ms']:.1f} | {r['candidates']} | {r['iterations']} | {r['return_mean']:.3f} |"
                if reached
                else "not reached | – | – | – |"
            )
        )
    return "\n".join(lines)


def matched_table(results: Sequence[Mapping[str, Any]]) -> str:
    """Grad+CEM at its smallest G against CEM at its largest, per T."""
    if not results:
        return "(no Grad+CEM / CEM pair in the sweep)"
    first = results[0]
    small, large = first["gradcem_candidates"], first["cem_candidates"]
    lines = [
        f"| T | Grad+CEM G={small}: return | ms | CEM G={large}: return | ms | matches |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['iterations']} | {r['gradcem_return']:.3f} | {r['gradcem_ms']:.1f} | "
            f"{r['cem_return']:.3f} | {r['cem_ms']:.1f} | {'yes' if r['matches'] else 'no'} |"
        )
    return "\n".join(lines)


def plot_latency(rows: Sequence[Mapping[str, Any]], path: str | Path, *, title: str = "") -> Path:
    """ms per call (top) and the ratio to TorchRL CEM (bottom) against G, one column per
    (H, A, envs) with at least two G values."""
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["horizon"], row["action_dim"], row["batch"]), []).append(row)
    panels = [k for k, v in groups.items() if len({r["candidates"] for r in v}) > 1] or list(groups)
    fig = Figure(figsize=(4.5 * len(panels), 7.0))
    for column, key in enumerate(panels):
        top = fig.add_subplot(2, len(panels), column + 1)
        bottom = fig.add_subplot(2, len(panels), len(panels) + column + 1, sharex=top)
        for planner in dict.fromkeys(r["planner"] for r in groups[key]):
            mine = sorted((r for r in groups[key] if r["planner"] == planner), key=_by_g)
            xs = [r["candidates"] for r in mine]
            top.plot(xs, [r["ms"] for r in mine], marker="o", label=label(planner))
            if all(r.get("ratio") is not None for r in mine):
                bottom.plot(xs, [r["ratio"] for r in mine], marker="o", label=label(planner))
        top.set_yscale("log")
        top.set_ylabel("ms per planning call")
        top.set_title(f"H={key[0]}, A={key[1]}, envs={key[2]}")
        bottom.axhline(1.0, color="grey", linestyle="--", linewidth=1)
        bottom.set_ylabel("time / TorchRL CEM time")
        bottom.set_xlabel("candidates G")
        for ax in (top, bottom):
            ax.set_xscale("log")
            ax.grid(alpha=0.3, which="both")
        top.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _by_g(row: Mapping[str, Any]) -> int:
    return row["candidates"]


def plot_quality(
    panels: Mapping[str, Sequence[Mapping[str, Any]]], path: str | Path, *, title: str = ""
) -> Path:
    """Return of the plan against planning time: every budget (dots) and each planner's
    Pareto front (line), one panel per environment."""
    fig = Figure(figsize=(4.5 * len(panels), 3.8))
    for index, (name, rows) in enumerate(panels.items()):
        ax = fig.add_subplot(1, len(panels), index + 1)
        for planner in dict.fromkeys(r["planner"] for r in rows):
            mine = [r for r in rows if r["planner"] == planner]
            dots = ax.scatter([r["ms"] for r in mine], [r["return_mean"] for r in mine], s=10)
            front = pareto_front(rows, planner)
            ax.step(
                [r["ms"] for r in front],
                [r["return_mean"] for r in front],
                where="post",
                color=dots.get_facecolor()[0],
                label=label(planner),
            )
        ax.set_xscale("log")
        ax.set_xlabel("ms per planning call")
        ax.set_ylabel("return of the plan")
        ax.set_title(name)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_precision(
    panels: Mapping[str, Sequence[Mapping[str, Any]]], path: str | Path, *, title: str = ""
) -> Path:
    """bf16 planners against their float32 twins (:func:`~gradcem_torchrl.benchmarks.
    quality.precision_pairs`): the paired difference of the plans' float32 returns in % of
    the float32 return, ± 2 standard errors, one group of bars per model (panel) and budget
    (G, T; named under the model when a panel has several)."""
    groups = precision_groups(panels)
    fig = Figure(figsize=(1.2 + 1.6 * max(len(groups), 1), 3.4))
    ax = fig.add_subplot(1, 1, 1)
    planners = list(dict.fromkeys(p["planner"] for pairs in groups.values() for p in pairs))
    width = 0.8 / max(len(planners), 1)
    for offset, planner in enumerate(planners):
        xs, ys, errors = [], [], []
        for group, pairs in enumerate(groups.values()):
            for pair in (p for p in pairs if p["planner"] == planner):
                scale = 100.0 / abs(pair["float32"]) if pair["float32"] else float("nan")
                xs.append(group + (offset - (len(planners) - 1) / 2) * width)
                ys.append(pair["difference"] * scale)
                errors.append(2 * pair["difference_sem"] * scale)
        ax.bar(xs, ys, width, yerr=errors, capsize=3, label=label(planner))
    ax.axhline(0.0, color="black", linewidth=0.8)
    ax.set_xticks(range(len(groups)), list(groups), fontsize=8)
    ax.set_ylabel("bf16 − float32 plan return (%)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def precision_groups(
    panels: Mapping[str, Sequence[Mapping[str, Any]]],
) -> dict[str, list[Mapping[str, Any]]]:
    """The precision pairs by figure group: one per panel and budget, labelled with the panel
    (and ``G=…, T=…`` when the panel has more than one budget).

    Examples:
        >>> pair = lambda g, t: {"planner": "cem", "candidates": g, "iterations": t}
        >>> list(precision_groups({"model": [pair(10, 1), pair(100, 1)], "toy": [pair(10, 1)]}))
        ['model\\nG=10, T=1', 'model\\nG=100, T=1', 'toy']
    """
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for panel, pairs in panels.items():
        budgets = list(dict.fromkeys((p["candidates"], p["iterations"]) for p in pairs))
        for candidates, iterations in budgets:
            name = panel if len(budgets) == 1 else f"{panel}\nG={candidates}, T={iterations}"
            groups[name] = [
                p for p in pairs if (p["candidates"], p["iterations"]) == (candidates, iterations)
            ]
    return groups


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path
