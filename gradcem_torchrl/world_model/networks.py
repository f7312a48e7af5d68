"""The PlaNet networks: transition prior, encoders, decoders and the reward head.

TorchRL's :class:`~torchrl.modules.RSSMPosterior`, :class:`~torchrl.modules.ObsEncoder`
and :class:`~torchrl.modules.ObsDecoder` are used as they are. The prior is our own
:class:`TransitionPrior`: TorchRL's ``RSSMPrior`` feeds the belief into a
``Linear(hidden, hidden)`` (so it only works with ``hidden_size == belief_size``) and calls
``GRUCell`` on the raw input (so it only takes one batch dimension, while planning needs
``[*batch, G]``).

The pixel encoder and decoder are TorchRL's, laid out for speed: their weights are
channels-last (oneDNN's and cuDNN's fast layout for bf16 convolutions), and the decoder's
first transposed convolution, whose input is always ``1×1``, runs as the one matrix
product it is (:class:`LatentConvTranspose2d`; oneDNN took ~130 ms for it per pixels-cpu
update, the product takes a few). Parameters and state-dict keys are TorchRL's.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict.nn.distributions import NormalParamExtractor
from torch import Tensor, nn
from torchrl.modules import MLP, ObsDecoder, ObsEncoder

from gradcem_torchrl.world_model.config import WorldModelConfig

__all__ = [
    "LatentConvTranspose2d",
    "LatentHead",
    "TransitionPrior",
    "linear_in",
    "make_decoder",
    "make_encoder",
]


class TransitionPrior(nn.Module):
    """``p(s' | s, a, b)``: the GRU belief update and the Gaussian prior over the next state.

    Its ``forward`` has the signature of TorchRL's ``RSSMPrior`` so that
    :class:`~torchrl.modules.RSSMRollout` can run it.

    Args:
        config (WorldModelConfig): the sizes and ``min_std``.

    Examples:
        >>> prior = TransitionPrior(WorldModelConfig(action_dim=2))
        >>> mean, std, state, belief = prior(torch.zeros(4, 7, 30), torch.zeros(4, 7, 200),
        ...                                  torch.zeros(4, 7, 2))
        >>> mean.shape, belief.shape, bool((std >= 0.1).all())
        (torch.Size([4, 7, 30]), torch.Size([4, 7, 200]), True)
    """

    def __init__(self, config: WorldModelConfig) -> None:
        super().__init__()
        self.embed = nn.Sequential(
            nn.Linear(config.state_size + config.action_dim, config.hidden_size), nn.ELU()
        )
        self.rnn = nn.GRUCell(config.hidden_size, config.belief_size)
        self.head = nn.Sequential(
            nn.Linear(config.belief_size, config.hidden_size),
            nn.ELU(),
            nn.Linear(config.hidden_size, 2 * config.state_size),
            NormalParamExtractor(scale_mapping="softplus", scale_lb=config.min_std),
        )

    def step(self, state: Tensor, belief: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The next belief and the prior's mean and std, for any leading batch shape."""
        hidden = self.rnn_input(state, action)
        batch = hidden.shape[:-1]
        belief = self.rnn(
            hidden.reshape(-1, hidden.shape[-1]), belief.reshape(-1, belief.shape[-1])
        )
        belief = belief.reshape(*batch, -1)
        mean, std = self.head(belief)
        return mean, std, belief

    def rnn_input(self, state: Tensor, action: Tensor) -> Tensor:
        """The GRU's input ``[*, hidden]``: the embedding of ``(state, action)``."""
        return self.embed(torch.cat([state, action], dim=-1))

    def forward(
        self, state: Tensor, belief: Tensor, action: Tensor, noise: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        mean, std, belief = self.step(state, belief, action)
        noise = torch.randn_like(std) if noise is None else noise
        return mean, std, mean + noise * std, belief


class LatentHead(nn.Module):
    """An MLP on the latent ``(state, belief)``: the reward head, or the vector decoder."""

    def __init__(self, config: WorldModelConfig, out_features: int, depth: int = 2) -> None:
        super().__init__()
        self.mlp = MLP(
            in_features=config.state_size + config.belief_size,
            out_features=out_features,
            num_cells=[config.hidden_size] * depth,
            activation_class=nn.ReLU,
        )

    def forward(self, state: Tensor, belief: Tensor) -> Tensor:
        return self.mlp(torch.cat([state, belief], dim=-1))

    def forward_in(self, state: Tensor, belief: Tensor, dtype: torch.dtype) -> Tensor:
        """:meth:`forward` with its last layer computed in ``dtype`` (:func:`linear_in`): a
        bf16 model's outputs, such as the rewards a return sums, not rounded to bf16."""
        *hidden, last = self.mlp
        x = torch.cat([state, belief], dim=-1)
        for layer in hidden:
            x = layer(x)
        return linear_in(last, x, dtype)


def linear_in(layer: nn.Module, x: Tensor, dtype: torch.dtype) -> Tensor:
    """``layer(x)`` computed in ``dtype`` when the layer is a :class:`~torch.nn.Linear` (its
    weights cast for the call; a gradient still reaches the layer's parameters), else
    ``layer(x)`` cast to ``dtype``.

    Examples:
        >>> layer = nn.Linear(4, 1).to(torch.bfloat16)
        >>> linear_in(layer, torch.ones(2, 4, dtype=torch.bfloat16), torch.float32).dtype
        torch.float32
    """
    if not isinstance(layer, nn.Linear) or x.dtype == dtype:
        return layer(x).to(dtype)
    bias = None if layer.bias is None else layer.bias.to(dtype)
    return F.linear(x.to(dtype), layer.weight.to(dtype), bias)


class LatentConvTranspose2d(nn.ConvTranspose2d):
    """A ``ConvTranspose2d`` that computes a ``1×1`` input as the matrix product it is.

    With a ``1×1`` input and no padding, ``out[n, c, i, j] = bias[c] + Σ_k x[n, k] ·
    weight[k, c, i, j]`` for every stride: one ``[N, C_in] @ [C_in, C_out·kH·kW]`` product.
    Other inputs (larger, or unbatched) take the convolution. Same parameters, so the same
    state dict, as the layer it replaces (:meth:`from_layer`).

    Examples:
        >>> layer = nn.ConvTranspose2d(8, 4, 5, stride=2)
        >>> fast = LatentConvTranspose2d.from_layer(layer)
        >>> x = torch.randn(3, 8, 1, 1)
        >>> fast(x).shape, bool(torch.allclose(fast(x), layer(x), atol=1e-6))
        (torch.Size([3, 4, 5, 5]), True)
    """

    @classmethod
    def from_layer(cls, layer: nn.ConvTranspose2d) -> LatentConvTranspose2d:
        """The fast layer sharing ``layer``'s weight and bias (no copy)."""
        if (
            any(layer.padding)
            or any(layer.output_padding)
            or layer.dilation != (1, 1)
            or layer.groups != 1
            or layer.bias is None
        ):
            raise ValueError(
                "LatentConvTranspose2d takes a transposed convolution with a bias and no "
                f"padding, output padding, dilation or groups; got {layer}."
            )
        return _sharing(cls, layer)

    def plain(self) -> nn.ConvTranspose2d:
        """The plain ``ConvTranspose2d`` sharing this layer's weight and bias (no copy)."""
        return _sharing(nn.ConvTranspose2d, self)

    def forward(self, input: Tensor, output_size: list[int] | None = None) -> Tensor:
        if input.dim() != 4 or input.shape[-2:] != (1, 1) or output_size is not None:
            return super().forward(input, output_size)
        kernel = self.weight.shape[-2] * self.weight.shape[-1]
        bias = self.bias.repeat_interleave(kernel)  # [C_out·kH·kW]
        out = torch.addmm(bias, input.flatten(-3), self.weight.flatten(1))
        return out.unflatten(-1, self.weight.shape[1:])  # [N, C_out, kH, kW]


def _sharing(cls: type[nn.ConvTranspose2d], layer: nn.ConvTranspose2d) -> nn.ConvTranspose2d:
    """A ``cls`` layer of ``layer``'s shape holding ``layer``'s own parameters."""
    twin = cls(
        layer.in_channels,
        layer.out_channels,
        layer.kernel_size,
        stride=layer.stride,
        device="meta",  # no initialisation (and no draw from the RNG): shared below
    )
    twin.weight, twin.bias = layer.weight, layer.bias
    return twin


def make_encoder(config: WorldModelConfig) -> nn.Module:
    """Pixels ``[*, 3, 64, 64]`` or vectors ``[*, n]`` → embeddings ``[*, embedding_size]``."""
    if config.observation == "pixels":
        encoder = ObsEncoder(channels=config.cnn_channels, num_layers=4, in_channels=3)
        return encoder.to(memory_format=torch.channels_last)
    return MLP(
        in_features=config.observation_dim,
        out_features=config.embedding_size,
        num_cells=[config.hidden_size, config.hidden_size],
        activation_class=nn.ELU,
    )


def make_decoder(config: WorldModelConfig) -> nn.Module:
    """``(state, belief)`` → the reconstructed observation."""
    if config.observation == "pixels":
        decoder = ObsDecoder(
            channels=config.cnn_channels,
            num_layers=4,
            latent_dim=config.state_size + config.belief_size,
        )
        decoder.decoder[0] = LatentConvTranspose2d.from_layer(decoder.decoder[0])
        return decoder.to(memory_format=torch.channels_last)
    return LatentHead(config, config.observation_dim)
