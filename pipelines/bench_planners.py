"""Planner benchmarks: latency against TorchRL's planners, and quality per compute.

    python -m pipelines.bench_planners --preset cpu --threads 1 --out runs/bench-cpu \\
        --checkpoint checkpoints/cartpole-swingup
    python -m pipelines.bench_planners --preset quick --out /tmp/bench        # seconds (CI)

On a GPU, ``pipelines/bench_gpu.sh run`` runs the issue's full latency grid (eager), then
the PlaNet budget with the compiled paths (``+compile``: torch.compile of the rollout;
``+cudagraphs``: mode "reduce-overhead", i.e. CUDA graphs; the first calls compile, in the
warm-up round). Planner specs are ``NAME[+VARIANT...]``, e.g. ``gradcem+stale`` (see
:func:`gradcem_torchrl.benchmarks.planner_spec`).

Latency (``--what latency``): ms per planning call of Grad+CEM, CEM and Grad against
TorchRL's CEMPlanner and MPPIPlanner on one PlaNet-sized latent model with random
weights, timed round-robin (median of ``--repeats``), each as a ratio to TorchRL's CEM
measured in the same rounds, and peak memory per call. Quality (``--what quality``): the
return of the plan against the planning time over a sweep of G and T, on the toy
point-mass env at several D and on a world model (``--checkpoint``; without it, a
randomly initialised one); a ``+bf16`` planner next to its float32 twin is compared on the
plans' float32 returns, paired by run (``precision.png``). Writes ``latency.json`` /
``quality.json``, ``latency.png`` / ``quality.png`` and ``summary.md`` (also printed) to
``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from gradcem_torchrl.benchmarks import (
    LATENCY_PLANNERS,
    LatencyCase,
    ModelSize,
    QualitySweep,
    device_label,
    grid,
    latent_planning_env,
    machine_info,
    matched_budgets,
    measure_case,
    observed_latents,
    planner_config,
    precision_pairs,
    random_start,
    report,
    sweep_quality,
    time_to_target,
)
from gradcem_torchrl.envs import PointMassEnv
from pipelines.cli_types import (
    device_name,
    out_folder,
    point_mass_dims,
    positive_int,
    seed_value,
)


@dataclass(frozen=True)
class BenchConfig:
    """What a preset measures."""

    size: ModelSize = field(default_factory=ModelSize)
    cases: tuple[LatencyCase, ...] = ()
    planners: tuple[str, ...] = LATENCY_PLANNERS
    repeats: int = 3
    warmup: int = 1
    memory: bool = True
    toy_dims: tuple[int, ...] = (2, 10, 20)
    toy_horizon: int = 50
    world_horizon: int = 12
    sweep: QualitySweep = field(default_factory=QualitySweep)


_CPU_CASES = (
    *grid([10, 100, 300, 1000], [12], [6], [1]),  # population, at PlaNet's H
    *grid([100, 1000], [12], [1, 20], [1]),  # action dimension (G=1000: the PlaNet budget)
    *grid([10, 100, 300], [30], [6], [1]),  # long horizon
    *grid([10, 100], [12], [6], [8]),  # 8 envs planned as one batch
)
_TINY = ModelSize(belief=16, state=6, hidden=24)
PRESETS: dict[str, BenchConfig] = {
    # Seconds: a tiny model and sweep, for CI and for checking an installation.
    "quick": BenchConfig(
        size=_TINY,
        cases=tuple(grid([10], [4], [1], [1, 2], iterations=2)),
        repeats=1,
        toy_dims=(2,),
        toy_horizon=10,
        world_horizon=4,
        sweep=QualitySweep(candidates=(10, 20), iterations=(1, 2), runs=2),
    ),
    # About 15 min of latency and 15 min of quality on 2 CPU cores (1 thread).
    "cpu": BenchConfig(cases=tuple(dict.fromkeys(_CPU_CASES))),
    # The full grid; meant for a GPU.
    "planet": BenchConfig(
        cases=tuple(grid([10, 100, 300, 1000], [12, 30], [1, 6, 20], [1, 8])),
        repeats=5,
        sweep=QualitySweep(runs=16),
    ),
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    parser.add_argument("--what", nargs="+", choices=("latency", "quality"))
    parser.add_argument("--out", type=out_folder, required=True, help="output folder")
    parser.add_argument("--device", type=device_name, default="cpu")
    parser.add_argument(
        "--threads", type=positive_int, help="torch threads (default: 1 on CPU, torch's on CUDA)"
    )
    parser.add_argument("--repeats", type=positive_int, help="timed rounds per latency case")
    parser.add_argument(
        "--planners", nargs="+", help="latency and quality: NAME, NAME+compile, NAME+bf16, ..."
    )
    parser.add_argument(
        "--num-candidates", type=positive_int, nargs="+", help="G values (latency and quality)"
    )
    parser.add_argument(
        "--optim-steps", type=positive_int, nargs="+", help="quality sweep: T values"
    )
    parser.add_argument("--horizons", type=positive_int, nargs="+", help="latency grid: H values")
    parser.add_argument(
        "--action-dims", type=positive_int, nargs="+", help="latency grid: A values"
    )
    parser.add_argument("--batches", type=positive_int, nargs="+", help="latency grid: env batches")
    parser.add_argument("--no-memory", action="store_true", help="skip peak memory")
    parser.add_argument("--checkpoint", type=Path, help="world model for the quality sweep")
    parser.add_argument(
        "--toy-dims", type=point_mass_dims, nargs="*", help="quality: toy env D values (none: skip)"
    )
    parser.add_argument("--runs", type=positive_int, help="quality: planning calls per point")
    parser.add_argument("--seed", type=seed_value, default=0)
    args = parser.parse_args(argv)
    what = args.what or ["latency", "quality"]
    for part, flags in PART_FLAGS.items():
        given = [
            flag for flag in flags if getattr(args, flag[2:].replace("-", "_")) not in (None, False)
        ]
        if given and part not in what:
            parser.error(
                f"{', '.join(given)}: {part} only, which --what {' '.join(what)} does not run"
            )
    return args


PART_FLAGS = {
    "latency": ("--repeats", "--horizons", "--action-dims", "--batches", "--no-memory"),
    "quality": ("--checkpoint", "--optim-steps", "--toy-dims", "--runs"),
}
"""The flags only one part of the benchmark reads: refused when that part is not run."""


def resolve(args: argparse.Namespace) -> BenchConfig:
    """The preset with the command line's overrides."""
    config = PRESETS[args.preset]
    changes: dict[str, Any] = {}
    sizes = (args.num_candidates, args.horizons, args.action_dims, args.batches)
    if any(s is not None for s in sizes):
        base = config.cases[0] if config.cases else LatencyCase(1000)
        defaults = ([base.candidates], [base.horizon], [base.action_dim], [base.batch])
        picked = [s if s is not None else d for s, d in zip(sizes, defaults, strict=True)]
        changes["cases"] = tuple(grid(*picked, iterations=base.iterations))
    for name in ("repeats", "planners", "toy_dims"):
        value = getattr(args, name)
        if value is not None:
            changes[name] = tuple(value) if isinstance(value, list) else value
    if args.no_memory:
        changes["memory"] = False
    # TorchRL's planners expose no plan to score: the quality sweep takes ours only.
    ours = tuple(spec for spec in args.planners or () if not spec.startswith("torchrl"))
    sweep = {
        "runs": args.runs,
        "planners": ours or None,
        "candidates": tuple(args.num_candidates) if args.num_candidates else None,
        "iterations": tuple(args.optim_steps) if args.optim_steps else None,
    }
    sweep = {name: value for name, value in sweep.items() if value is not None}
    if sweep:
        changes["sweep"] = dataclasses.replace(config.sweep, **sweep)
    return dataclasses.replace(config, **changes)


