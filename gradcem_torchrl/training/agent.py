"""The agent a run trains and plans with, and the loop schedule of a run, from its config.

Used by online training (:mod:`~gradcem_torchrl.training.run`), offline training and
inference alike.
"""

from __future__ import annotations

from dataclasses import dataclass

from gradcem_torchrl.training import builders
from gradcem_torchrl.training.config import TrainConfig
from gradcem_torchrl.training.loop import LoopSettings
from gradcem_torchrl.world_model import PlaNetPolicy, PlaNetWorldModel

__all__ = ["Agent", "build_agent", "loop_settings"]


@dataclass
class Agent:
    """A world model with its planner and acting policy, for a given real environment."""

    model: PlaNetWorldModel
    policy: PlaNetPolicy


def build_agent(config: TrainConfig, *, exploration_noise: float | None = None) -> Agent:
    """The world model, planner and policy for ``config`` (sizes read off a probe env)."""
    from gradcem_torchrl.envs import make_env

    device = builders.resolve_device(config.device)
    probe = make_env(config.env)
    model_config = builders.model_config_for(config.model, config.env, probe)
    probe.close()
    model = builders.build_world_model(model_config, device)
    planner = builders.build_planner(config.planner, model, probe)
    noise = config.collect.exploration_noise if exploration_noise is None else exploration_noise
    return Agent(model, PlaNetPolicy(model, planner, exploration_noise=noise))


def loop_settings(config: TrainConfig) -> LoopSettings:
    """The loop's schedule from a run's configuration."""
    return LoopSettings(
        updates_per_batch=config.optim.updates_per_iteration,
        seed_episodes=config.collect.seed_episodes,
        episodes_per_batch=config.collect.episodes_per_iteration,
        sequences=config.replay.batch_sequences,
        grad_clip=config.optim.grad_clip,
        log_every_updates=config.log.every_updates,
        eval_every_episodes=config.eval.every_episodes,
        checkpoint_every_episodes=config.checkpoint.every_episodes,
    )
