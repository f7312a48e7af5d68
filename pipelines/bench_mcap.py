"""Benchmark of the MCAP episode logs: write and read speed, bytes per step, and the overhead
of recording a simulated collection loop (measured in the same process).

    python -m pipelines.bench_mcap                                   # 3 episodes of 1000 steps
    python -m pipelines.bench_mcap --steps 20 --episodes 1 --overhead-steps 20   # CI-sized
    python -m pipelines.bench_mcap --compression lz4     # faster chunks, 2.6-3.3x the bytes

Episodes hold 64×64 RGB frames of a synthetic rendered scene (:class:`SceneRenderer`, with a
panning ``tracking`` camera and a fixed ``static`` one, see
:mod:`gradcem_torchrl.benchmarks.mcap`), a 5-D observation, a 1-D action,
reward, done flags and the planner's diagnostics (12-step plan, return, 5 iterations).
Writing goes through :class:`CollectorRecorder` in collector batches; the overhead run is a
TorchRL ``Collector`` with a stand-in CEM planning load over a small MLP model on a
rendering environment, without recording, recording each returned batch, and recording
every step inside the env (:class:`RecordSteps`, the pipelines' path). Speeds are given in wall
time and per CPU second (the latter is robust to other processes on a shared machine).
Targets on a 2-core machine: write ≥ 3000 steps/s, read ≥ 2500 steps/s, ≤ 2.5 MB per 1000
steps, recording overhead ≤ 5 %. Prints the figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from gradcem_torchrl.benchmarks.mcap import (
    SCENES,
    bench_overhead,
    bench_read,
    bench_step_write,
    bench_write,
    make_episode,
)
from gradcem_torchrl.benchmarks.timing import machine_info
from pipelines.cli_types import non_negative_int, out_folder, positive_int


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=positive_int, default=1000, help="steps per episode")
    parser.add_argument(
        "--episodes", type=positive_int, default=3, help="episodes written and read"
    )
    parser.add_argument(
        "--batch", type=positive_int, default=100, help="collector frames per batch"
    )
    parser.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES))
    parser.add_argument("--overhead-steps", type=non_negative_int, default=1000, help="0: skip")
    parser.add_argument("--repeats", type=positive_int, default=3, help="overhead runs, each way")
    parser.add_argument(
        "--compression",
        choices=("zstd", "lz4", "none"),
        default="zstd",
        help="chunk compression (RecorderConfig.compression; the recorder's default: zstd)",
    )
    parser.add_argument("--out", type=out_folder, help="keep the files here (default: a temp dir)")
    return parser.parse_args(argv)


def bench_scene(
    scene: str, root: Path, steps: int, episodes: int, batch: int, compression: str
) -> dict:
    """Write (collector batches, and one step at a time), read back, and size, for a scene;
    after one untimed write and read of the scene, so that the first scene timed does not
    carry the one-off costs (imports, caches, the first files)."""
    episode = make_episode(steps, scene)
    with tempfile.TemporaryDirectory() as warm:
        bench_read(bench_write(episode, Path(warm), 1, batch, compression)["files"], episode)
    written = bench_write(episode, root / scene, episodes, batch, compression)
    read = bench_read(written["files"], episode)
    one = bench_step_write(episode, root / scene, compression)
    n = written["steps"]
    return {
        "write_steps_per_s": n / written["timer"].wall,
        "write_steps_per_cpu_s": n / written["timer"].cpu,
        "write_single_steps_per_s": steps / one.wall,
        "read_steps_per_s": n / read.wall,
        "read_steps_per_cpu_s": n / read.cpu,
        "bytes_per_step": written["bytes"] / n,
        "mb_per_1000_steps": written["bytes"] / n * 1000 / 1e6,
    }


def main(argv: list[str] | None = None) -> dict:
    """Runs the benchmark and prints its figures; returns them."""
    args = parse_args(argv)
    if args.out is not None and args.out.is_dir() and any(args.out.iterdir()):
        # episode logs are never overwritten: a second run would fail partway through
        raise SystemExit(f"bench_mcap: error: --out {args.out} is not empty: give a new folder")
    # The collection-overhead runs take one thread (bench_overhead), the rest this process's.
    results: dict = {"machine": {**machine_info("cpu"), "overhead_threads": 1}}
    machine = results["machine"]
    print(
        f"{machine['device_name']} ({machine['cpu_count']} cores), torch {machine['torch']}, "
        f"{machine['torch_threads']} thread(s), the collection overhead on 1"
    )
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        for scene in args.scenes:
            r = results[scene] = bench_scene(
                scene, root, args.steps, args.episodes, args.batch, args.compression
            )
            print(
                f"[{scene}, {args.compression}] {args.episodes} × {args.steps} steps: "
                f"write {r['write_steps_per_s']:.0f} steps/s ({r['write_steps_per_cpu_s']:.0f} per "
                f"CPU second; batches of {args.batch}; {r['write_single_steps_per_s']:.0f} steps/s "
                f"one step at a time), read {r['read_steps_per_s']:.0f} steps/s "
                f"({r['read_steps_per_cpu_s']:.0f} per CPU second), {r['bytes_per_step']:.0f} "
                f"bytes/step = {r['mb_per_1000_steps']:.2f} MB/1000 steps"
            )
        if args.overhead_steps:
            scene = args.scenes[0]
            o = results["overhead"] = bench_overhead(
                args.overhead_steps,
                root / "overhead",
                scene,
                args.repeats,
                args.batch,
                args.compression,
            )
            print(
                f"[overhead, {scene}, {args.compression}] collection of {o['steps']} steps "
                "(CEM planner + rendering, "
                f"{1e3 * o['cpu_off'] / o['steps']:.2f} CPU ms/step): {o['cpu_off']:.2f} CPU s "
                f"without recording, {o['cpu_on']:.2f} with: {100 * o['overhead_cpu']:+.1f} % "
                f"({100 * o['overhead_wall']:+.1f} % in wall time) recording each returned "
                f"batch, {o['step_cpu_on']:.2f} / {100 * o['step_overhead_cpu']:+.1f} % "
                f"({100 * o['step_overhead_wall']:+.1f} % wall) recording every step in the env "
                f"(RecordSteps, the pipelines' path); time inside the recorder: "
                f"{100 * o['recording_share']:.1f} % of the rest (CPU, batches), "
                f"{100 * o['step_recording_share']:.1f} % (wall, every step)"
            )
    return results


if __name__ == "__main__":
    main()