def run_latency(config: BenchConfig, device: torch.device, seed: int) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for index, case in enumerate(config.cases):
        print(f"[latency {index + 1}/{len(config.cases)}] {case.label}", file=sys.stderr)
        found = measure_case(
            case,
            config.planners,
            size=config.size,
            device=device,
            repeats=config.repeats,
            warmup=config.warmup,
            memory=config.memory,
            seed=seed,
        )
        for row in found:
            ratio = f" ({row['ratio']:.2f}x)" if row["ratio"] is not None else ""
            print(f"    {row['planner']:>20s} {row['ms']:10.1f} ms{ratio}", file=sys.stderr)
        rows.extend(found)
    return rows


def run_quality(
    config: BenchConfig, device: torch.device, checkpoint: Path | None, seed: int
) -> dict[str, dict[str, Any]]:
    panels: dict[str, dict[str, Any]] = {}
    for dims in config.toy_dims:
        print(f"[quality] toy point mass D={dims}", file=sys.stderr)
        env = PointMassEnv.single_obstacle(dims=dims, horizon=config.toy_horizon, device=device)
        rows = sweep_quality(
            env, env.reset().unsqueeze(0), config.toy_horizon, config.sweep, seed=seed
        )
        panels[f"toy D={dims}"] = _analysed(rows, {"env": "point_mass", "dims": dims})
    name, env, starts, horizon, source = _world_model(config, device, checkpoint, seed)
    print(f"[quality] {name}", file=sys.stderr)
    rows = sweep_quality(env, starts, horizon, config.sweep, seed=seed)
    panels[name] = _analysed(rows, {"env": "world_model", "source": source})
    return panels


