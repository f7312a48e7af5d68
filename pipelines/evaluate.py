"""Evaluate a trained checkpoint: K deterministic episodes with a chosen planner and budget.

    python -m pipelines.evaluate checkpoints/cartpole-swingup --planner gradcem --episodes 5
    python -m pipelines.evaluate runs/cpu --planner cem --num-candidates 1000 --frames strip.png

Prints the mean ± std return and the planning time per action; ``--frames`` saves a frame
strip (``.png``) or an animation (``.gif``) of the first episode.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from gradcem_torchrl.planners.settings import add_planner_arguments, planner_from_args
from gradcem_torchrl.training import evaluate
from gradcem_torchrl.training.builders import build_env, episode_steps
from gradcem_torchrl.training.config import TrainConfig
from gradcem_torchrl.training.evaluation import EpisodeCallback
from gradcem_torchrl.training.inference import find_checkpoint, load_agent, load_config
from gradcem_torchrl.training.prediction import PredictionReport, prediction_report
from pipelines.cli_types import out_file, positive_int


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "checkpoint", type=Path, help="run folder, checkpoints folder or checkpoint"
    )
    add_planner_arguments(parser)
    parser.add_argument("--episodes", type=positive_int, default=5)
    parser.add_argument("--seed", type=int, default=12345, help="seed of the evaluation env")
    parser.add_argument("--frames", type=out_file, help="save frames of episode 1 (.png or .gif)")
    parser.add_argument("--json", type=out_file, help="also write the figures to this file")
    parser.add_argument("--device")
    args = parser.parse_args(argv)
    if args.frames is not None and args.frames.suffix.lower() not in FRAME_SUFFIXES:
        parser.error(f"--frames {args.frames}: choose a .png (frame strip) or .gif (animation)")
    return args


def _warn_seen_start_states(seed: int, config: TrainConfig) -> None:
    """Warns when the evaluation env's seed is one the run's own envs had (every worker's
    and every env's of a batch, :func:`~gradcem_torchrl.training.collection.collection_seeds`):
    its episodes then start where the run's collected (or evaluated) ones did."""
    from gradcem_torchrl.training.collection import collection_seeds
    from gradcem_torchrl.training.run import EVAL_SEED_OFFSET  # the training run's module

    seen = dict.fromkeys(collection_seeds(config), "collected")
    seen[config.seed + EVAL_SEED_OFFSET] = "evaluated during training"
    if seed in seen:
        print(
            f"evaluate: warning: --seed {seed} is the seed of the episodes the run "
            f"{seen[seed]}: these episodes start from the same states. Give another --seed "
            "for unseen ones.",
            file=sys.stderr,
        )


FRAME_SUFFIXES = (".png", ".gif")
"""What ``--frames`` writes (:func:`~gradcem_torchrl.logging.views.save_frames`)."""


def main(argv: list[str] | None = None) -> dict[str, float]:
    args = parse_args(argv)
    try:  # what the flags or the checkpoint make impossible: a message, not a traceback
        source = find_checkpoint(args.checkpoint)
        config = load_config(source)
        planner = planner_from_args(config.planner, args)
        config, agent = load_agent(source, planner=planner, device=args.device, config=config)
        pixels = config.env.from_pixels or args.frames is not None  # frames need rendering
        env_config = dataclasses.replace(config.env, from_pixels=pixels)
        env = build_env(env_config, agent.policy, seed=args.seed)
    except (ValueError, FileNotFoundError) as error:
        raise SystemExit(f"evaluate: error: {error}") from None
    _warn_seen_start_states(args.seed, config)
    torch.manual_seed(args.seed)
    metrics, rollouts = evaluate(
        agent.policy,
        env,
        episodes=args.episodes,
        max_steps=episode_steps(config.env),
        on_episode=_print_episode(args.episodes),
    )
    elites = "" if planner.name == "grad" else f", K={planner.top_k}"  # Grad has none
    print(
        f"{planner.name} (H={planner.planning_horizon}, T={planner.optim_steps}, "
        f"G={planner.num_candidates}{elites}) on {config.env.task}, {args.episodes} episodes: "
        f"return {metrics['return_mean']:.1f} ± {metrics['return_std']:.1f}, "
        f"planning {metrics['planning_ms']:.1f} ms per action"
    )
    result = {
        **metrics,
        "returns": [float(rollout["next", "reward"].sum()) for rollout in rollouts],
        "planner": dataclasses.asdict(planner),
        "checkpoint": str(source),
    }
    if ("planner", "return") in rollouts[0].keys(True):
        result.update(_prediction(rollouts, planner.planning_horizon))
    if args.json is not None:  # first: the figures are what the episodes cost
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(_strict(result), indent=2, allow_nan=False))
    if args.frames is not None:
        from gradcem_torchrl.logging.views import save_frames

        save_frames(rollouts[0], args.frames)
        print(f"wrote {args.frames}")
    return result


def _print_episode(episodes: int) -> EpisodeCallback:
    """Progress of a long evaluation: a line per episode as it ends."""

    def progress(index: int, rollout: TensorDictBase, seconds: float) -> None:
        reward = float(rollout["next", "reward"].sum())
        print(
            f"episode {index + 1}/{episodes}: return {reward:.1f} "
            f"({rollout.numel()} steps, {seconds:.0f} s)",
            flush=True,
        )

    return progress


def _prediction(rollouts: list[TensorDictBase], horizon: int) -> dict[str, Any]:
    """The planner's predicted ``horizon``-step returns against the real ones (printed), for
    the JSON: merged and per episode."""
    reports = [prediction_report(rollout, horizon) for rollout in rollouts]
    prediction = PredictionReport.merge(reports).summary()
    if prediction["steps"]:
        print(
            f"predicted {horizon}-step return {prediction['predicted_mean']:.1f}, real "
            f"{prediction['realized_mean']:.1f} (gap {prediction['gap_mean']:+.1f}) over "
            f"{prediction['steps']} steps"
        )
    else:
        print(
            f"no predicted return compared: the episodes ({rollouts[0].numel()} steps) are "
            f"shorter than the {horizon}-step horizon"
        )
    return {
        "prediction": prediction,
        "prediction_per_episode": [report.to_dict() for report in reports],
    }


def _strict(value: Any) -> Any:
    """``value`` for strict JSON: non-finite floats (nothing measured) as ``null``."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _strict(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_strict(item) for item in value]
    return value


if __name__ == "__main__":
    main(sys.argv[1:])
