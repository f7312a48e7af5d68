"""Configuration of the PlaNet world model and its loss."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Literal

__all__ = ["WorldModelConfig"]


@dataclass(frozen=True)
class WorldModelConfig:
    """Sizes and loss settings of the PlaNet RSSM. Defaults are PlaNet's (Hafner et al., 2019).

    The networks are TorchRL's (``RSSMPrior``, ``RSSMPosterior``, ``ObsEncoder``,
    ``ObsDecoder``), with their layout where it differs from PlaNet's: the std bound below,
    and a ReLU after the pixel decoder's first dense layer.
    """

    observation: Literal["pixels", "vector"] = "pixels"
    """What the encoder reads: 64×64 RGB ``pixels`` or a state ``vector``."""
    observation_dim: int = 0
    """Length of the state vector (``vector`` observations only; 0: not known yet, the
    training pipeline fills it in from the environment)."""
    action_dim: int = 1
    """Length of the action vector (the training pipeline fills it in from the environment)."""
    belief_size: int = 200
    """Deterministic GRU belief."""
    state_size: int = 30
    """Stochastic state (diagonal Gaussian)."""
    hidden_size: int = 200
    """Hidden units of the transition, posterior and reward networks."""
    embedding_size: int = 1024
    """Output of the vector encoder (the convolutional encoder's is ``32·cnn_channels``)."""
    cnn_channels: int = 32
    """Channels of the first convolution (doubled per layer; 32 gives PlaNet's 1024)."""
    min_std: float = 0.1
    """Lower bound of the prior and posterior standard deviations, as TorchRL's RSSM
    applies it: ``max(softplus(x), min_std)`` (PlaNet adds it, ``softplus(x) + min_std``,
    so an std at the bound still has a gradient there; here it has none)."""
    free_nats: float = 3.0
    """KL below this many nats per step is not penalised."""
    kl_weight: float = 1.0
    """Weight of the KL term."""
    kl_balance: float | None = None
    """``None``: PlaNet's ``KL(q ‖ p)``, whose gradient moves posterior and prior alike. A
    value ``α`` in (0, 1): DreamerV2's KL balancing (Hafner et al., 2021),
    ``α·KL(sg(q) ‖ p) + (1 − α)·KL(q ‖ sg(p))`` with the free nats on each term, which trains
    the prior (the dynamics the planner imagines with) ``α / (1 − α)`` times as fast as it
    regularises the posterior (DreamerV2: 0.8). The free nats apply per step, as PlaNet's
    (DreamerV2's default applies them to the batch mean); ``α = 0.5`` is PlaNet's KL with
    half its gradient, not PlaNet's KL."""
    reward_weight: float = 1.0
    """Weight of the reward-prediction term."""
    bit_depth: int = 5
    """Pixels are quantised to this many bits, plus uniform dequantisation noise in training."""

    def __post_init__(self) -> None:
        if self.observation not in ("pixels", "vector"):
            raise ValueError(
                f"Unknown observation kind {self.observation!r}: 'pixels' or 'vector'."
            )
        if self.observation_dim < 0:
            raise ValueError(f"observation_dim must be non-negative, got {self.observation_dim}.")
        names = ("action_dim", "belief_size", "state_size", "hidden_size", "embedding_size")
        for name in ("observation_dim", *names, "cnn_channels", "bit_depth"):
            value = getattr(self, name)
            if not isinstance(value, numbers.Integral) or isinstance(value, bool):
                raise ValueError(f"{name} must be an integer, got {value!r}.")
        for name in (*names, "cnn_channels"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}.")
        if not 1 <= self.bit_depth <= 8:
            raise ValueError(f"bit_depth must be in 1..8, got {self.bit_depth}.")
        for name in ("min_std", "free_nats", "kl_weight", "reward_weight"):
            value = getattr(self, name)
            if not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}.")
        if self.kl_balance is not None:
            value = self.kl_balance
            if not isinstance(value, numbers.Real) or isinstance(value, bool) or not 0 < value < 1:
                raise ValueError(f"kl_balance must be None or in (0, 1), got {value!r}.")
        if self.min_std <= 0:
            raise ValueError(f"min_std must be positive, got {self.min_std}.")
        for name in ("free_nats", "kl_weight", "reward_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}.")

    @property
    def embedding_dim(self) -> int:
        """Encoder output size: ``32·cnn_channels`` for 64×64 pixels, else ``embedding_size``."""
        return 32 * self.cnn_channels if self.observation == "pixels" else self.embedding_size

    @property
    def observation_key(self) -> str:
        """The key the encoder reads and the decoder reconstructs."""
        return "pixels" if self.observation == "pixels" else "observation"