def _world_model(config: BenchConfig, device: torch.device, checkpoint: Path | None, seed: int):
    """The planning env, start latents and horizon of the world-model quality sweep."""
    runs = config.sweep.runs
    if checkpoint is None:
        env = latent_planning_env(1, config.size, device=device, seed=seed)
        starts = random_start(env, runs, seed=seed)
        return "world model (random weights)", env, starts, config.world_horizon, "random"
    from gradcem_torchrl.envs import make_env
    from gradcem_torchrl.training.inference import find_checkpoint, load_agent

    source = find_checkpoint(checkpoint)
    train_config, agent = load_agent(source, device=str(device))
    real_env = make_env(train_config.env)
    starts = observed_latents(agent.model, real_env, runs, seed=seed).to(device)
    real_env.close()
    env = agent.policy.planner.env
    title = f"world model ({train_config.env.task})"
    return title, env, starts, train_config.planner.planning_horizon, str(source)


def _analysed(rows: list[dict[str, Any]], about: dict[str, Any]) -> dict[str, Any]:
    return {
        **about,
        "rows": rows,
        "time_to_target": time_to_target(rows),
        "gradcem_small_vs_cem_large": matched_budgets(rows),
        "precision": precision_pairs(rows),
    }


def _section(title: str, table: str, *notes: str) -> list[str]:
    """A summary section's lines: its heading, notes, a blank line, the table, a blank line."""
    return [f"### {title}", *notes, "", table, ""]


