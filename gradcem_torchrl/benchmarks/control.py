"""Receding-horizon control benchmark: real returns and time per action on a trained model.

Each planner spec is evaluated for N deterministic episodes in the real environment by
``python -m pipelines.evaluate`` in its own one-thread process (``jobs`` at once), so the
figures are what a user gets. Results are cached per spec (``OUT/runs/<slug>.json``): an
interrupted benchmark continues where it stopped. Planning time per action is then
measured once more *in one process*, all specs timed round-robin on the same start latents
against the first spec (the baseline), so that the ratios do not depend on machine load.

A spec is ``NAME[@SETTINGS][:FIELD=VALUE,...]``: a planner name, an optional named setting
(:data:`~gradcem_torchrl.planners.settings.SETTINGS`), and :class:`PlannerConfig` fields,
e.g. ``cem``, ``gradcem@authors``, ``gradcem:num_candidates=60,top_k=6,optimizer=adam,lr=0.03``.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import subprocess
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "ControlSpec",
    "control_rows",
    "control_table",
    "parse_control_spec",
    "plot_control",
    "plot_prediction",
    "run_episodes",
    "time_specs",
]


@dataclass(frozen=True)
class ControlSpec:
    """One planner configuration of the benchmark, as the evaluate command line takes it."""

    text: str
    """The spec as written, ``NAME[@SETTINGS][:FIELD=VALUE,...]``."""
    planner: str
    settings: str | None
    fields: tuple[tuple[str, str], ...]

    @property
    def slug(self) -> str:
        """A file name for the spec's cached result."""
        return re.sub(r"[^A-Za-z0-9.=_-]+", "_", self.text)

    def cli(self) -> list[str]:
        """The spec as ``pipelines.evaluate`` flags."""
        args = ["--planner", self.planner]
        if self.settings is not None:
            args += ["--settings", self.settings]
        for name, value in self.fields:
            flag = "--" + name.replace("_", "-")
            if value.lower() in ("true", "false"):
                args.append(flag if value.lower() == "true" else "--no-" + flag[2:])
            else:
                args += [flag, value]
        return args

    def planner_config(self, base: Any) -> Any:
        """``base`` (a :class:`PlannerConfig`) with this spec applied, parsed like the CLI."""
        import argparse

        from gradcem_torchrl.planners.settings import add_planner_arguments, planner_from_args

        parser = argparse.ArgumentParser(prog=self.text)
        add_planner_arguments(parser)
        return planner_from_args(base, parser.parse_args(self.cli()))


def parse_control_spec(text: str) -> ControlSpec:
    """Parses ``NAME[@SETTINGS][:FIELD=VALUE,...]``; checks names against the planners' own.

    Examples:
        >>> spec = parse_control_spec("gradcem@authors:num_candidates=60,top_k=6,warm_start=true")
        >>> spec.cli()  # doctest: +NORMALIZE_WHITESPACE
        ['--planner', 'gradcem', '--settings', 'authors', '--num-candidates', '60', '--top-k', '6',
         '--warm-start']
    """
    from gradcem_torchrl.planners.factory import PLANNER_NAMES, PlannerConfig
    from gradcem_torchrl.planners.settings import SETTINGS, WITHOUT_FLAGS

    head, _, tail = text.partition(":")
    planner, _, settings = head.partition("@")
    if planner not in PLANNER_NAMES:
        raise ValueError(f"Unknown planner {planner!r} in spec {text!r}: use {PLANNER_NAMES}.")
    if settings and settings not in SETTINGS:
        raise ValueError(f"Unknown settings {settings!r} in spec {text!r}: use {sorted(SETTINGS)}.")
    fields = []
    for item in filter(None, tail.split(",")):
        name, sep, value = item.partition("=")
        if not sep or not value:
            raise ValueError(f"Spec {text!r}: expected FIELD=VALUE, got {item!r}.")
        if name not in PlannerConfig.__dataclass_fields__ or name == "name":
            raise ValueError(f"Spec {text!r}: {name!r} is not a planner field.")
        if name in WITHOUT_FLAGS:
            raise ValueError(
                f"Spec {text!r}: {name!r} cannot be set in a spec (pipelines.evaluate, which "
                "runs it, has no flag for it)."
            )
        fields.append((name, value))
    spec = ControlSpec(text, planner, settings or None, tuple(fields))
    spec.planner_config(PlannerConfig())  # rejects bad values now, not in a worker
    return spec


