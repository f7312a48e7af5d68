"""Training pipelines on top of TorchRL collectors, replay buffers and checkpoints.

Names are loaded on first use: ``gradcem_torchrl.training.layout`` alone loads no collector,
no world model and no episode logs.
"""

from gradcem_torchrl._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "Agent": "gradcem_torchrl.training.agent",
        "build_agent": "gradcem_torchrl.training.agent",
        "CheckpointMismatchError": "gradcem_torchrl.training.checkpointing",
        "RunCheckpointer": "gradcem_torchrl.training.checkpointing",
        "TrainState": "gradcem_torchrl.training.checkpointing",
        "PRESETS": "gradcem_torchrl.training.presets",
        "TrainConfig": "gradcem_torchrl.training.config",
        "config_from_dict": "gradcem_torchrl.training.config",
        "evaluate": "gradcem_torchrl.training.evaluation",
        "LoopSettings": "gradcem_torchrl.training.loop",
        "Trainer": "gradcem_torchrl.training.loop",
        "train": "gradcem_torchrl.training.run",
    },
)
