"""Train a PlaNet world model and plan in it with Grad+CEM (or CEM, Grad, TorchRL's planners).

    python -m pipelines.train --preset debug --run-dir runs/debug
    python -m pipelines.train --preset cpu --run-dir runs/cpu            # 8-20 min, one core
    python -m pipelines.train --preset cpu --run-dir runs/cpu --resume   # after a kill
    python -m pipelines.train --preset debug --run-dir runs/multi \
        --collector multisync --workers 2 --episodes-per-iteration 2     # 2 processes
    python -m pipelines.train --preset cpu --run-dir runs/offline \
        --offline runs/cpu/episodes --updates 2000                       # from MCAP logs

Writes ``RUN_DIR/config.json``, CSV logs under ``RUN_DIR/logs``, TensorBoard events under
``RUN_DIR/tensorboard`` (``--no-tensorboard`` to skip), rotated checkpoints under
``RUN_DIR/checkpoints`` and the replay buffer's memory-mapped storage under ``RUN_DIR/buffer``.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import sys
from pathlib import Path

from gradcem_torchrl.envs import KNOWN_TASKS
from gradcem_torchrl.logging.errors import EpisodeLogError
from gradcem_torchrl.planners.settings import add_planner_arguments, planner_from_args
from gradcem_torchrl.precision import PRECISIONS
from gradcem_torchrl.training import PRESETS, TrainConfig, train
from gradcem_torchrl.training.checkpointing import RESUME_SECTIONS
from gradcem_torchrl.training.config import COLLECTORS, config_from_dict
from gradcem_torchrl.training.inference import load_config
from gradcem_torchrl.training.layout import RunFolder
from gradcem_torchrl.training.loop import Trainer
from gradcem_torchrl.training.run import LAYOUT_FIELDS
from pipelines.cli_types import (
    OFF,
    keyword_value,
    non_negative_int,
    optional_float,
    positive_int,
    task_name,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="default: cpu; with --resume, the run's own configuration (a preset given must "
        "agree with it)",
    )
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue from the last checkpoint, with its configuration and the flags given "
        f"(its {', '.join(RESUME_SECTIONS)} settings and "
        f"{', '.join(f'{a}.{b}' for a, b in LAYOUT_FIELDS)} must stay as they are; the "
        "planner flags, --episodes, --device, --tensorboard and --record may change)",
    )
    parser.add_argument(
        "--task",
        type=task_name,
        metavar="TASK",
        help=f"override the preset's task: {', '.join(KNOWN_TASKS)}, any other DMC task "
        "(domain-task) or a Gymnasium id with continuous actions (e.g. "
        "MountainCarContinuous-v0)",
    )
    parser.add_argument("--pixels", action=argparse.BooleanOptionalAction, help="observe pixels")
    add_gymnasium_kwarg_argument(parser)
    parser.add_argument("--episodes", type=int, help="total episodes, seed episodes included")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--device", help="cpu, cuda, ... (default: CUDA when available)")
    parser.add_argument("--tensorboard", action=argparse.BooleanOptionalAction)
    parser.add_argument(
        "--record", action=argparse.BooleanOptionalAction, help="MCAP episode logs (default on)"
    )
    parser.add_argument(
        "--record-frames",
        action=argparse.BooleanOptionalAction,
        help="state-based runs: also render and log camera frames (to watch the episodes)",
    )
    parser.add_argument(
        "--updates-per-iteration",
        type=positive_int,
        help="world-model updates after each collected batch (optim.updates_per_iteration)",
    )
    parser.add_argument(
        "--update-precision",
        choices=PRECISIONS,
        help="the world-model updates' compute dtype (optim.precision; bfloat16: autocast)",
    )
    add_collection_arguments(parser)
    add_model_loss_arguments(parser)
    add_offline_arguments(parser)
    add_planner_arguments(parser)
    args = parser.parse_args(argv)
    _refuse_flags_of_the_other_mode(parser, args)
    return args


def _refuse_flags_of_the_other_mode(
    parser: argparse.ArgumentParser, args: argparse.Namespace
) -> None:
    """An offline flag given online, or a collection flag given offline: it would be ignored."""
    if args.record is False and args.record_frames:
        parser.error(
            "--record-frames records camera frames into the episode logs, which "
            "--no-record turns off"
        )
    if args.offline is None and (args.updates is not None or args.checkpoint_every is not None):
        parser.error("--updates and --checkpoint-every apply to --offline training only")
    if args.offline is not None:
        online = [flag for flag, dest in ONLINE_ONLY.items() if getattr(args, dest) is not None]
        if online:
            parser.error(
                f"{', '.join(online)} applies to online training only; an --offline run "
                "collects nothing and counts --updates"
            )


def add_gymnasium_kwarg_argument(parser: argparse.ArgumentParser) -> None:
    """``--gymnasium-kwarg NAME=VALUE`` (repeatable): ``EnvConfig.gymnasium_kwargs``."""
    parser.add_argument(
        "--gymnasium-kwarg",
        dest="gymnasium_kwargs",
        type=keyword_value,
        action="append",
        metavar="NAME=VALUE",
        help="a gymnasium.make argument of a Gymnasium task (repeatable; VALUE read as JSON), "
        "e.g. terminate_when_unhealthy=false for fixed-length Hopper-v5 episodes",
    )


ONLINE_ONLY = {
    "--episodes": "episodes",
    "--updates-per-iteration": "updates_per_iteration",
    "--collector": "collector",
    "--workers": "workers",
    "--envs-per-worker": "envs_per_worker",
    "--episodes-per-iteration": "episodes_per_iteration",
    "--record/--no-record": "record",
    "--record-frames": "record_frames",
}
"""The flags of collection, which an ``--offline`` run (no env stepped) would ignore."""


OFFLINE_UPDATES = 1000
OFFLINE_CHECKPOINT_EVERY = 250


def add_offline_arguments(parser: argparse.ArgumentParser) -> None:
    """``--offline``, ``--updates``, ``--checkpoint-every``: training from logged episodes."""
    parser.add_argument(
        "--offline",
        type=Path,
        help="train from these MCAP episode logs (every file under the folder: a run's "
        "RUN/episodes holds its evaluation episodes too)",
    )
    parser.add_argument(
        "--updates", type=positive_int, help=f"offline: total updates (default {OFFLINE_UPDATES})"
    )
    parser.add_argument(
        "--checkpoint-every",
        type=non_negative_int,
        help=f"offline: updates between checkpoints (default {OFFLINE_CHECKPOINT_EVERY}; 0: at "
        "the end only)",
    )


def add_collection_arguments(parser: argparse.ArgumentParser) -> None:
    """``--collector``, ``--workers``, ``--envs-per-worker``, ``--episodes-per-iteration``:
    the :class:`~gradcem_torchrl.training.CollectConfig` fields of the same names."""
    group = parser.add_argument_group("collection")
    group.add_argument("--collector", choices=COLLECTORS, help="default: single (one process)")
    group.add_argument("--workers", type=positive_int, help="collection processes or Ray actors")
    group.add_argument(
        "--envs-per-worker", type=positive_int, help="envs each worker plans for in one call"
    )
    group.add_argument(
        "--episodes-per-iteration",
        type=positive_int,
        help="episodes per collected batch (a multiple of the envs that fill it)",
    )


_COLLECT_FLAGS = ("collector", "workers", "envs_per_worker", "episodes_per_iteration")


def add_model_loss_arguments(parser: argparse.ArgumentParser) -> None:
    """``--kl-balance``, ``--free-nats``, ``--reward-weight``: the
    :class:`~gradcem_torchrl.world_model.WorldModelConfig` loss fields of the same names
    (checked there: a value out of range is a ``train: error``)."""
    group = parser.add_argument_group("world-model loss")
    group.add_argument(
        "--kl-balance",
        type=optional_float,
        help="DreamerV2's KL balancing with this weight on the prior's term, in (0, 1), or "
        "none: PlaNet's KL (default: the preset's)",
    )
    group.add_argument("--free-nats", type=float, help="KL per step not penalised (PlaNet: 3)")
    group.add_argument(
        "--reward-weight", type=float, help="weight of the reward-prediction term (PlaNet: 1)"
    )


_MODEL_LOSS_FLAGS = ("kl_balance", "free_nats", "reward_weight")


def build_config(preset: TrainConfig, args: argparse.Namespace) -> TrainConfig:
    """The preset with the command line's overrides (a new frozen config)."""
    kwargs = tuple(args.gymnasium_kwargs) if args.gymnasium_kwargs is not None else None
    env_changes = {"task": args.task, "from_pixels": args.pixels, "gymnasium_kwargs": kwargs}
    env = dataclasses.replace(preset.env, **{k: v for k, v in env_changes.items() if v is not None})
    planner = planner_from_args(preset.planner, args)
    collect_changes = {k: getattr(args, k) for k in _COLLECT_FLAGS if getattr(args, k) is not None}
    if args.episodes is not None:
        collect_changes["total_episodes"] = args.episodes
    collect = dataclasses.replace(preset.collect, **collect_changes)
    optim_changes = {
        "precision": args.update_precision,
        "updates_per_iteration": args.updates_per_iteration,
    }
    optim = dataclasses.replace(
        preset.optim, **{k: v for k, v in optim_changes.items() if v is not None}
    )
    model_changes = {k: getattr(args, k) for k in _MODEL_LOSS_FLAGS if getattr(args, k) is not None}
    if model_changes.get("kl_balance") == OFF:
        model_changes["kl_balance"] = None
    model = dataclasses.replace(preset.model, **model_changes)
    log = preset.log
    if args.tensorboard is not None:
        log = dataclasses.replace(log, tensorboard=args.tensorboard)
    overrides = {k: getattr(args, k) for k in ("seed", "device") if getattr(args, k) is not None}
    record = {"enabled": args.record, "render_frames": args.record_frames}
    if any(value is not None for value in record.values()):
        changes = {k: v for k, v in record.items() if v is not None}
        overrides["record"] = dataclasses.replace(preset.record, **changes)
    return dataclasses.replace(
        preset,
        env=env,
        model=model,
        planner=planner,
        collect=collect,
        optim=optim,
        log=log,
        **overrides,
    )


