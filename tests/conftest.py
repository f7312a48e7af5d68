"""Small differentiable environments for planner contract tests."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

GOAL = 0.75


class DriftEnv(EnvBase):
    """``p' = p + 0.2·a``, reward ``−‖p' − GOAL‖²``; batch-unlocked, bounded actions in [−1, 1].

    ``differentiable=False`` detaches the reward from the actions; ``direct=True`` adds a
    ``rollout_returns`` method (the fast path the planners prefer).
    """

    batch_locked = False

    def __init__(self, dims: int = 3, *, differentiable: bool = True) -> None:
        super().__init__(batch_size=())
        self.dims = dims
        self.differentiable = differentiable
        self.observation_spec = Composite(position=Unbounded((dims,)))
        self.state_spec = Composite(position=Unbounded((dims,)))
        self.action_spec = Bounded(-1.0, 1.0, (dims,))
        self.reward_spec = Unbounded((1,))

    def transition(self, position: torch.Tensor, action: torch.Tensor):
        position = position + 0.2 * action
        reward = -((position - GOAL) ** 2).sum(-1, keepdim=True)
        return position, reward if self.differentiable else reward.detach()

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        return TensorDict({"position": torch.zeros(*batch, self.dims)}, batch_size=batch)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        position, reward = self.transition(tensordict["position"], tensordict["action"])
        done = torch.zeros(*tensordict.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {"position": position, "reward": reward, "done": done, "terminated": done.clone()},
            batch_size=tensordict.batch_size,
        )

    def _set_seed(self, seed: int | None) -> None:
        torch.manual_seed(seed)


class DirectDriftEnv(DriftEnv):
    """:class:`DriftEnv` with the direct rollout."""

    def rollout_returns(self, tensordict: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        position = tensordict["position"].unsqueeze(-2)  # [*batch, 1, D]
        total = 0.0
        for action in actions.unbind(-2):  # H × [*batch, G, D]
            position, reward = self.transition(position, action)
            total = total + reward.squeeze(-1)
        return total


@pytest.fixture
def drift_env() -> DriftEnv:
    return DriftEnv()


@pytest.fixture
def direct_env() -> DirectDriftEnv:
    return DirectDriftEnv()
