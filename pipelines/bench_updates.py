"""Update benchmark: ms per world-model update of each preset's model, float32 and bf16,
ours against TorchRL's layout of the same pixel networks, in one process.

    python -m pipelines.bench_updates --presets pixels-cpu cpu --out docs/results/updates
    python -m pipelines.bench_updates --presets pixels-cpu --dtypes bfloat16 --repeats 3

An update is the trainer's: the PlaNet loss on a synthetic replay sample of the preset's
shape (``batch_sequences × sequence_length``), under autocast for bf16, backward, Adam.
"TorchRL layout" is the same model and weights with the pixel encoder and decoder as
TorchRL builds them (NCHW weights, the decoder's first ``1×1``-input layer a transposed
convolution); the two are timed round by round, interleaved. Names the CPU, its bf16
matrix units and the thread count; asserts nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Any

import torch

from gradcem_torchrl.benchmarks.timing import device_label, machine_info
from gradcem_torchrl.benchmarks.updates import measure_updates
from gradcem_torchrl.precision import has_fast_bfloat16
from gradcem_torchrl.training import PRESETS, build_agent
from gradcem_torchrl.training.builders import resolve_device
from pipelines.cli_types import device_name, out_folder, positive_int
from pipelines.outputs import run_benchmark

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", choices=sorted(PRESETS), default=["pixels-cpu"])
    parser.add_argument("--dtypes", nargs="+", choices=sorted(DTYPES), default=list(DTYPES))
    parser.add_argument("--repeats", type=positive_int, default=5, help="timed rounds (median)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    parser.add_argument("--device", type=device_name, help="cpu, cuda, ... (default: the preset's)")
    parser.add_argument("--out", type=out_folder, help="write results.json and table.md here")
    return parser.parse_args(argv)


def run(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    rows = []
    for name in args.presets:
        config = PRESETS[name]
        if args.device is not None:
            config = dataclasses.replace(config, device=args.device)
        print(f"[{name}] ...", flush=True)
        model = build_agent(config).model
        for row in measure_updates(
            config, model, dtypes=[DTYPES[d] for d in args.dtypes], repeats=args.repeats
        ):
            rows.append({"preset": name, **row})
            print(f"  {rows[-1]}", flush=True)
    device = resolve_device(args.device if args.device is not None else config.device)
    machine = machine_info(device)
    machine["fast_bfloat16"] = has_fast_bfloat16(device)
    machine["command"] = "python -m pipelines.bench_updates " + " ".join(sys.argv[1:])
    return {"machine": machine, "rows": rows}


def table(result: dict[str, Any]) -> str:
    machine = result["machine"]
    units = "with" if machine["fast_bfloat16"] else "without"
    lines = [
        f"Measured on {device_label(machine)} ({machine['device']}, {units} bf16 matrix "
        f"units), torch {machine['torch']} with {machine['torch_threads']} thread(s), torchrl "
        f"{machine['torchrl']}; command: `{machine['command']}`.",
        "",
        "| preset | dtype | ours, ms per update | TorchRL layout | × TorchRL layout |",
        "|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        lines.append(
            f"| {row['preset']} | {row['dtype']} | {row['ours_ms']:.0f} | "
            f"{row['torchrl_layout_ms']:.0f} | {row['ratio']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    run_benchmark(argv, parse_args, run, table)


if __name__ == "__main__":
    main(sys.argv[1:])
