"""Turns a TorchRL environment and a start state into a planning objective.

This is the only code in the planners that rolls an environment out. An environment
that offers a direct rollout (a ``rollout_returns(tensordict, actions)`` method, see
:class:`DirectRollout`) is called as it is; any other batch-unlocked environment is
rolled out with :meth:`~torchrl.envs.EnvBase.rollout` and precomputed actions, which
costs TensorDict overhead per imagined step but works for every environment.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from torch import Tensor, nn
from torchrl.envs import EnvBase

from gradcem_torchrl.planners.search import Objective

__all__ = [
    "DirectRollout",
    "RolloutReturns",
    "UndeclaredEntryError",
    "compiled_rollout",
    "env_objective",
    "has_direct_rollout",
    "planning_done_keys",
]

RolloutReturns = Callable[[TensorDictBase, Tensor], Tensor]
"""Maps a start state (batch ``[*batch]``) and actions ``[*batch, G, H, A]`` to ``[*batch, G]``."""


@runtime_checkable
class DirectRollout(Protocol):
    """An environment that scores action sequences without building a TensorDict per step."""

    def rollout_returns(self, tensordict: TensorDictBase, actions: Tensor) -> Tensor:
        """Returns ``[*batch, G]`` of actions ``[*batch, G, H, A]`` from ``tensordict``'s state."""
        ...


def has_direct_rollout(env: EnvBase) -> bool:
    """Whether ``env``'s own class has ``rollout_returns`` (:class:`DirectRollout`).

    The class, not the instance: a :class:`~torchrl.envs.TransformedEnv` forwards attribute
    lookups to its base env, whose direct rollout would skip the transforms (a reward
    transform, an action scaling, a step counter), so a wrapped env takes ``env.rollout``.
    """
    return callable(getattr(type(env), "rollout_returns", None))


def env_objective(
    env: EnvBase,
    tensordict: TensorDictBase,
    *,
    reward_key: NestedKey = ("next", "reward"),
    action_key: NestedKey = "action",
    rollout: RolloutReturns | None = None,
) -> Objective:
    """The objective ``actions [*batch, G, H, A] -> returns [*batch, G]`` from a start state.

    Args:
        env (EnvBase): a batch-unlocked environment (a model-based one, usually).
        tensordict (TensorDictBase): the start state, batch ``[*batch]``.
        reward_key (NestedKey): where :meth:`~torchrl.envs.EnvBase.rollout` writes rewards.
        action_key (NestedKey): where the precomputed actions are written.
        rollout (RolloutReturns, optional): scores with this instead of the env (e.g.
            :func:`compiled_rollout` of ``env``).

    Returns:
        a callable from action sequences to returns; rewards after the first ``done`` of a
        rollout are not counted.

    Examples:
        >>> from gradcem_torchrl.envs import PointMassEnv
        >>> env = PointMassEnv.single_obstacle(dims=2)
        >>> env_objective(env, env.reset())(torch.zeros(5, 50, 2)).shape
        torch.Size([5])
    """
    if rollout is not None:
        return lambda actions: rollout(tensordict, actions)
    if has_direct_rollout(env):
        return lambda actions: env.rollout_returns(tensordict, actions)
    return _RolloutObjective(env, tensordict, reward_key, action_key)


