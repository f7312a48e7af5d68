"""Checkpoint benchmark: a run's save with its replay buffer, TorchRL's storage checkpointer
(the whole capacity) against the runs' own (the steps written), in one process.

    python -m pipelines.bench_checkpoint --preset pixels-cpu --steps 375 17500

A save is the run's (:class:`~gradcem_torchrl.training.RunCheckpointer`: model, optimiser,
RNG, counters and the RAM buffer, its files synced and hashed), of synthetic steps of the
preset's shape; the two are saved round by round, interleaved. Prints the CPU, the thread
count, the best of ``--repeats`` saves and a checkpoint's size; asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import torch

from gradcem_torchrl.benchmarks.checkpoints import measure_checkpoints
from gradcem_torchrl.benchmarks.timing import machine_info
from gradcem_torchrl.training import PRESETS
from pipelines.cli_types import out_folder, positive_int
from pipelines.outputs import run_benchmark


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="pixels-cpu")
    parser.add_argument(
        "--steps",
        nargs="+",
        type=positive_int,
        default=[375, 17500],
        help="steps written to the buffer when it is saved, one case each (at most the "
        "preset's replay capacity)",
    )
    parser.add_argument("--repeats", type=positive_int, default=2, help="saves per case (best)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    parser.add_argument("--out", type=out_folder, help="write results.json and table.md here")
    args = parser.parse_args(argv)
    capacity = PRESETS[args.preset].replay.capacity
    if max(args.steps) > capacity:
        parser.error(f"--steps {max(args.steps)} is past {args.preset}'s capacity ({capacity})")
    return args


def run(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    config = PRESETS[args.preset]
    rows = measure_checkpoints(config, args.steps, repeats=args.repeats)
    machine = machine_info("cpu")
    machine["command"] = "python -m pipelines.bench_checkpoint " + " ".join(sys.argv[1:])
    return {"machine": machine, "preset": args.preset, "rows": rows}


def table(result: dict[str, Any]) -> str:
    machine = result["machine"]
    lines = [
        f"Measured on {machine['device_name']}, torch {machine['torch']} with "
        f"{machine['torch_threads']} thread(s), torchrl {machine['torchrl']}; preset "
        f"`{result['preset']}`; command: `{machine['command']}`.",
        "",
        "| steps written / capacity | TorchRL's checkpointer: save, size | written steps: "
        "save, size | × TorchRL: time, size |",
        "|---|---|---|---|",
    ]
    for row in result["rows"]:
        lines.append(
            f"| {row['steps']} / {row['capacity']} | {row['torchrl_s']:.2f} s, "
            f"{row['torchrl_mb']:.1f} MB | {row['written_s']:.2f} s, {row['written_mb']:.1f} MB "
            f"| {row['time_ratio']:.3f}, {row['size_ratio']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    run_benchmark(argv, parse_args, run, table)


if __name__ == "__main__":
    main(sys.argv[1:])
