"""PlaNet's world-model objective: KL with free nats (optionally balanced), reconstruction and
reward."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn
from torch.distributions import Normal, kl_divergence
from torch.nn import functional as F

from gradcem_torchrl.world_model.model import PlaNetWorldModel

__all__ = ["PlaNetLoss"]


class PlaNetLoss(nn.Module):
    """``KL(q ‖ p)`` clamped below at ``free_nats``, plus reconstruction and reward errors.

    With ``kl_balance=α`` in the model's config, the KL term is DreamerV2's balanced one,
    ``α·KL(sg(q) ‖ p) + (1 − α)·KL(q ‖ sg(p))``, each term clamped at ``free_nats``: the same
    value, with the prior pulled towards the posterior ``α / (1 − α)`` times as hard as the
    other way round.

    Reconstruction is the squared error summed over the observation's own dimensions
    (pixels ``[3, 64, 64]`` or a vector ``[n]``) and averaged over batch and time; reward
    prediction is the mean squared error. TorchRL's ``DreamerModelLoss`` computes the same
    for pixels, but always sums over the last three dimensions, which is wrong for vector
    observations, hence this small module.

    Reference: Hafner et al., "Learning Latent Dynamics for Planning from Pixels", ICML 2019.

    Args:
        model (PlaNetWorldModel): the world model (its config holds the weights).

    Examples:
        >>> import torch
        >>> from gradcem_torchrl.world_model import WorldModelConfig
        >>> model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=4, action_dim=1))
        >>> batch = TensorDict({"action": torch.zeros(2, 5, 1),
        ...     ("next", "observation"): torch.randn(2, 5, 4),
        ...     ("next", "reward"): torch.zeros(2, 5, 1)}, [2, 5])
        >>> losses = PlaNetLoss(model)(batch)
        >>> sorted(losses.keys())
        ['loss', 'loss_kl', 'loss_reconstruction', 'loss_reward']
    """

    def __init__(self, model: PlaNetWorldModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: TensorDictBase) -> TensorDict:
        config = self.model.config
        td = self.model.observe(batch)
        kl = self._kl(td["next"])
        obs = config.observation_key
        event_dims = 3 if config.observation == "pixels" else 1
        prediction, target = td["next", f"reco_{obs}"], td["next", obs]
        # Summed over the event, averaged over the rest: one fused pass each way.
        steps = prediction.shape[:-event_dims].numel()
        reconstruction = F.mse_loss(prediction, target, reduction="sum") / steps
        predicted, observed = td["next", "reward_prediction"], td["next", "reward"]
        if predicted.shape != observed.shape:  # [B, T] against [B, T, 1] would broadcast
            raise ValueError(
                f"The batch's ('next', 'reward') has shape {tuple(observed.shape)}; the model "
                f"predicts {tuple(predicted.shape)} (one reward per step, a trailing 1 as "
                "TorchRL's reward specs have)."
            )
        predicted = _at_least_float32(predicted)  # the targets in its dtype, as the model's
        reward = (predicted - observed.to(predicted.dtype)).pow(2).mean()
        total = config.kl_weight * kl + reconstruction + config.reward_weight * reward
        losses = {"loss": total, "loss_kl": kl, "loss_reconstruction": reconstruction}
        return TensorDict({**losses, "loss_reward": reward}, batch_size=[])

    def _kl(self, step: TensorDictBase) -> Tensor:
        """Per-step KL summed over the state, clamped at the free nats, averaged: ``[]``."""
        config = self.model.config
        posterior = (
            _at_least_float32(step["posterior_mean"]),
            _at_least_float32(step["posterior_std"]),
        )
        prior = (_at_least_float32(step["prior_mean"]), _at_least_float32(step["prior_std"]))
        if config.kl_balance is None:
            return _clamped_kl(posterior, prior, config.free_nats)
        alpha = config.kl_balance
        to_prior = _clamped_kl(_detached(posterior), prior, config.free_nats)
        to_posterior = _clamped_kl(posterior, _detached(prior), config.free_nats)
        return alpha * to_prior + (1 - alpha) * to_posterior


def _clamped_kl(
    posterior: tuple[Tensor, Tensor], prior: tuple[Tensor, Tensor], free_nats: float
) -> Tensor:
    """``KL(N(posterior) ‖ N(prior))`` summed over the state, at least ``free_nats`` a step,
    averaged over batch and time."""
    kl = kl_divergence(Normal(*posterior), Normal(*prior)).sum(-1)
    return kl.clamp_min(free_nats).mean()


def _detached(parameters: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
    """A Gaussian's (mean, std) cut from the graph: the stop-gradient ``sg``."""
    return parameters[0].detach(), parameters[1].detach()


def _at_least_float32(tensor: Tensor) -> Tensor:
    """``tensor`` in float32, or its own dtype if wider (a float64 model keeps float64)."""
    return tensor.to(torch.promote_types(tensor.dtype, torch.float32))
