"""Training benchmark: where the time of an episode goes, per preset, measured on real runs.

    python -m pipelines.bench_training --presets debug cpu --episodes 4 --out runs/bench-train
    python -m pipelines.bench_training --presets pixels-cpu --episodes 3 --updates-per-iteration 10

Each preset is trained from scratch for ``--episodes`` episodes (``--seed-episodes`` of them
random, the others planned), evaluated once at the end and checkpointed on its own schedule,
with ``--updates-per-iteration`` updates per episode (default: the preset's). The table
gives the seconds a run spends before and after its loop (setup: the run folder, agent,
envs and collector built), then, per episode, the seconds spent in the environment (stepping,
rendering, and the collector, buffer and logging around it), planning (the policy's call),
world-model updates, MCAP recording, checkpointing and evaluation, and the cost of one call
of each; the total is per episode, setup left out. Names the device the runs trained on (the
CPU or GPU) and the thread count; asserts nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path
from typing import Any

import torch

from gradcem_torchrl.benchmarks.timing import device_label, machine_info
from gradcem_torchrl.benchmarks.training import PHASES, bench_config, measure_training
from gradcem_torchrl.training import PRESETS
from gradcem_torchrl.training.builders import resolve_device
from pipelines.cli_types import device_name, non_negative_int, out_folder, positive_int
from pipelines.outputs import write_results

_UNIT = {"env": "step", "plan": "call", "update": "update", "record": "step"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", choices=sorted(PRESETS), default=["debug"])
    parser.add_argument("--episodes", type=positive_int, default=4, help="episodes per preset")
    parser.add_argument("--seed-episodes", type=int, default=1, help="random episodes first")
    parser.add_argument(
        "--updates-per-iteration",
        dest="updates_per_iteration",
        type=non_negative_int,
        help="updates per episode, as train's flag (default: the preset's); 0, which train "
        "refuses, times a run without updates",
    )
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    parser.add_argument("--device", type=device_name, help="cpu, cuda, ... (default: the preset's)")
    parser.add_argument("--out", type=out_folder, help="write results.json and table.md here")
    args = parser.parse_args(argv)
    if not 1 <= args.seed_episodes < args.episodes:
        parser.error("need 1 <= --seed-episodes < --episodes (some episodes must plan)")
    return args


def run_preset(name: str, args: argparse.Namespace, root: Path) -> dict[str, Any]:
    config = bench_config(PRESETS[name], episodes=args.episodes, seed_episodes=args.seed_episodes)
    if args.updates_per_iteration is not None:
        optim = dataclasses.replace(config.optim, updates_per_iteration=args.updates_per_iteration)
        config = dataclasses.replace(config, optim=optim)
    if args.device is not None:
        config = dataclasses.replace(config, device=args.device)
    print(f"[{name}] {args.episodes} episodes ...", flush=True)
    result = measure_training(config, root / name)
    return {"preset": name, "updates_per_episode": config.optim.updates_per_iteration, **result}


def table(rows: list[dict[str, Any]]) -> str:
    """Seconds per episode by phase, and ms per call (per step for env and recording)."""
    phases = [p for p in PHASES if p != "setup"]
    head = "| preset | episodes | updates/ep | setup (once) | " + " | ".join(phases)
    lines = [head + " | total per episode |", "|" + "---|" * (len(phases) + 5)]
    for row in rows:
        seconds, episodes = row["seconds"], row["episodes"]
        cells = [f"{seconds[p] / episodes:.2f} s ({_per_call(row, p)})" for p in phases]
        lines.append(
            f"| {row['preset']} | {episodes} | {row['updates_per_episode']} | "
            f"{seconds['setup']:.2f} s | "
            + " | ".join(cells)
            + f" | {(row['wall_s'] - seconds['setup']) / episodes:.2f} s |"
        )
    return "\n".join(lines)


def _per_call(row: dict[str, Any], phase: str) -> str:
    counts = {"env": row["frames"], "record": row["frames"], "update": row["updates"]}
    calls = counts.get(phase, row["calls"].get(phase, 0))
    if not calls:
        return "none"
    return f"{1000 * row['seconds'][phase] / calls:.1f} ms/{_UNIT.get(phase, 'call')}"


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    info = machine_info(resolve_device(args.device))  # the presets' None: CUDA where present
    with tempfile.TemporaryDirectory() as scratch:
        rows = [run_preset(name, args, Path(scratch)) for name in args.presets]
    text = table(rows)
    print(f"\n{device_label(info)}, torch {torch.__version__}, {args.threads} thread(s)\n")
    print(text)
    write_results(args.out, {"machine": info, "rows": rows}, text + "\n")
    return rows


if __name__ == "__main__":
    main()
