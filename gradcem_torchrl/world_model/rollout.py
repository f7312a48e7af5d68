"""The planners' fast path: PlaNet's latent rollout as a few fused matrix products per step.

:func:`latent_returns` computes what stepping the prior's means
(:meth:`~gradcem_torchrl.world_model.PlaNetWorldModel.transition`) and the reward head over
a horizon computes, up to float rounding, with less work around the matrix products, which
are all that is left once the population is large:

- the start latent is not expanded over candidates: the first step broadcasts it;
- no concatenation is built: ``W [s; a]`` is ``W_s s + W_a a``, and the action half of the
  GRU input is one product over all steps at once;
- the GRU's reset and update gates accumulate ``W_i x`` and ``W_h h`` in one buffer
  (``addmm_``), and the new belief is one ``lerp``;
- the prior's std, and ``W_h h`` after the last step, are never computed;
- without a graph (every planner's scoring), ELU and tanh are computed from ``exp`` and
  ``sigmoid`` (:func:`fast_elu`, :func:`fast_tanh`), faster than ATen's CPU kernels on
  the CPUs measured (the planner benchmarks print the figures for the machine they run on);
- the reward head runs on many steps' latents at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gradcem_torchrl.precision import sum_dtype
from gradcem_torchrl.world_model.networks import linear_in

if TYPE_CHECKING:
    from gradcem_torchrl.world_model.model import PlaNetWorldModel

__all__ = ["fast_elu", "fast_tanh", "latent_returns"]


def fast_elu(x: Tensor) -> Tensor:
    """:func:`torch.nn.functional.elu` (``alpha=1``), from ``exp`` when no graph is recorded.

    ``exp(min(x, 0)) - 1 + max(x, 0)`` in place on its temporaries is faster than ATen's
    CPU kernel (see the module docstring); with a graph, ATen's ``elu`` is used, whose
    backward is one op.

    Examples:
        >>> x = torch.linspace(-4, 4, 9)
        >>> torch.allclose(fast_elu(x), F.elu(x))
        True
    """
    if _records_graph(x):
        return F.elu(x)
    return torch.exp(x.clamp(max=0)).sub_(1).add_(x.clamp(min=0))


def fast_tanh(x: Tensor) -> Tensor:
    """:func:`torch.tanh`, from ``sigmoid`` when no graph is recorded (as :func:`fast_elu`).

    Examples:
        >>> x = torch.linspace(-4, 4, 9)
        >>> torch.allclose(fast_tanh(x), torch.tanh(x), atol=1e-6)
        True
    """
    if _records_graph(x):
        return torch.tanh(x)
    return torch.sigmoid(x * 2).mul_(2).sub_(1)


def _records_graph(x: Tensor) -> bool:
    return x.requires_grad and torch.is_grad_enabled()


@dataclass(frozen=True)
class _Weights:
    """The model's weights, split and joined the way the fused step uses them: views, but
    for the copied column splits (200 kB at PlaNet's sizes) and the joined gate bias."""

    embed_state: Tensor  # [hidden, S]
    embed_action: Tensor  # [hidden, A]
    embed_bias: Tensor
    gates_in: Tensor  # W_ih of the reset and update gates, [2B, hidden]
    gates_hidden: Tensor  # W_hh of the reset and update gates, [2B, B]
    gates_bias: Tensor  # b_ih + b_hh of the reset and update gates
    new_in: Tensor  # W_ih of the candidate belief, [B, hidden]
    new_in_bias: Tensor
    new_hidden: Tensor  # W_hh of the candidate belief, [B, B]
    new_hidden_bias: Tensor
    rnn: nn.GRUCell
    mean_hidden: nn.Linear  # the prior head's first layer
    mean_weight: Tensor  # the mean half of its last layer, [S, hidden]
    mean_bias: Tensor
    reward_state: Tensor  # the reward head's first layer, [hidden, S]
    reward_belief: Tensor  # [hidden, B]
    reward_bias: Tensor
    reward_rest: tuple[nn.Module, ...]  # the reward head's layers after its first

    @classmethod
    def of(cls, model: PlaNetWorldModel) -> _Weights:
        prior, reward = model.prior, model.reward_head.mlp
        embed, rnn, last = prior.embed[0], prior.rnn, prior.head[2]
        states, beliefs = model.config.state_size, model.config.belief_size
        gates, means = 2 * beliefs, last.out_features // 2  # NormalParamExtractor: mean first
        return cls(
            embed_state=embed.weight[:, :states].contiguous(),
            embed_action=embed.weight[:, states:].contiguous(),
            embed_bias=embed.bias,
            gates_in=rnn.weight_ih[:gates],
            gates_hidden=rnn.weight_hh[:gates],
            gates_bias=rnn.bias_ih[:gates] + rnn.bias_hh[:gates],
            new_in=rnn.weight_ih[gates:],
            new_in_bias=rnn.bias_ih[gates:],
            new_hidden=rnn.weight_hh[gates:],
            new_hidden_bias=rnn.bias_hh[gates:],
            rnn=rnn,
            mean_hidden=prior.head[0],
            mean_weight=last.weight[:means],
            mean_bias=last.bias[:means],
            reward_state=reward[0].weight[:, :states].contiguous(),
            reward_belief=reward[0].weight[:, states:].contiguous(),
            reward_bias=reward[0].bias,
            reward_rest=tuple(reward)[1:],
        )


def latent_returns(
    model: PlaNetWorldModel, state: Tensor, belief: Tensor, actions: Tensor
) -> Tensor:
    """Predicted returns of action sequences along the prior's means, differentiable.

    Args:
        model (PlaNetWorldModel): the world model (its prior and reward head are used).
        state (Tensor): ``[*batch, S]`` start state.
        belief (Tensor): ``[*batch, B]`` start belief.
        actions (Tensor): ``[*batch, G, H, A]``.

    Returns:
        ``[*batch, G]``: the sum over ``H`` of the reward head's means.

    Examples:
        >>> from gradcem_torchrl.world_model import PlaNetWorldModel, WorldModelConfig
        >>> model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=3, action_dim=2))
        >>> latent_returns(model, torch.zeros(4, 30), torch.zeros(4, 200),
        ...                torch.zeros(4, 10, 12, 2)).shape
        torch.Size([4, 10])
    """
    w = _Weights.of(model)
    *batch, candidates, horizon, action_dim = actions.shape
    rows = actions[..., 0, 0].numel()  # every (batch entry, candidate): [rows] = [*batch, G]
    # H × [rows, hidden]: the action half of every step's GRU input, in one product.
    steps = actions.movedim(-2, 0).reshape(horizon * rows, action_dim)
    action_in = torch.addmm(w.embed_bias, steps, w.embed_action.T).view(horizon, rows, -1)
    action_in = action_in.unbind(0)
    belief = _first_belief(w, state, belief, action_in[0], (*batch, candidates))
    rewards = _RewardSum(w, actions.new_zeros(rows, dtype=sum_dtype(actions.dtype)))
    for step in range(horizon):
        if step:
            belief = _next_belief(w, state, belief, action_in[step])
        state = torch.addmm(w.mean_bias, fast_elu(w.mean_hidden(belief)), w.mean_weight.T)
        rewards.add(state, belief)  # [rows, S], [rows, B]
    return rewards.total().view(*batch, candidates)


def _first_belief(
    w: _Weights, state: Tensor, belief: Tensor, action_in: Tensor, shape: tuple[int, ...]
) -> Tensor:
    """The first GRU step, broadcasting the start latent ``[*batch, 1, *]`` over ``G``."""
    gates = 2 * belief.shape[-1]
    belief = belief.unsqueeze(-2)  # [*batch, 1, B]
    hidden_gates = F.linear(belief, w.rnn.weight_hh, w.rnn.bias_hh)  # [*batch, 1, 3B]
    state_in = F.linear(state, w.embed_state).unsqueeze(-2)  # [*batch, 1, hidden]
    x = fast_elu(action_in.view(*shape, -1) + state_in)  # [*batch, G, hidden]
    in_gates = F.linear(x, w.rnn.weight_ih, w.rnn.bias_ih)
    reset, update = torch.sigmoid(in_gates[..., :gates] + hidden_gates[..., :gates]).chunk(2, -1)
    new = fast_tanh(torch.addcmul(in_gates[..., gates:], hidden_gates[..., gates:], reset))
    return torch.lerp(new, belief, update).flatten(0, -2)  # [rows, B]


def _next_belief(w: _Weights, state: Tensor, belief: Tensor, action_in: Tensor) -> Tensor:
    """One GRU step on ``[rows, *]``, the gates' two products accumulated in one buffer."""
    x = fast_elu(torch.addmm(action_in, state, w.embed_state.T))  # [rows, hidden]
    gates = torch.addmm(w.gates_bias, x, w.gates_in.T).addmm_(belief, w.gates_hidden.T)
    reset, update = gates.sigmoid_().chunk(2, -1)  # [rows, B] each
    new_hidden = torch.addmm(w.new_hidden_bias, belief, w.new_hidden.T)
    new = fast_tanh(torch.addcmul(torch.addmm(w.new_in_bias, x, w.new_in.T), new_hidden, reset))
    return torch.lerp(new, belief, update)


class _RewardSum:
    """Sums the reward head over imagined steps, running it on several steps at once.

    Each step adds its first layer's pre-activations ``W_s s + W_b b``; they are held back
    until ``max_rows`` of them wait, then the rest of the head runs on them in one batched
    call: few calls at small populations, where per-call overhead dominates, and a bounded
    peak memory at large ones.
    """

    max_rows: int = 4096

    def __init__(self, weights: _Weights, zeros: Tensor) -> None:
        self._w = weights
        self._total = zeros  # [rows]
        self._waiting: list[Tensor] = []

    def add(self, state: Tensor, belief: Tensor) -> None:
        pre = torch.addmm(self._w.reward_bias, belief, self._w.reward_belief.T)
        self._waiting.append(pre.addmm_(state, self._w.reward_state.T))
        if len(self._waiting) * state.shape[0] >= self.max_rows:
            self._flush()

    def total(self) -> Tensor:
        self._flush()
        return self._total

    def _flush(self) -> None:
        if not self._waiting:
            return
        rewards = torch.stack(self._waiting)  # [steps, rows, hidden]
        *hidden, last = self._w.reward_rest
        for layer in hidden:
            rewards = layer(rewards)
        # The last layer (hidden → 1) in the sum's dtype: in bf16 each reward would be
        # rounded to 8 significant bits before it is summed.
        rewards = linear_in(last, rewards, self._total.dtype)  # [steps, rows, 1]
        self._total = self._total + rewards.squeeze(-1).sum(0)
        self._waiting = []
