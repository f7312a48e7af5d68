"""The agent a run trains and plans with, and the loop schedule of a run, from its config.

Used by online training (:mod:`~gradcem_torchrl.training.run`), offline training and
inference alike.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torchrl.data import Bounded, TensorSpec, Unbounded

from gradcem_torchrl.precision import planning_dtype
from gradcem_torchrl.training import builders
from gradcem_torchrl.training.config import TrainConfig
from gradcem_torchrl.training.loop import LoopSettings
from gradcem_torchrl.world_model import PlaNetPolicy, PlaNetWorldModel, WorldModelConfig

__all__ = ["Agent", "AgentSpec", "build_agent", "loop_settings", "update_dtype"]


@dataclass(frozen=True)
class AgentSpec:
    """What an agent knows of its real environment: the world-model config with the
    observation kind and sizes filled in, and the action bounds.

    Stored with every checkpoint (component ``agent``), so that loading one builds no
    environment; :meth:`probe` reads it off a freshly built one.

    Examples:
        >>> spec = AgentSpec(WorldModelConfig("vector", observation_dim=5, action_dim=1),
        ...                  action_low=(-1.0,), action_high=(1.0,))
        >>> AgentSpec.from_dict(spec.to_dict()) == spec, spec.action_spec().shape
        (True, torch.Size([1]))
    """

    model: WorldModelConfig
    """The world-model config, resolved (``observation``, ``observation_dim``, ``action_dim``)."""
    action_low: tuple[float, ...] | None
    """Per-dimension lower action bounds (``None``: unbounded actions)."""
    action_high: tuple[float, ...] | None
    """Per-dimension upper action bounds (``None``: unbounded actions)."""

    @classmethod
    def probe(cls, config: TrainConfig) -> AgentSpec:
        """Builds the run's real environment once to read its sizes and action bounds."""
        env = builders.make_env(config.env)
        try:
            model = builders.model_config_for(config.model, config.env, env)
            spec = env.action_spec
        finally:
            env.close()
        if not isinstance(spec, Bounded):
            return cls(model, None, None)
        low, high = (bound.reshape(-1).tolist() for bound in (spec.space.low, spec.space.high))
        return cls(model, tuple(low), tuple(high))

    def action_spec(self) -> TensorSpec:
        """The real environment's action spec, ``[A]``, on the CPU."""
        shape = (self.model.action_dim,)
        if self.action_low is None or self.action_high is None:
            return Unbounded(shape, dtype=torch.float32)
        low, high = torch.tensor(self.action_low), torch.tensor(self.action_high)
        return Bounded(low, high, shape, dtype=torch.float32)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> AgentSpec:
        bounds = {
            k: None if data[k] is None else tuple(data[k]) for k in ("action_low", "action_high")
        }
        return cls(WorldModelConfig(**data["model"]), **bounds)


@dataclass
class Agent:
    """A world model with its planner and acting policy, for a given real environment."""

    model: PlaNetWorldModel
    policy: PlaNetPolicy
    spec: AgentSpec
    """The environment facts the agent was built from (saved with its checkpoints)."""


def build_agent(
    config: TrainConfig,
    *,
    spec: AgentSpec | None = None,
    exploration_noise: float | None = None,
) -> Agent:
    """The world model, planner and policy for ``config``.

    ``spec`` is what a checkpoint stored (:func:`~gradcem_torchrl.training.inference.load_agent`
    passes it); without one, it is read off a probe environment (:meth:`AgentSpec.probe`).
    """
    spec = AgentSpec.probe(config) if spec is None else spec
    model = builders.build_world_model(spec.model, builders.resolve_device(config.device))
    planner = builders.build_planner(config.planner, model, spec.action_spec())
    noise = config.collect.exploration_noise if exploration_noise is None else exploration_noise
    return Agent(model, PlaNetPolicy(model, planner, exploration_noise=noise), spec)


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
        update_dtype=update_dtype(config),
    )


def update_dtype(config: TrainConfig) -> torch.dtype:
    """What ``config.optim.precision`` computes the updates in on the run's device: ``auto``
    judges a pixel model (its convolutions) wide enough, a vector model by its layers."""
    model = config.model
    width = None if config.env.from_pixels else min(model.belief_size, model.hidden_size)
    device = builders.resolve_device(config.device)
    return planning_dtype(config.optim.precision, device, width=width)
