"""What the three planners share: the TorchRL contract and the warm start (the action
space and its bounds: :mod:`~gradcem_torchrl.planners.action_space`)."""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, ClassVar

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from torch import Tensor
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.modules.planners import MPCPlannerBase

from gradcem_torchrl.planners.action_space import Bounds, action_dim, search_bounds
from gradcem_torchrl.planners.objective import (
    RolloutReturns,
    compiled_rollout,
    env_objective,
    has_direct_rollout,
)
from gradcem_torchrl.planners.search import optimize_sequences
from gradcem_torchrl.planners.search_config import (
    METHOD_FIELDS,
    Method,
    SearchConfig,
    check_planning_horizon,
)

__all__ = ["SequencePlanner", "WarmStartWithoutResetWarning"]


class WarmStartWithoutResetWarning(UserWarning):
    """A warm-starting planner got no episode-start flag and was never :meth:`reset`: a new
    episode would start from the previous episode's plan."""


class SequencePlanner(MPCPlannerBase):
    """An MPC planner that optimises open-loop action sequences with :func:`optimize_sequences`.

    Subclasses name their :attr:`search_method` (``"gradcem"``, ``"cem"`` or ``"grad"``); the
    constructor is TorchRL's (``env, planning_horizon, optim_steps, num_candidates, top_k,
    reward_key, action_key``) plus the method's :class:`SearchConfig` fields as keywords
    (:data:`~gradcem_torchrl.planners.search_config.METHOD_FIELDS`). :meth:`from_config`
    builds one from a :class:`SearchConfig`. See :class:`GradCEMPlanner` for the arguments.
    """

    search_method: ClassVar[Method]
    """The search :func:`optimize_sequences` runs."""

    def __init__(
        self,
        env: EnvBase,
        planning_horizon: int,
        optim_steps: int,
        num_candidates: int,
        top_k: int | None = None,
        reward_key: NestedKey = ("next", "reward"),
        action_key: NestedKey = "action",
        *,
        bounds: Bounds = "clamp",
        reset_key: NestedKey = "is_init",
        compile: bool = False,
        compile_mode: str | None = None,
        **options: Any,
    ) -> None:
        search = self._search_config(optim_steps, num_candidates, top_k, options)
        check_planning_horizon(planning_horizon)
        if bounds not in ("clamp", "none"):
            raise ValueError(f"Unknown bounds mode {bounds!r}: use 'clamp' or 'none'.")
        super().__init__(env=env, action_key=action_key)
        _check_env(type(self).__name__, env)
        # Where the imagined rollouts write the planned actions: the env's own key.
        self._env_action_key = self._env_action(env, action_key)
        self._action_dim = action_dim(self.action_spec, env.batch_size)
        self.planning_horizon = planning_horizon
        self.search = search
        _check_reward_key(type(self).__name__, env, reward_key)
        self.reward_key = reward_key
        self.reset_key = reset_key
        low, high, centre = search_bounds(self.action_spec, self._action_dim, bounds)
        self.register_buffer("_low", low, persistent=False)
        self.register_buffer("_high", high, persistent=False)
        self.register_buffer("_centre", centre, persistent=False)
        # A compiled direct rollout, or None (eager). Not ``self.compile``: nn.Module has one.
        # It closes over this planner's env, so a copy (deepcopy, pickle) compiles its own.
        self._compile_mode: str | None = compile_mode
        self._compiled = compile
        self._rollout: RolloutReturns | None = (
            compiled_rollout(env, mode=compile_mode) if compile else None
        )
        # A buffer, so that ``planner.to(device)`` moves the warm start with the planner.
        self.register_buffer("_previous_mean", None, persistent=False)
        # Whether the caller marks episode starts (reset() called) or was warned it does not.
        self._starts_known = False
        self.last_plan: TensorDict | None = None
        """The last call's plan: ``action_sequence``, ``return``, ``mean``, ``std``, and the
        per-iteration ``iteration_best_return`` / ``iteration_mean_return``."""

    def _env_action(self, env: EnvBase, action_key: NestedKey) -> NestedKey:
        """The env's action the planner plans: ``action_key`` when the env has it (its spec
        then replaces TorchRL's ``env.action_spec``, a Composite when the env's action is
        not under ``"action"``), else the env's one action, with a warning (the key only
        names the output, as in TorchRL's planners, which a typo also gives)."""
        actions = [unravel_key(key) for key in env.full_action_spec.keys(True, True)]
        if unravel_key(action_key) in actions:
            self.action_spec = env.full_action_spec[action_key]
            return action_key
        warnings.warn(
            f"action_key {action_key!r} is not an action of the planning env "
            f"{type(env).__name__} ({actions}): the planner plans the env's action and "
            f"writes it under {action_key!r}.",
            UserWarning,
            stacklevel=3,
        )
        return actions[0] if len(actions) == 1 else action_key

    @classmethod
    def _search_config(
        cls, optim_steps: int, num_candidates: int, top_k: int | None, options: dict[str, Any]
    ) -> SearchConfig:
        """The :class:`SearchConfig` of the constructor's arguments, checked for the method."""
        unknown = sorted(set(options) - set(METHOD_FIELDS[cls.search_method]))
        if unknown:
            raise TypeError(
                f"{cls.__name__} has no option {', '.join(map(repr, unknown))}; "
                f"its options are {', '.join(METHOD_FIELDS[cls.search_method])}."
            )
        search = SearchConfig(
            num_candidates=num_candidates, top_k=top_k, optim_steps=optim_steps, **options
        )
        cls._check(search)
        return search

    @classmethod
    def _check(cls, search: SearchConfig) -> None:
        """:meth:`SearchConfig.check` for this method, and Grad's unused ``top_k`` (TorchRL's
        positional slot) kept to what the CEM planners accept, or ``None``."""
        search.check(cls.search_method)
        top_k, candidates = search.top_k, search.num_candidates
        if cls.search_method == "grad" and top_k is not None and not 1 <= top_k < candidates:
            raise ValueError(
                f"top_k ({top_k}) must be None or between 1 and num_candidates - 1 "
                f"({candidates - 1}); {cls.__name__} does not use it."
            )

    @classmethod
    def from_config(
        cls, env: EnvBase, planning_horizon: int, search: SearchConfig, **kwargs: Any
    ) -> SequencePlanner:
        """The planner of ``search``'s budget and of the fields its method reads; ``kwargs``
        are the constructor's other keywords (``bounds``, ``compile``, ...)."""
        options = {name: getattr(search, name) for name in METHOD_FIELDS[cls.search_method]}
        top_k = None if cls.search_method == "grad" else search.top_k
        return cls(
            env,
            planning_horizon,
            search.optim_steps,
            search.num_candidates,
            top_k,
            **options,
            **kwargs,
        )

    @property
    def init_std(self) -> float:
        return self.search.init_std

    @property
    def warm_start(self) -> bool:
        return self.search.warm_start

    @property
    def num_candidates(self) -> int:
        return self.search.num_candidates

    @num_candidates.setter
    def num_candidates(self, value: int) -> None:
        self._set_search(num_candidates=value)

    @property
    def top_k(self) -> int:
        return self.search.top_k

    @top_k.setter
    def top_k(self, value: int | None) -> None:
        self._set_search(top_k=value)

    @property
    def optim_steps(self) -> int:
        return self.search.optim_steps

    @optim_steps.setter
    def optim_steps(self, value: int) -> None:
        self._set_search(optim_steps=value)

    @property
    def planning_horizon(self) -> int:
        """H: planned steps (may be set between calls, as on TorchRL's planners)."""
        return self._planning_horizon

    @planning_horizon.setter
    def planning_horizon(self, value: int) -> None:
        check_planning_horizon(value)
        self._planning_horizon = value

    def _set_search(self, **changes: Any) -> None:
        """The budget set after construction (as TorchRL's planners allow), checked anew."""
        search = dataclasses.replace(self.search, **changes)
        self._check(search)
        self.search = search

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        if self._compiled:  # its graphs hold the original env: the copy compiles its own
            state["_rollout"] = None
        return state

    def plan_spec(self) -> Composite:
        """The spec of the diagnostics in :attr:`last_plan` that a policy passes on, per
        batch entry: ``action_sequence`` ``[H, A]``, ``return`` ``[]`` and the per-iteration
        ``iteration_best_return`` / ``iteration_mean_return`` ``[T]``."""
        device, dtype = self._centre.device, self.action_spec.dtype
        steps = (self.search.optim_steps,)

        def values(shape: tuple[int, ...]) -> Unbounded:
            return Unbounded(shape, device=device, dtype=dtype)

        return Composite(
            {
                "action_sequence": values((self.planning_horizon, self._action_dim)),
                "return": values(()),
                "iteration_best_return": values(steps),
                "iteration_mean_return": values(steps),
            },
            device=device,
        )

    def reset(self) -> None:
        """Forgets the previous plan: call at episode start when warm starting."""
        self._starts_known = True
        self._previous_mean = None
        self.last_plan = None

    def planning(self, tensordict: TensorDictBase) -> Tensor:
        if self.search_method != "cem" and torch.is_inference_mode_enabled():
            # Inference mode turns autograd off for good (enable_grad cannot undo it): the
            # gradient steps run outside it, on a clone of the input (normal tensors).
            with torch.inference_mode(False):
                return self._plan(tensordict.clone())
        return self._plan(tensordict)

    def _plan(self, tensordict: TensorDictBase) -> Tensor:
        mean, std = self._initial_distribution(tensordict)
        if self._compiled and self._rollout is None:  # a copy's first call
            self._rollout = compiled_rollout(self.env, mode=self._compile_mode)
        objective = env_objective(
            self.env,
            tensordict,
            reward_key=self.reward_key,
            action_key=self._env_action_key,
            rollout=self._rollout,
        )
        plan = optimize_sequences(
            objective,
            mean,
            std,
            self.search,
            method=self.search_method,
            low=self._low,
            high=self._high,
        )
        self.last_plan = plan
        if self.warm_start:
            self._previous_mean = plan["mean"]
        return plan["action_sequence"][..., 0, :]

    @property
    def action_key(self) -> NestedKey:
        return self.out_keys[0]

    def _initial_distribution(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """The Gaussian a call starts from, ``[*batch, H, A]``; warm start shifts the last mean."""
        env_batch = tuple(self.env.batch_size)
        if env_batch and tuple(tensordict.batch_size)[-len(env_batch) :] != env_batch:
            raise ValueError(
                f"{type(self).__name__} plans in an env of batch size {env_batch}: its input's "
                f"batch size {tuple(tensordict.batch_size)} must end with it."
            )
        shape = (*tensordict.batch_size, self.planning_horizon, self._action_dim)
        dtype = self.action_spec.dtype
        mean = self._centre.to(dtype).expand(shape)
        std = torch.full(shape, self.init_std, dtype=dtype, device=mean.device)
        previous = self._previous_mean
        if not self.warm_start or previous is None or previous.shape != mean.shape:
            return mean.clone(), std
        # Shift by one step: the plan's tail becomes the head, the last step starts afresh.
        shifted = torch.cat([previous[..., 1:, :], mean[..., -1:, :]], dim=-2)
        started = tensordict.get(self.reset_key, None)
        if started is None:
            self._warn_no_reset()
            return shifted, std
        if started.numel() != tensordict.batch_size.numel():
            raise ValueError(
                f"{self.reset_key!r} has shape {list(started.shape)}: it holds one flag per "
                f"entry of the input's batch {list(tensordict.batch_size)} (shape [*batch] or "
                "[*batch, 1], as InitTracker writes it)."
            )
        started = started.reshape(*tensordict.batch_size, 1, 1)
        return torch.where(started, mean, shifted), std

    def _warn_no_reset(self) -> None:
        """Warns once that a warm start cannot tell episodes apart (TorchRL's planners keep no
        state between calls, so a loop written for them gives no start flag)."""
        if self._starts_known:
            return
        self._starts_known = True
        warnings.warn(
            f"{type(self).__name__} warm-starts from its previous plan, but its input has no "
            f"{self.reset_key!r} entry and reset() was never called: a new episode would start "
            "from the last episode's plan. Add torchrl.envs.InitTracker() to the env, call "
            "planner.reset() at each episode start, or pass warm_start=False.",
            WarmStartWithoutResetWarning,
            stacklevel=2,
        )


def _check_env(planner: str, env: EnvBase) -> None:
    """Refuses a batched env the search cannot score ``[*batch, G]`` candidates in."""
    if env.batch_size and not has_direct_rollout(env):
        raise ValueError(
            f"{planner} scores candidates with env.rollout, which takes only "
            f"inputs of the env's batch size {tuple(env.batch_size)}, not the "
            "[*batch, candidates] the search needs: give the env batch_size [] (it is "
            "batch-unlocked), or a rollout_returns(tensordict, actions) method."
        )


def _check_reward_key(planner: str, env: EnvBase, reward_key: NestedKey) -> None:
    """Refuses, for an env with a direct rollout, a ``reward_key`` given other than its
    reward: the direct rollout scores the env's own reward, so the key would be ignored (the
    default is taken as no choice, whatever the env's reward is called). Through
    ``env.rollout`` any entry of the rollout may be the objective (a transform's
    ``episode_reward``, an observation), and a missing one is named at the first call."""
    if not has_direct_rollout(env) or unravel_key(reward_key) == ("next", "reward"):
        return  # the default names no choice: the direct rollout's reward is the env's
    rewards = [unravel_key(("next", reward)) for reward in env.reward_keys]
    if unravel_key(reward_key) not in rewards:
        raise ValueError(
            f"{planner}'s reward_key {reward_key!r} is not the reward of the planning env "
            f"{type(env).__name__} ({rewards}), whose direct rollout (rollout_returns) "
            "scores that reward only."
        )
