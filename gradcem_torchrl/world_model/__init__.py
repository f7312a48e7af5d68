"""PlaNet world model built from TensorDict modules, and planning in its latent space."""

from gradcem_torchrl.world_model.config import WorldModelConfig
from gradcem_torchrl.world_model.imagination import LatentImaginationEnv
from gradcem_torchrl.world_model.loss import PlaNetLoss
from gradcem_torchrl.world_model.model import PlaNetWorldModel, preprocess_pixels
from gradcem_torchrl.world_model.networks import TransitionPrior
from gradcem_torchrl.world_model.policy import PlaNetPolicy

__all__ = [
    "LatentImaginationEnv",
    "PlaNetLoss",
    "PlaNetPolicy",
    "PlaNetWorldModel",
    "TransitionPrior",
    "WorldModelConfig",
    "preprocess_pixels",
]