def run_episodes(
    checkpoint: Path,
    specs: Sequence[ControlSpec],
    out: Path,
    *,
    episodes: int,
    seed: int,
    jobs: int = 2,
    device: str = "cpu",
    on_result: Callable[[ControlSpec, dict[str, Any], bool], None] | None = None,
) -> dict[str, dict[str, Any]]:
    """Evaluates every spec (``jobs`` one-thread processes at once, the model on
    ``device``); cached results of the same checkpoint (path and content: a run trained on
    since, or another checkpoint copied to the same path, is evaluated again), episodes,
    seed and device are kept.

    ``on_result(spec, result, cached)`` sees each result as it arrives. A failed evaluation
    raises :class:`RuntimeError` naming the spec and the tail of its output.
    """
    from gradcem_torchrl.files import write_atomic
    from gradcem_torchrl.training.checkpointing import checkpoint_digest
    from gradcem_torchrl.training.inference import find_checkpoint

    resolved = find_checkpoint(checkpoint)  # once: a run checkpointing meanwhile is not mixed in
    digest = checkpoint_digest(resolved)
    runs = out / "runs"
    runs.mkdir(parents=True, exist_ok=True)

    # What a cached result must have been measured with to stand for this run.
    measured = {"episodes": episodes, "seed": seed, "source": str(checkpoint), "device": device}
    measured["checkpoint_digest"] = digest

    def one(spec: ControlSpec) -> tuple[ControlSpec, dict[str, Any], bool]:
        path = runs / f"{spec.slug}.json"
        cached = _cached_result(path, spec, measured)
        if cached is not None:
            return spec, cached, True
        command = [sys.executable, "-m", "pipelines.evaluate", str(resolved), *spec.cli()]
        command += ["--episodes", str(episodes), "--seed", str(seed), "--json", str(path)]
        command += ["--device", device]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        done = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"Evaluating {spec.text!r} failed:\n{done.stderr[-2000:]}")
        result = {**json.loads(path.read_text()), **measured, "spec": spec.text}
        write_atomic(path, json.dumps(result, indent=2))
        return spec, result, False

    results: dict[str, dict[str, Any]] = {}
    with ThreadPoolExecutor(max_workers=max(jobs, 1)) as pool:
        for spec, result, cached in pool.map(one, specs):
            results[spec.text] = result
            if on_result is not None:
                on_result(spec, result, cached)
    return results


def _cached_result(
    path: Path, spec: ControlSpec, measured: dict[str, Any]
) -> dict[str, Any] | None:
    """The result cached in ``path`` if it was measured as ``measured`` says, else None."""
    if not path.exists():
        return None
    try:
        cached = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise RuntimeError(
            f"The cached result {path} of {spec.text!r} is unreadable ({err}); delete "
            "it to evaluate the spec again."
        ) from err
    return cached if all(cached.get(k) == v for k, v in measured.items()) else None


def time_specs(
    checkpoint: Path,
    specs: Sequence[ControlSpec],
    *,
    starts: int = 16,
    repeats: int = 5,
    seed: int = 0,
    device: str = "cpu",
) -> dict[str, float]:
    """Median ms per planning call of each spec in this process, round-robin, same latents.

    All planners plan over one loaded world model from the same ``starts`` latents (filtered
    from a random episode of the real env), one latent per call.
    """
    import torch

    from gradcem_torchrl.benchmarks.quality import observed_latents
    from gradcem_torchrl.benchmarks.timing import median_ms, time_interleaved
    from gradcem_torchrl.envs import make_env
    from gradcem_torchrl.training.builders import build_planner
    from gradcem_torchrl.training.inference import load_agent

    config, agent = load_agent(checkpoint, device=device)
    real = make_env(config.env)
    latents = observed_latents(agent.model, real, starts, seed=seed)
    planners = {
        spec.text: build_planner(
            spec.planner_config(config.planner), agent.model, agent.spec.action_spec()
        )
        for spec in specs
    }
    real.close()

    def call(planner: Any) -> Callable[[], Any]:
        calls = itertools.count()  # each planner's own: every spec plans from the same latents

        def run() -> Any:
            index = next(calls) % starts
            if hasattr(planner, "reset"):
                planner.reset()
            return planner(latents[index].clone())

        return run

    torch.manual_seed(seed)
    with torch.no_grad():
        seconds = time_interleaved(
            {name: call(planner) for name, planner in planners.items()},
            repeats=repeats,
            device=device,
        )
    return {name: median_ms(values) for name, values in seconds.items()}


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
