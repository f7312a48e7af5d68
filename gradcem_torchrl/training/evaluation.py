"""Deterministic evaluation episodes, with the planner's latency."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from gradcem_torchrl.devices import synchronize

__all__ = ["EpisodeCallback", "TimedPolicy", "evaluate"]


class TimedPolicy(TensorDictModuleBase):
    """Wraps a policy and records the wall time of each call (one call = one action).

    A module with the policy's parameters and keys, so that a rollout reads the policy's
    device off it (``auto_cast_to_device``) as it would off the policy.
    """

    def __init__(self, policy: TensorDictModuleBase) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)
        self.seconds: list[float] = []
        # Where the policy computes: a GPU's work is waited for before the clock is read.
        self._device = next((p.device for p in policy.parameters()), torch.device("cpu"))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        synchronize(self._device)
        begin = time.perf_counter()
        out = self.policy(tensordict)
        synchronize(self._device)
        self.seconds.append(time.perf_counter() - begin)
        return out


EpisodeCallback = Callable[[int, TensorDictBase, float], None]
"""Called after each evaluation episode with its index, its rollout and its wall seconds."""


def evaluate(
    policy: TensorDictModuleBase,
    env: EnvBase,
    *,
    episodes: int,
    max_steps: int,
    on_episode: EpisodeCallback | None = None,
) -> tuple[dict[str, float], list[TensorDictBase]]:
    """Runs ``episodes`` episodes without exploration noise, with the policy's modules in
    eval mode (no dequantisation noise on pixels; their modes are restored after), so that a
    run's own evaluations and ``pipelines.evaluate`` measure the same policy.

    Args:
        policy: the acting policy (its device may differ from the env's).
        env: the evaluation env.
        episodes: how many episodes to run.
        max_steps: the longest an episode may run.
        on_episode: called after each episode (progress for a long evaluation).

    Returns:
        the metrics ``return_mean``, ``return_std``, ``planning_ms`` (per action) and the
        episodes' rollouts (``[T]`` each).
    """
    timed = TimedPolicy(policy)
    returns, rollouts = [], []
    with (
        torch.no_grad(),
        set_exploration_type(ExplorationType.DETERMINISTIC),
        _eval_mode(policy),
    ):
        for index in range(episodes):
            begin = time.perf_counter()
            # The policy's device may not be the env's: each step's data is moved both ways.
            rollout = env.rollout(
                max_steps, timed, break_when_any_done=True, auto_cast_to_device=True
            )
            rollouts.append(rollout)
            returns.append(float(rollout["next", "reward"].sum()))
            if on_episode is not None:
                on_episode(index, rollout, time.perf_counter() - begin)
    values = torch.tensor(returns, dtype=torch.float64)
    metrics = {
        "return_mean": float(values.mean()),
        "return_std": float(values.std(correction=0)),
        "planning_ms": 1000.0 * sum(timed.seconds) / max(len(timed.seconds), 1),
    }
    return metrics, rollouts


@contextlib.contextmanager
def _eval_mode(module: nn.Module) -> Iterator[None]:
    """``module`` and its submodules in eval mode, each put back in its own mode after."""
    modes = [(child, child.training) for child in module.modules()]
    module.eval()
    try:
        yield
    finally:
        for child, training in modes:
            child.training = training