def compiled_rollout(env: EnvBase, *, mode: str | None = None) -> RolloutReturns:
    """``env.rollout_returns`` compiled with :func:`torch.compile` (``dynamic=False``).

    The env's parameters enter the compiled graph detached, so its backward computes the
    gradient w.r.t. the actions only (a compiled backward cannot prune parameter gradients
    the way :func:`torch.autograd.grad` does in eager mode). The first call with a new shape
    compiles (tens of seconds on CPU), and so does the first gradient through it; later
    calls reuse the graphs. Returns and action-gradients match the eager rollout up to
    float rounding. ``mode="reduce-overhead"`` adds CUDA graphs on a GPU: each call then
    marks a new step, which overwrites the graph's outputs, so each call's returns are
    cloned out of them (the search keeps some across calls).

    Args:
        env (EnvBase): an environment with a direct rollout (:class:`DirectRollout`).

    Keyword Args:
        mode (str, optional): the :func:`torch.compile` mode; ``None`` is its default.
    """
    if not has_direct_rollout(env):
        raise ValueError(
            f"A compiled planning path needs an environment with a rollout_returns method; "
            f"{type(env).__name__} only has env.rollout. Use compile=False."
        )
    module = _DirectRolloutModule(env)

    def functional(params: dict[str, Tensor], tensordict: TensorDictBase, actions: Tensor):
        # The env holds its model twice (``env.model`` and inside its step module). With
        # the default tie_weights=True, torch 2.13 restores tied parameters as the plain
        # detached tensors, so the model would have lost its Parameters after one call
        # (no gradients in training). The names are deduplicated, and a shared module is
        # one object: replacing a parameter under one name replaces it under all.
        return torch.func.functional_call(module, params, (tensordict, actions), tie_weights=False)

    compiled = torch.compile(functional, dynamic=False, mode=mode)

    def run(tensordict: TensorDictBase, actions: Tensor) -> Tensor:
        if mode == "reduce-overhead":
            torch.compiler.cudagraph_mark_step_begin()
        params = {name: param.detach() for name, param in module.named_parameters()}
        returns = compiled(params, tensordict, actions)
        return returns.clone() if mode == "reduce-overhead" else returns

    return run


class _DirectRolloutModule(nn.Module):
    """``env.rollout_returns`` as a module's ``forward``, for :func:`torch.func.functional_call`."""

    def __init__(self, env: EnvBase) -> None:
        super().__init__()
        self.env = env

    def forward(self, tensordict: TensorDictBase, actions: Tensor) -> Tensor:
        return self.env.rollout_returns(tensordict, actions)


