"""Collection benchmark: env steps per second for 1 and 2 workers, in one process, in
several (TorchRL's multi-process collectors) and on a local Ray cluster, with the
learner's update time beside it and the worker count at which the learner saturates.

    python -m pipelines.bench_collection --out docs/results/collection      # ~10 min
    python -m pipelines.bench_collection --cases "state single 1" "state multisync 2"

State cases train nothing: they collect planned episodes of cartpole-swingup with the
``cpu`` preset's agent (Grad+CEM, H=12, T=2, G=200); pixel cases with the ``pixels-cpu``
preset's (64×64 frames rendered every step, conv encoder). The first batch (start-up) is
timed apart. Names the CPU; asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch

from gradcem_torchrl.benchmarks.collection import (
    CollectionCase,
    case_config,
    learner_bound_workers,
    measure_case,
    time_updates,
)
from gradcem_torchrl.benchmarks.timing import machine_info
from gradcem_torchrl.training import PRESETS
from gradcem_torchrl.training.config import COLLECTORS
from pipelines.cli_types import out_folder, positive_int
from pipelines.outputs import run_benchmark

DEFAULT_CASES = [
    f"{kind} {collector} {workers}"
    for kind in ("state", "pixels")
    for collector, workers in (("single", 1), ("multisync", 2), ("multiasync", 2), ("ray", 2))
]
PLANET_UPDATES_PER_EPISODE = 100
"""PlaNet's schedule: 100 updates per collected episode (1 per 10 env steps at 1000 steps)."""


def parse_case(text: str) -> CollectionCase:
    """``"state|pixels COLLECTOR WORKERS"``, e.g. ``"pixels ray 2"``."""
    parts = text.split()
    if len(parts) != 3 or parts[0] not in ("state", "pixels") or parts[1] not in COLLECTORS:
        raise argparse.ArgumentTypeError(
            f"expected 'state|pixels COLLECTOR WORKERS' with COLLECTOR one of "
            f"{', '.join(COLLECTORS)}, got {text!r}"
        )
    try:
        workers = int(parts[2])
    except ValueError:
        raise argparse.ArgumentTypeError(f"WORKERS must be an integer in {text!r}") from None
    # Typos, not results: a case the pipeline refuses for what it is (Ray rendering pixels)
    # is measured as "not run", one it refuses for its numbers is an error here.
    if workers < 1:
        raise argparse.ArgumentTypeError(f"WORKERS must be at least 1 in {text!r}")
    if parts[1] == "single" and workers != 1:
        raise argparse.ArgumentTypeError(f"single collects with one worker, not {workers}")
    return CollectionCase(parts[1], workers, pixels=parts[0] == "pixels")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", type=parse_case, default=None)
    parser.add_argument(
        "--episodes", type=positive_int, default=4, help="measured episodes per case"
    )
    parser.add_argument("--updates", type=positive_int, default=10, help="timed updates per model")
    parser.add_argument("--out", type=out_folder, help="write results.json and table.md here")
    args = parser.parse_args(argv)
    args.cases = args.cases or [parse_case(text) for text in DEFAULT_CASES]
    return args


def _base(pixels: bool):
    return PRESETS["pixels-cpu" if pixels else "cpu"]


def run(args: argparse.Namespace) -> dict[str, Any]:
    rows = []
    for case in args.cases:
        torch.set_num_threads(1)  # the learner's process; each worker plans on one thread
        print(f"[{case.name}] {args.episodes} episodes ...", flush=True)
        try:
            config = case_config(_base(case.pixels), case)
        except ValueError as error:  # a combination the pipeline refuses, with its reason
            print(f"  not run: {error}", flush=True)
            rows.append({"case": case.name, "not_run": str(error)})
            continue
        try:
            rows.append({"case": case.name, **measure_case(config, args.episodes)})
        except ImportError as error:  # an optional extra (Ray): the other cases still run
            print(f"  not run: {error}", flush=True)
            rows.append({"case": case.name, "not_run": str(error), "why": "not installed"})
            continue
        print(f"  {rows[-1]}", flush=True)
    updates, threads = {}, {}
    for pixels in sorted({case.pixels for case in args.cases}):
        kind = "pixels" if pixels else "state"
        learner = case_config(_base(pixels), CollectionCase("single", 1, pixels))
        for count in (2, 1):  # the learner's update on 2 threads, then on 1 (the default)
            torch.set_num_threads(count)
            threads.setdefault(kind, {})[str(count)] = time_updates(learner, args.updates)
        updates[kind] = threads[kind]["1"]
        print(f"[{kind}] ms per update by threads: {threads[kind]}", flush=True)
    machine = machine_info("cpu")
    return {"machine": machine, "rows": rows, "update_ms": updates, "update_ms_threads": threads}


def table(result: dict[str, Any]) -> str:
    machine = result["machine"]
    lines = [
        f"CPU: {machine['device_name']}, {machine['cpu_count']} cores; one torch thread per "
        "process (learner and each worker); torch "
        f"{machine['torch']}, torchrl {machine['torchrl']}.",
        "",
        "| case | start-up s | env steps/s | s per episode | × single |",
        "|---|---|---|---|---|",
    ]
    single = {  # the measured single-process case of each kind (a refused one has no figures)
        row["case"].split()[0]: row
        for row in result["rows"]
        if " single " in row["case"] and "not_run" not in row
    }
    for row in result["rows"]:
        if "not_run" in row:
            why = row.get("why", "refused by the pipeline")
            lines.append(f"| {row['case']} | not run: {why} | | | |")
            continue
        base = single.get(row["case"].split()[0])
        ratio = f"{row['steps_per_s'] / base['steps_per_s']:.2f}" if base else "not run"
        lines.append(
            f"| {row['case']} | {row['startup_s']:.1f} | {row['steps_per_s']:.1f} | "
            f"{row['s_per_episode']:.1f} | {ratio} |"
        )
    lines += [
        "",
        "| model | ms per update | learner-bound workers at 100 updates/episode |",
        "|---|---|---|",
    ]
    for kind, ms in result["update_ms"].items():
        base = single.get(kind)
        bound = (
            f"{learner_bound_workers(base['s_per_episode'], ms, PLANET_UPDATES_PER_EPISODE):.1f}"
            if base
            else "not run"
        )
        lines.append(f"| {kind} | {ms:.0f} | {bound} |")
    threads = result.get("update_ms_threads", {})
    if threads:
        lines += ["", "| model | ms per update, 1 thread | 2 threads | speed-up |"]
        lines.append("|---|---|---|---|")
        for kind, by in threads.items():
            lines.append(f"| {kind} | {by['1']:.0f} | {by['2']:.0f} | {by['1'] / by['2']:.2f} |")
    return "\n".join(lines) + "\n"


def plot(result: dict[str, Any], path: Path) -> None:
    """Env steps per second of every case, state and pixel cases side by side."""
    import matplotlib.pyplot as plt

    rows = [row for row in result["rows"] if "not_run" not in row]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    names = [row["case"] for row in rows]
    ax.barh(names, [row["steps_per_s"] for row in rows], color="tab:blue")
    ax.invert_yaxis()
    ax.set_xlabel("env steps per second (planned, after start-up)")
    ax.set_title(f"Collection on {result['machine']['device_name']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    args, result = run_benchmark(argv, parse_args, run, table)
    if args.out is not None:
        plot(result, args.out / "collection.png")


if __name__ == "__main__":
    main(sys.argv[1:])