def resolve_config(args: argparse.Namespace) -> TrainConfig:
    """The run's configuration: the preset's with the flags given, or, resuming a run (online
    or offline), the run's own with the flags given (a flag not given again keeps the run's
    value, not the preset's): its last checkpoint's, or, for a run stopped before its first
    checkpoint, its ``config.json``.

    Raises:
        ValueError: a ``--preset`` given on resume whose configuration (with the flags) a
            resumed run could not continue (:data:`RESUME_SECTIONS` differ), or a run's
            ``config.json`` that cannot be read.
    """
    preset = PRESETS[args.preset or "cpu"]
    folder = RunFolder(args.run_dir)
    saved = _saved_config(folder, preset_given=args.preset is not None) if args.resume else None
    if saved is None:
        return build_config(preset, args)
    config = build_config(saved, args)
    if args.preset is not None:
        asked = build_config(preset, args).to_dict()
        saved = config.to_dict()
        differing = [k for k in RESUME_SECTIONS if asked[k] != saved[k]]
        if differing:
            raise ValueError(
                f"--preset {args.preset} differs from the run in {args.run_dir} in: "
                f"{', '.join(differing)} (with the flags given); resume without --preset to "
                "continue the run with its own configuration."
            )
    return config


def _saved_config(folder: RunFolder, *, preset_given: bool) -> TrainConfig | None:
    """The configuration a run in ``folder`` goes on with: its last checkpoint's, else its
    ``config.json`` (a run stopped before its first checkpoint), else ``None`` (no run, or
    a ``config.json`` that cannot be read while ``--preset`` says what to start afresh)."""
    if folder.has_complete_checkpoint():
        return load_config(folder.root)
    if not folder.config_file.is_file():
        return None
    try:
        return config_from_dict(json.loads(folder.config_file.read_text()))
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, ValueError) as error:
        if preset_given:  # no checkpoint: the run starts afresh from the preset and flags
            return None
        raise ValueError(
            f"{folder.config_file} cannot be read as a run's configuration ({error}): the "
            "run has no checkpoint, so --resume starts it afresh; give --preset and the "
            "run's flags to say with what, or start the run in another folder."
        ) from None