def summarise(latency: list | None, quality: dict | None, info: dict[str, Any]) -> str:
    """The markdown summary: machine, latency and memory tables, quality findings."""
    lines = [
        f"Measured on {device_label(info)} ({info['device']}), torch {info['torch']} with "
        f"{info['torch_threads']} thread(s), torchrl {info['torchrl']}; command: "
        f"`{info['command']}`.",
        "",
    ]
    if latency:
        lines += _section(
            "Latency: ms per planning call (ratio to TorchRL CEM, same rounds)",
            report.latency_table(latency),
        )
        if any(row.get("plan_return") is not None for row in latency):
            lines += _section(
                "Plan quality: the planned sequence's model return (float32 scoring)",
                report.plan_return_table(latency),
                "Mean ± s.e. over every call from the same start (warm-up included); each",
                "call starts afresh (planner.reset()), as TorchRL's planners do (before",
                "2026-12-18 ours warm-started from the previous call's plan).",
            )
        if any(row["peak_mb"] is not None for row in latency):
            lines += _section(
                "Peak memory per call (MB)",
                report.memory_table(latency),
                f"Method: {info['memory_method']}.",
            )
        if any(row.get("matmul_ms") is not None for row in latency):
            lines += _section(
                "Time in matrix products (ms per call; over TorchRL CEM's time)",
                report.matmul_table(latency),
                "A planner's matrix products are fixed by its budget (our CEM computes the same",
                "ones as TorchRL's): their time over TorchRL CEM's is the floor of its ratio.",
            )
    for name, panel in (quality or {}).items():
        lines += [f"### Quality per compute: {name}", "", report.quality_table(panel["rows"]), ""]
        lines += [
            "Time to reach a target return:",
            "",
            report.target_table(panel["time_to_target"]),
        ]
        lines += ["", report.matched_table(panel["gradcem_small_vs_cem_large"]), ""]
        if panel["precision"]:
            lines += _section(
                "bf16 against float32: the plans' returns under the model in float32",
                report.precision_table(panel["precision"]),
                "Mean over runs from the same starts and seeds; the difference is paired by",
                "run (± its standard error); bf16 time is the ratio of median ms per call.",
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Runs the benchmarks of ``argv`` (see the module docstring); returns every result."""
    args = parse_args(argv)
    args.argv = list(argv if argv is not None else sys.argv[1:])
    config = resolve(args)
    low: set[str] = set()  # specs in a reduced precision
    try:  # a planner name or a budget its planner refuses: said before anything is measured
        for case in config.cases:
            for spec in config.planners:
                if planner_config(spec, case).precision != "float32":
                    low.add(spec)
    except ValueError as error:
        raise SystemExit(f"bench_planners: error: {error}") from None
    if low and config.toy_dims and "quality" in (args.what or ["quality"]):
        raise SystemExit(
            f"bench_planners: error: {', '.join(sorted(low))} imagine in a learned model's reduced "
            "precision, which the toy point mass has not: give --toy-dims with no values to "
            "measure quality on the world model only."
        )
    if args.checkpoint is not None and "quality" in (args.what or ["quality"]):
        from gradcem_torchrl.training.inference import find_checkpoint, load_config

        try:  # before the latency run and the toy sweep, not after them
            load_config(find_checkpoint(args.checkpoint))
        except (FileNotFoundError, ValueError) as error:
            raise SystemExit(f"bench_planners: error: --checkpoint: {error}") from None
    device = torch.device(args.device)
    threads = torch.get_num_threads()
    # On a shared CPU, several threads mostly measure the scheduler: one by default.
    wanted = args.threads if args.threads is not None else (1 if device.type == "cpu" else None)
    if wanted is not None:
        torch.set_num_threads(wanted)
    try:
        return _run(args, config, device)
    finally:
        torch.set_num_threads(threads)


def _run(args: argparse.Namespace, config: BenchConfig, device: torch.device) -> dict[str, Any]:
    what = args.what or ["latency", "quality"]
    info = machine_info(device)
    info["command"] = f"python -m pipelines.bench_planners {' '.join(args.argv)}"
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"machine": info, "preset": args.preset}
    if "latency" in what:
        results["latency"] = run_latency(config, device, args.seed)
        _write(args.out / "latency.json", {"machine": info, "rows": results["latency"]})
        report.plot_latency(results["latency"], args.out / "latency.png", title=info["device_name"])
    if "quality" in what:
        results["quality"] = run_quality(config, device, args.checkpoint, args.seed)
        _write(args.out / "quality.json", {"machine": info, "panels": results["quality"]})
        panels = {name: panel["rows"] for name, panel in results["quality"].items()}
        report.plot_quality(panels, args.out / "quality.png")
        pairs = {name: panel["precision"] for name, panel in results["quality"].items()}
        if any(pairs.values()):
            report.plot_precision(pairs, args.out / "precision.png", title=info["device_name"])
    summary = summarise(results.get("latency"), results.get("quality"), info)
    summary += _earlier_parts(args.out, what)
    (args.out / "summary.md").write_text(summary + "\n")
    print(summary)
    return results


def _earlier_parts(out: Path, what: list[str]) -> str:
    """The summary of the part (latency or quality) an earlier run measured into ``out`` and
    this one did not, under that run's own machine line: rewriting ``summary.md`` must not
    drop what ``out``'s JSON and figures still hold."""
    parts = []
    for part, key in (("latency", "rows"), ("quality", "panels")):
        path = out / f"{part}.json"
        if part in what or not path.exists():
            continue
        earlier = json.loads(path.read_text())
        data = {part: earlier[key]}
        summary = summarise(data.get("latency"), data.get("quality"), earlier["machine"])
        parts.append(f"\n## {part.capitalize()}, measured earlier ({path.name})\n\n{summary}")
    return "".join(parts)


def _write(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, default=str))


if __name__ == "__main__":
    main(sys.argv[1:])