class UndeclaredEntryError(KeyError):
    """The planning env read an input entry that none of its specs declares (a ``KeyError``
    whose message reads as a sentence, not as a quoted key)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class _RolloutObjective:
    """Scores actions with ``env.rollout``: the generic, slower path."""

    def __init__(
        self,
        env: EnvBase,
        tensordict: TensorDictBase,
        reward_key: NestedKey,
        action_key: NestedKey,
    ) -> None:
        keys = {
            *env.observation_spec.keys(True, True),
            *env.state_spec.keys(True, True),
            *env.done_keys,  # TorchRL's rollout reads them at the start (maybe_reset)
        }
        # Only the planning env's own keys are expanded over candidates (never pixels).
        self._start = tensordict.select(*keys, strict=False)
        # The declared state the input lacks (an observation of the real env, not a state
        # of the planning env, say), named if the rollout then fails for want of it.
        present = set(map(unravel_key, self._start.keys(True, True)))
        self._missing = [
            key for key in map(unravel_key, env.state_spec.keys(True, True)) if key not in present
        ]
        self._env = env
        self._reward_key = reward_key
        self._action_key = action_key
        self._done_keys = planning_done_keys(env)

    def __call__(self, actions: Tensor) -> Tensor:
        batch_dims = self._start.batch_dims
        num_candidates, horizon = actions.shape[batch_dims], actions.shape[batch_dims + 1]
        start = self._start.unsqueeze(-1).expand(*self._start.batch_size, num_candidates).clone()
        steps = actions.unbind(batch_dims + 1)  # H tensors [*batch, G, A]
        try:
            rollout = self._env.rollout(
                max_steps=horizon,
                policy=_Sequence(steps, self._action_key),
                tensordict=start,
                auto_reset=False,
                break_when_any_done=False,
            )
        except KeyError as error:
            said = str(error.args[0]) if error.args else ""
            # TensorDict names one part of a nested key: 'key "robot" not found'.
            parts = {part for key in self._missing for part in _as_tuple(key)}
            if any(f'"{part}"' in said or repr(part) in said for part in parts):
                raise UndeclaredEntryError(
                    f"The planner's input lacks {', '.join(map(str, self._missing))}, which the "
                    f"planning env {type(self._env).__name__} declares in its state_spec "
                    f"and its rollout reads ({error.args[0] if error.args else error}): plan "
                    "from a tensordict of the planning env's state (its reset(), or the "
                    "entries a policy sets before planning)."
                ) from error
            raise UndeclaredEntryError(
                f"The planning env's rollout read an entry the planner did not pass "
                f"({error.args[0] if error.args else error}): "
                "only the entries of its observation_spec, state_spec and done keys are "
                f"carried from the input into the imagined rollouts (they are, "
                f"{sorted(map(str, self._start.keys(True, True)))}; pixels and other inputs "
                "are not copied once per candidate). Declare the entry in the env's "
                "state_spec."
            ) from error
        if unravel_key(self._reward_key) not in rollout.keys(True, True):
            raise ValueError(
                f"reward_key {self._reward_key!r} is not an entry of the planning env's "
                f"rollout (its entries: {sorted(map(str, rollout.keys(True, True)))})."
            )
        reward = rollout.get(self._reward_key)  # [*batch, G, H, *r]
        flags = [rollout.get(key, None) for key in self._done_keys]  # each [*batch, G, H, *d]
        flags = [flag for flag in flags if flag is not None]
        done = _done_like(reward, flags, batch_dims + 2)  # [*batch, G, H, *r] or None
        if done is not None:
            # Keep the reward of the first done step, drop the ones after it.
            done = done.long()
            after = done.cumsum(batch_dims + 1) > done
            reward = torch.where(after, 0.0, reward)
        return reward.flatten(batch_dims + 1).sum(-1)


def planning_done_keys(env: EnvBase) -> list[tuple[str, ...]]:
    """The ``("next", ..., "done")`` entries that end a planned rollout, as TorchRL masks.

    Every done group's ``"done"`` (so a truncation ends it too, not only a termination),
    except where an ancestor group has one: ``("next", "done")`` takes precedence over
    ``("next", "agent", "done")``, so a finished agent does not end its parent's rollout.
    Sibling groups both count.

    Examples:
        >>> from gradcem_torchrl.envs import PointMassEnv
        >>> planning_done_keys(PointMassEnv.single_obstacle(dims=2))
        [('next', 'done')]
    """
    keys = [_as_tuple(key) for key in env.done_keys]
    groups = [key[:-1] for key in keys if key[-1] == "done"]
    kept = [
        group
        for group in groups
        if not any(len(other) < len(group) and group[: len(other)] == other for other in groups)
    ]
    return [("next", *group, "done") for group in kept]


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _done_like(reward: Tensor, flags: list[Tensor], lead: int) -> Tensor | None:
    """The logical or of the done ``flags``, broadcast to ``reward``'s shape.

    All share the ``lead`` dims ``[*batch, G, H]``. A flag whose trailing dims broadcast
    to the reward's (a per-agent flag and reward, or ``[1]`` against ``[2]``) masks entry
    by entry; a flag of one entry a step masks the whole step; any other flag masks the
    step when any of its entries is set.
    """
    done = None
    trailing = reward.shape[lead:]
    for flag in flags:
        entries = flag.shape[lead:]
        if entries.numel() == 1:
            flag = flag.reshape(*flag.shape[:lead], *(1,) * len(trailing))
        elif not _broadcasts(entries, trailing):
            flag = flag.flatten(lead).any(-1).reshape(*flag.shape[:lead], *(1,) * len(trailing))
        flag = flag.expand_as(reward)
        done = flag if done is None else done | flag
    return done


def _broadcasts(shape: torch.Size, target: torch.Size) -> bool:
    if len(shape) > len(target):
        return False
    try:
        return torch.broadcast_shapes(shape, target) == target
    except RuntimeError:
        return False


class _Sequence:
    """A policy that writes the next precomputed action at each call."""

    def __init__(self, steps: tuple[Tensor, ...], action_key: NestedKey) -> None:
        self._steps = iter(steps)
        self._action_key = action_key

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self._action_key, next(self._steps))
