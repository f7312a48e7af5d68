"""Receding-horizon control on a trained model: real return against planning time per action.

    python -m pipelines.bench_control checkpoints/cartpole-swingup --out runs/control \\
        --specs cem gradcem gradcem@authors "gradcem:num_candidates=60,top_k=6" --episodes 10

Evaluates each planner spec (``NAME[@SETTINGS][:FIELD=VALUE,...]``, see
:mod:`gradcem_torchrl.benchmarks.control`) for ``--episodes`` deterministic episodes, two
one-thread processes at once, caching each result under ``OUT/runs`` (rerun the command
after an interruption), then times every spec's planning call in this one process against
the first spec. Writes ``OUT/control.json``, ``OUT/control.md`` (also printed) and
``OUT/control.png`` (return against time) and ``OUT/prediction.png`` (predicted against
real H-step returns, step by step).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tqdm import tqdm

from gradcem_torchrl.benchmarks.control import parse_control_spec, run_episodes, time_specs
from gradcem_torchrl.benchmarks.control_report import (
    control_rows,
    control_table,
    plot_control,
    plot_prediction,
)
from gradcem_torchrl.benchmarks.timing import device_label, machine_info
from pipelines.cli_types import (
    device_name,
    non_negative_int,
    out_folder,
    positive_int,
    seed_value,
)

DEFAULT_SPECS = ("cem", "gradcem", "gradcem@authors", "gradcem@paper", "cem:warm_start=true")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--out", type=out_folder, required=True)
    parser.add_argument(
        "--specs",
        nargs="+",
        default=list(DEFAULT_SPECS),
        help="planner specs; the first is the timing baseline",
    )
    parser.add_argument("--episodes", type=positive_int, default=10)
    parser.add_argument("--seed", type=seed_value, default=12345, help="seed of the evaluation env")
    parser.add_argument("--jobs", type=positive_int, default=2, help="evaluations at once")
    parser.add_argument(
        "--device", type=device_name, default="cpu", help="where the model plans (default: cpu)"
    )
    parser.add_argument(
        "--timing-repeats",
        type=non_negative_int,
        default=5,
        help="rounds of the one-process timing (0: skip it)",
    )
    args = parser.parse_args(argv)
    try:
        args.specs = [parse_control_spec(text) for text in args.specs]
    except ValueError as error:
        parser.error(str(error))
    return args


def main(argv: list[str] | None = None) -> list[dict]:
    args = parse_args(argv)
    # Found once: the episodes and the timing use it, if the run saves another meanwhile.
    checkpoint = _checked_checkpoint(args)
    with tqdm(total=len(args.specs), unit="spec", desc="episodes") as bar:

        def on_result(spec, result, cached) -> None:
            bar.set_postfix_str(f"{spec.text}: {result['return_mean']:.1f}")
            bar.update()

        try:
            results = run_episodes(
                args.checkpoint,
                args.specs,
                args.out,
                episodes=args.episodes,
                seed=args.seed,
                jobs=args.jobs,
                device=args.device,
                on_result=on_result,
                resolved=checkpoint,
            )
        except ValueError as error:  # cached results of other settings: nothing evaluated
            raise SystemExit(f"bench_control: error: {error}") from None
    timing = None
    if args.timing_repeats:
        timing = time_specs(
            checkpoint, args.specs, repeats=args.timing_repeats, seed=args.seed, device=args.device
        )
    rows = control_rows(args.specs, results, timing)
    table = control_table(rows)
    document = {
        # The episodes' processes and the timing run on one thread, whatever this one has.
        "machine": {**machine_info(args.device), "torch_threads": 1},
        "checkpoint": str(args.checkpoint),
        "episodes": args.episodes,
        "seed": args.seed,
        "rows": rows,
    }
    (args.out / "control.json").write_text(json.dumps(document, indent=2))
    (args.out / "control.md").write_text(table + "\n")
    plot_control(rows, args.out / "control.png")
    plot_prediction(args.specs, results, args.out / "prediction.png")
    print(f"{device_label(document['machine'])}, 1 thread, {args.episodes} episodes per spec")
    print(table)
    return rows


def _checked_checkpoint(args: argparse.Namespace) -> Path:
    """The checkpoint ``--checkpoint`` stands for; refuses, before the first episode, one
    that is not there and a spec its planner configuration refuses (each spec used to fail
    only when its turn came)."""
    from gradcem_torchrl.training.inference import find_checkpoint, load_config

    try:
        checkpoint = find_checkpoint(args.checkpoint)
        config = load_config(checkpoint)
        for spec in args.specs:
            try:
                spec.planner_config(config.planner)
            except ValueError as error:
                raise ValueError(f"spec {spec.text!r}: {error}") from None
    except (FileNotFoundError, ValueError) as error:
        raise SystemExit(f"bench_control: error: {error}") from None
    return checkpoint


if __name__ == "__main__":
    main(sys.argv[1:])
