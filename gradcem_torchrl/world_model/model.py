"""The PlaNet recurrent state-space model (RSSM), one verb per head."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import Tensor, nn
from torchrl.modules import RSSMPosterior, RSSMRollout, WorldModelWrapper

from gradcem_torchrl.precision import sum_dtype
from gradcem_torchrl.world_model.config import WorldModelConfig
from gradcem_torchrl.world_model.networks import (
    LatentHead,
    TransitionPrior,
    make_decoder,
    make_encoder,
)
from gradcem_torchrl.world_model.rollout import latent_returns

__all__ = ["PlaNetWorldModel", "preprocess_pixels"]


def preprocess_pixels(pixels: Tensor, bit_depth: int = 5, *, noise: bool = False) -> Tensor:
    """PlaNet's observation preprocessing: ``uint8`` → ``bit_depth`` bits in ``[-0.5, 0.5)``.

    With ``noise`` (training), uniform dequantisation noise of one quantisation step is
    added, as in PlaNet; without it (evaluation), half a step: the centre of the bin, the
    mean of what the model trained on (the bin's bottom would feed every pixel half a step
    darker than that). Float inputs are taken as already preprocessed and returned as they
    are; float pixels outside ``[-0.5, 0.5)`` (such as ``ToTensorImage``'s ``[0, 1]``) are
    refused.
    """
    if pixels.is_floating_point():
        if pixels.numel():
            low, high = torch.aminmax(pixels)
            if bool(low < -0.5) or bool(high >= 0.5):
                raise ValueError(
                    f"Float pixels are taken as preprocessed, in [-0.5, 0.5); these span "
                    f"[{float(low):.3g}, {float(high):.3g}] (ToTensorImage gives [0, 1]): "
                    "pass the uint8 frames, which the model quantises itself."
                )
        return pixels
    levels = 2**bit_depth
    # floor(p / 2^(8-b)) / 2^b - 0.5 as an integer shift and in-place float passes: exact
    # (the scales are powers of two), with one frame-sized float allocation, not five.
    quantised = torch.bitwise_right_shift(pixels, 8 - bit_depth).float()
    quantised.mul_(1.0 / levels).sub_(0.5)
    if noise:
        quantised.add_(torch.rand_like(quantised), alpha=1.0 / levels)
        # The top bin plus a draw within 2^-21 of 1 rounds to 0.5 in float32: kept below it.
        quantised.clamp_(max=0.5 - 2**-25)
    else:
        quantised.add_(0.5 / levels)
    return quantised


class PlaNetWorldModel(nn.Module):
    """PlaNet's RSSM: encoder, GRU transition prior, posterior, decoder and reward head.

    The verbs: :meth:`encode` an observation, :meth:`posterior` (filter a state from a
    belief and an embedding), :meth:`transition` (the prior's next belief and state
    distribution), :meth:`reward` (the reward head's mean), :meth:`observe` (run the
    whole model over a ``[B, T]`` batch of sequences, as training does) and
    :meth:`imagine_returns` (the direct latent rollout the planners use).

    Keys of :meth:`observe` (TorchRL's Dreamer conventions): it reads ``action``,
    ``("next", obs)`` and ``("next", "reward")`` and writes ``("next", "prior_mean")``,
    ``("next", "prior_std")``, ``("next", "posterior_mean")``, ``("next", "posterior_std")``,
    ``("next", "state")``, ``("next", "belief")``, ``("next", "reco_" + obs)`` and
    ``("next", "reward_prediction")``, where ``obs`` is ``pixels`` or ``observation``.

    Reference: Hafner et al., "Learning Latent Dynamics for Planning from Pixels", ICML 2019.

    Args:
        config (WorldModelConfig): sizes and loss settings.

    Examples:
        >>> from tensordict import TensorDict
        >>> model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=5, action_dim=2))
        >>> batch = TensorDict({"action": torch.zeros(3, 8, 2),
        ...     ("next", "observation"): torch.zeros(3, 8, 5),
        ...     ("next", "reward"): torch.zeros(3, 8, 1)}, [3, 8])
        >>> model.observe(batch)["next", "reco_observation"].shape
        torch.Size([3, 8, 5])
        >>> model.imagine_returns(torch.zeros(4, 30), torch.zeros(4, 200),
        ...                       torch.zeros(4, 10, 12, 2)).shape
        torch.Size([4, 10])
    """

    def __init__(self, config: WorldModelConfig) -> None:
        super().__init__()
        if config.observation == "vector" and config.observation_dim < 1:
            raise ValueError("A vector world model needs observation_dim >= 1.")
        self.config = config
        self.encoder = make_encoder(config)
        self.prior = TransitionPrior(config)
        self.posterior_net = RSSMPosterior(
            hidden_dim=config.hidden_size,
            state_dim=config.state_size,
            scale_lb=config.min_std,
            rnn_hidden_dim=config.belief_size,
            obs_embed_dim=config.embedding_dim,
        )
        self.decoder = make_decoder(config)
        self.reward_head = LatentHead(config, 1)
        self.sequence_model = self._sequence_model()
        # The sequence model wraps the modules above: its state-dict entries are the same
        # tensors under other names. Saved once (half the checkpoint), filled in on load.
        self._aliases = _alias_keys(self)
        self.register_state_dict_post_hook(_drop_aliases)
        self.register_load_state_dict_pre_hook(_restore_aliases)

    def _sequence_model(self) -> WorldModelWrapper:
        obs = self.config.observation_key
        latent = [("next", "state"), ("next", "belief")]
        encode = TensorDictModule(
            self.encoder, in_keys=[("next", obs)], out_keys=[("next", "encoded_latents")]
        )
        rollout = RSSMRollout(
            TensorDictModule(
                self.prior,
                in_keys=["state", "belief", "action"],
                out_keys=[("next", "prior_mean"), ("next", "prior_std"), "_", ("next", "belief")],
            ),
            TensorDictModule(
                self.posterior_net,
                in_keys=[("next", "belief"), ("next", "encoded_latents")],
                out_keys=[
                    ("next", "posterior_mean"),
                    ("next", "posterior_std"),
                    ("next", "state"),
                ],
            ),
        )
        decode = TensorDictModule(self.decoder, in_keys=latent, out_keys=[("next", f"reco_{obs}")])
        reward = TensorDictModule(
            self.reward_head, in_keys=latent, out_keys=[("next", "reward_prediction")]
        )
        return WorldModelWrapper(TensorDictSequential(encode, rollout, decode), reward)

    @property
    def device(self) -> torch.device:
        """Where the parameters are (and where every input must be)."""
        return next(self.parameters()).device

    def encode(self, observation: Tensor) -> Tensor:
        """Embeds a (preprocessed) observation: ``[*, 3, 64, 64]`` or ``[*, n]`` → ``[*, E]``."""
        return self.encoder(observation)

    def posterior(self, belief: Tensor, embedding: Tensor) -> tuple[Tensor, Tensor]:
        """``q(s | b, o)``: mean and std of the state given the belief and an embedding."""
        mean, std, _ = self.posterior_net(belief, embedding, noise=torch.zeros(()))
        return mean, std

    def transition(self, state: Tensor, belief: Tensor, action: Tensor) -> tuple[Tensor, ...]:
        """``p(s' | s, a, b)``: the prior's mean and std and the next belief. The action is
        taken in the state's dtype (a float64 action spec meets a float32 model)."""
        return self.prior.step(state, belief, action.to(state.dtype))

    def reward(self, state: Tensor, belief: Tensor) -> Tensor:
        """The reward head's mean ``[*, 1]`` (never a sample)."""
        return self.reward_head(state, belief)

    def initial_belief(self, batch: torch.Size) -> Tensor:
        """The belief after the zero state and action: where every episode starts (as PlaNet)."""
        param = next(self.parameters())
        zeros = param.new_zeros
        state = zeros(*batch, self.config.state_size)
        action = zeros(*batch, self.config.action_dim)
        return self.transition(state, zeros(*batch, self.config.belief_size), action)[2]

    def preprocess(self, observation: Tensor) -> Tensor:
        """Quantised float pixels (dequantisation noise in training mode, the bins' centres in
        eval mode); vectors as they are; either in the model's dtype (a float64 observation
        spec meets a float32 model)."""
        if self.config.observation == "pixels":
            observation = preprocess_pixels(observation, self.config.bit_depth, noise=self.training)
        if observation.is_floating_point():
            observation = observation.to(next(self.parameters()).dtype)
        return observation

    def observe(self, batch: TensorDictBase) -> TensorDictBase:
        """Runs encoder, RSSM, decoder and reward head over sequences ``[B, T]``.

        Each sequence starts from the zero state and belief, as in PlaNet's training. Actions
        and vector observations are taken in the model's dtype (a float64 action or
        observation spec meets a float32 model), as :meth:`transition` takes actions.
        """
        td = batch.copy()
        param = next(self.parameters())
        key = ("next", self.config.observation_key)
        td.set(key, self.preprocess(td.get(key)))
        td.set("action", td.get("action").to(param.dtype))
        zeros = param.new_zeros
        td.set("state", zeros(*td.batch_size, self.config.state_size))
        td.set("belief", zeros(*td.batch_size, self.config.belief_size))
        return self.sequence_model(td)

    def imagine_returns(
        self, state: Tensor, belief: Tensor, actions: Tensor, *, sample: bool = False
    ) -> Tensor:
        """Predicted returns of action sequences, differentiable w.r.t. the actions.

        Following the prior's means (the default), this is the planners' fast path,
        :func:`~gradcem_torchrl.world_model.rollout.latent_returns`: a few fused matrix
        products per imagined step and no TensorDict. It gives the returns of stepping
        :meth:`transition` and :meth:`reward` one step at a time, up to float rounding.

        Args:
            state (Tensor): ``[*batch, S]`` start state.
            belief (Tensor): ``[*batch, B]`` start belief.
            actions (Tensor): ``[*batch, G, H, A]``.
            sample (bool): sample the prior's states instead of following its means.

        Returns:
            ``[*batch, G]``: the sum over ``H`` of the reward head's means.
        """
        if sample:
            return self._imagine_sampled(state, belief, actions)
        return latent_returns(self, state, belief, actions)

    def _imagine_sampled(self, state: Tensor, belief: Tensor, actions: Tensor) -> Tensor:
        """:meth:`imagine_returns` along sampled prior states, one full step at a time."""
        candidates = actions.shape[-3]
        state = state.unsqueeze(-2).expand(*state.shape[:-1], candidates, state.shape[-1])
        belief = belief.unsqueeze(-2).expand(*belief.shape[:-1], candidates, belief.shape[-1])
        total = actions.new_zeros(actions.shape[:-2], dtype=sum_dtype(actions.dtype))
        for action in actions.unbind(-2):  # H × [*batch, G, A]
            mean, std, belief = self.transition(state, belief, action)
            state = mean + torch.randn_like(std) * std
            total = total + self.reward_head.forward_in(state, belief, total.dtype).squeeze(-1)
        return total


def _alias_keys(module: nn.Module) -> dict[str, str]:
    """State-dict keys whose tensor an earlier key holds already: alias → that key."""
    first: dict[int, str] = {}
    aliases = {}
    for key, value in module.state_dict(keep_vars=True).items():
        owner = first.setdefault(id(value), key)
        if owner != key:
            aliases[key] = owner
    return aliases


def _drop_aliases(module: PlaNetWorldModel, state: dict, prefix: str, metadata: dict) -> None:
    for alias in module._aliases:
        state.pop(prefix + alias, None)


def _restore_aliases(module: PlaNetWorldModel, state: dict, prefix: str, *_: object) -> None:
    """Fills the aliases in from the keys they share (checkpoints written before aliases
    were dropped hold both, identical)."""
    for alias, key in module._aliases.items():
        if prefix + alias not in state and prefix + key in state:
            state[prefix + alias] = state[prefix + key]
