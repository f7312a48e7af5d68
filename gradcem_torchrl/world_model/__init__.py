"""PlaNet world model built from TensorDict modules, and planning in its latent space.

Names are loaded on first use: ``gradcem_torchrl.world_model.config`` alone loads no torch.
"""

from gradcem_torchrl._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "WorldModelConfig": "gradcem_torchrl.world_model.config",
        "LatentImaginationEnv": "gradcem_torchrl.world_model.imagination",
        "PlaNetLoss": "gradcem_torchrl.world_model.loss",
        "PlaNetWorldModel": "gradcem_torchrl.world_model.model",
        "preprocess_pixels": "gradcem_torchrl.world_model.model",
        "TransitionPrior": "gradcem_torchrl.world_model.networks",
        "PlaNetPolicy": "gradcem_torchrl.world_model.policy",
    },
)