REFUSALS = (ValueError, KeyError, OSError, ImportError, EpisodeLogError)
"""What the pipelines raise for a run that cannot start as asked (a folder, a checkpoint,
logs or flags that do not fit): reported as ``train: error: ...`` when raised outside the
training loop (before it starts, or in the last writes after it ends, such as
``state.json``); the same errors from inside the loop keep their traceback."""


def _raised_outside_the_loop(error: BaseException) -> bool:
    """No frame of the error's traceback is the training loop's: a method of
    :class:`Trainer` (online, :meth:`Trainer.run`; offline, :meth:`Trainer.update`)."""
    loop_file = inspect.getsourcefile(Trainer)
    frame = error.__traceback__
    while frame is not None:
        if frame.tb_frame.f_code.co_filename == loop_file:
            return False
        frame = frame.tb_next
    return True


def run(config: TrainConfig, args: argparse.Namespace) -> Trainer:
    """Online training, or offline from ``--offline`` logs."""
    if args.offline is None:
        return train(config, args.run_dir, resume=args.resume)
    from gradcem_torchrl.training.offline import train_offline  # reads MCAP logs: [logs]

    return train_offline(
        config,
        args.offline,
        args.run_dir,
        updates=OFFLINE_UPDATES if args.updates is None else args.updates,
        checkpoint_every=(
            OFFLINE_CHECKPOINT_EVERY if args.checkpoint_every is None else args.checkpoint_every
        ),
        resume=args.resume,
    )


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    run_dir = args.run_dir
    try:  # refusals outside the loop: a message, not a traceback
        trainer = run(resolve_config(args), args)
    except REFUSALS as error:
        if not _raised_outside_the_loop(error):
            raise
        said = error.args[0] if isinstance(error, KeyError) and error.args else error
        raise SystemExit(f"train: error: {said}") from None
    state = trainer.state
    print(f"done: {state.episodes} episodes, {state.frames} frames, {state.updates} updates")
    print(f"run folder: {run_dir}")


if __name__ == "__main__":
    main(sys.argv[1:])
