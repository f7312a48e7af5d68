"""Turns a TorchRL environment and a start state into a planning objective.

This is the only code in the planners that rolls an environment out. An environment
that offers a direct rollout (a ``rollout_returns(tensordict, actions)`` method, see
:class:`DirectRollout`) is called as it is; any other batch-unlocked environment is
rolled out with :meth:`~torchrl.envs.EnvBase.rollout` and precomputed actions, which
costs TensorDict overhead per imagined step but works for every environment.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from tensordict import NestedKey, TensorDictBase
from torch import Tensor
from torchrl.envs import EnvBase

from gradcem_torchrl.planners.search import Objective

__all__ = ["DirectRollout", "env_objective"]


@runtime_checkable
class DirectRollout(Protocol):
    """An environment that scores action sequences without building a TensorDict per step."""

    def rollout_returns(self, tensordict: TensorDictBase, actions: Tensor) -> Tensor:
        """Returns ``[*batch, G]`` of actions ``[*batch, G, H, A]`` from ``tensordict``'s state."""
        ...


def env_objective(
    env: EnvBase,
    tensordict: TensorDictBase,
    *,
    reward_key: NestedKey = ("next", "reward"),
    action_key: NestedKey = "action",
) -> Objective:
    """The objective ``actions [*batch, G, H, A] -> returns [*batch, G]`` from a start state.

    Args:
        env (EnvBase): a batch-unlocked environment (a model-based one, usually).
        tensordict (TensorDictBase): the start state, batch ``[*batch]``.
        reward_key (NestedKey): where :meth:`~torchrl.envs.EnvBase.rollout` writes rewards.
        action_key (NestedKey): where the precomputed actions are written.

    Returns:
        a callable from action sequences to returns; rewards after the first ``done`` of a
        rollout are not counted.
    """
    if isinstance(env, DirectRollout):
        return lambda actions: env.rollout_returns(tensordict, actions)
    return _RolloutObjective(env, tensordict, reward_key, action_key)


class _RolloutObjective:
    """Scores actions with ``env.rollout``: the generic, slower path."""

    def __init__(
        self,
        env: EnvBase,
        tensordict: TensorDictBase,
        reward_key: NestedKey,
        action_key: NestedKey,
    ) -> None:
        keys = {*env.observation_spec.keys(True, True), *env.state_spec.keys(True, True)}
        # Only the planning env's own keys are expanded over candidates (never pixels).
        self._start = tensordict.select(*keys, strict=False)
        self._env = env
        self._reward_key = reward_key
        self._action_key = action_key

    def __call__(self, actions: Tensor) -> Tensor:
        batch_dims = self._start.batch_dims
        num_candidates, horizon = actions.shape[batch_dims], actions.shape[batch_dims + 1]
        start = self._start.unsqueeze(-1).expand(*self._start.batch_size, num_candidates).clone()
        steps = actions.unbind(batch_dims + 1)  # H tensors [*batch, G, A]
        rollout = self._env.rollout(
            max_steps=horizon,
            policy=_Sequence(steps, self._action_key),
            tensordict=start,
            auto_reset=False,
            break_when_any_done=False,
        )
        reward = rollout.get(self._reward_key)  # [*batch, G, H, 1]
        done = rollout.get(("next", "done"), None)
        if done is not None:
            # Keep the reward of the first done step, drop the ones after it.
            done = done.expand_as(reward).long()
            reward = torch.where(done.cumsum(batch_dims + 1) > done, 0.0, reward)
        return reward.flatten(batch_dims + 1).sum(-1)


class _Sequence:
    """A policy that writes the next precomputed action at each call."""

    def __init__(self, steps: tuple[Tensor, ...], action_key: NestedKey) -> None:
        self._steps = iter(steps)
        self._action_key = action_key

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self._action_key, next(self._steps))
