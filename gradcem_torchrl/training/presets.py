"""The training presets: ``planet`` (the paper's pixel setup), ``cpu`` (proprioceptive
cartpole-swingup on one core), ``pixels-cpu`` (cartpole-swingup from 64×64 pixels on one
core) and ``debug`` (a whole run in seconds)."""

from __future__ import annotations

import dataclasses

from gradcem_torchrl.envs import EnvConfig
from gradcem_torchrl.planners import PlannerConfig
from gradcem_torchrl.training.config import (
    CheckpointConfig,
    CollectConfig,
    EvalConfig,
    LogConfig,
    OptimConfig,
    ReplayConfig,
    TrainConfig,
)
from gradcem_torchrl.world_model import WorldModelConfig

__all__ = ["PRESETS"]

_PLANET = TrainConfig(
    env=EnvConfig(task="cartpole-swingup", from_pixels=True),
    planner=PlannerConfig(planning_horizon=12, optim_steps=10, num_candidates=1000, top_k=100),
)

PRESETS: dict[str, TrainConfig] = {
    # The paper's pixel setup (PlaNet sizes and budget).
    "planet": _PLANET,
    # Proprioceptive cartpole-swingup sized to learn on one CPU core in 8-20 min (README).
    "cpu": dataclasses.replace(
        _PLANET,
        env=EnvConfig(task="cartpole-swingup", from_pixels=False),
        model=WorldModelConfig(belief_size=64, state_size=16, hidden_size=64, embedding_size=64),
        # T=2: Grad+CEM's call then costs no more than CEM's at T=8 (README, receding horizon).
        planner=PlannerConfig(planning_horizon=12, optim_steps=2, num_candidates=200, top_k=20),
        collect=CollectConfig(seed_episodes=5, total_episodes=60),
        replay=ReplayConfig(capacity=100_000, batch_sequences=32, sequence_length=32, memmap=False),
        optim=OptimConfig(updates_per_iteration=50),
        eval=EvalConfig(every_episodes=10, episodes=1),
        checkpoint=CheckpointConfig(every_episodes=10, keep_last=2),
    ),
    # cartpole-swingup from 64×64 pixels sized for 2 CPU cores: 16 conv channels (PlaNet: 32)
    # and 16 sequences of 32 frames per update (PlaNet: 50 × 50), about 0.66 s an update on
    # one core, 0.40 s with bf16 autocast (auto: where the CPU or GPU has bf16 matrix units;
    # docs/results/precision.md); the planner of the cpu preset. DreamerV2's KL balancing
    # (0.8) and 140 episodes: seeds 0-3 evaluate 643, 433, 698 and 407 over 15 episodes, in
    # 2 h 26 min - 2 h 48 min on one shared AMD EPYC core (docs/results/pixels-cpu); at 120
    # episodes 415, 392, 711 and 376, and 371 and 299 (seeds 0, 1) with PlaNet's KL.
    "pixels-cpu": dataclasses.replace(
        _PLANET,
        model=WorldModelConfig(
            belief_size=100, state_size=30, hidden_size=100, cnn_channels=16, kl_balance=0.8
        ),
        planner=PlannerConfig(planning_horizon=12, optim_steps=2, num_candidates=200, top_k=20),
        collect=CollectConfig(seed_episodes=5, total_episodes=140),
        replay=ReplayConfig(capacity=100_000, batch_sequences=16, sequence_length=32, memmap=False),
        optim=OptimConfig(updates_per_iteration=50, precision="auto"),
        eval=EvalConfig(every_episodes=10, episodes=1),
        checkpoint=CheckpointConfig(every_episodes=10, keep_last=2),
    ),
    # Seconds, end to end: collect, train, evaluate, checkpoint, resume.
    "debug": dataclasses.replace(
        _PLANET,
        env=EnvConfig(task="cartpole-swingup", from_pixels=False, max_episode_steps=20),
        model=WorldModelConfig(belief_size=16, state_size=4, hidden_size=16, embedding_size=16),
        planner=PlannerConfig(planning_horizon=4, optim_steps=2, num_candidates=12, top_k=3),
        collect=CollectConfig(seed_episodes=2, total_episodes=4),
        replay=ReplayConfig(capacity=1000, batch_sequences=4, sequence_length=8, memmap=True),
        optim=OptimConfig(updates_per_iteration=3),
        eval=EvalConfig(every_episodes=2, episodes=1),
        checkpoint=CheckpointConfig(every_episodes=1, keep_last=2),
        log=LogConfig(every_updates=1, progress_bar=False),
    ),
}
