"""Training pipelines on top of TorchRL collectors, replay buffers and checkpoints."""

from gradcem_torchrl.training.agent import Agent, build_agent
from gradcem_torchrl.training.checkpointing import (
    CheckpointMismatchError,
    RunCheckpointer,
    TrainState,
)
from gradcem_torchrl.training.config import PRESETS, TrainConfig, config_from_dict
from gradcem_torchrl.training.evaluation import evaluate
from gradcem_torchrl.training.loop import LoopSettings, Trainer
from gradcem_torchrl.training.run import train

__all__ = [
    "PRESETS",
    "Agent",
    "CheckpointMismatchError",
    "LoopSettings",
    "RunCheckpointer",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "build_agent",
    "config_from_dict",
    "evaluate",
    "train",
]
