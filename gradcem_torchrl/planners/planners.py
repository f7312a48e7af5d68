"""Grad+CEM and its two baselines, CEM and Grad, as TorchRL MPC planners.

Reference: Bharadhwaj, Xie and Shkurti, "Model-Predictive Control via Cross-Entropy
and Gradient-Based Optimization", L4DC 2020.
"""

from __future__ import annotations

from tensordict import NestedKey
from torchrl.envs import EnvBase

from gradcem_torchrl.planners.ascent import GradientOptimizer
from gradcem_torchrl.planners.base import Bounds, SequencePlanner
from gradcem_torchrl.planners.search import ActOn, Rank, SearchConfig

__all__ = ["CEMPlanner", "GradCEMPlanner", "GradPlanner"]


class GradCEMPlanner(SequencePlanner):
    """Grad+CEM: the cross-entropy method interleaved with gradient ascent (Algorithm 1).

    Each of the ``optim_steps`` (T) iterations samples ``num_candidates`` (G) action
    sequences from a per-time-step diagonal Gaussian (first iteration: ``N(centre,
    init_std²)``), takes ``grad_steps`` (J) gradient-ascent steps on the predicted return
    of all of them through the differentiable environment, ranks them, refits the
    Gaussian to the ``top_k`` (K) best, and replaces only the bottom ``G - K`` with fresh
    samples: the elites stay in the population and keep being refined. The planner acts
    on the first action of the best sequence whose return was evaluated.

    Gradients are taken with respect to the actions only, with gradients enabled inside
    the planner, so it works in a :class:`~torchrl.collectors.Collector` (whose rollout runs
    under ``torch.no_grad()``) and never writes ``.grad`` on model parameters. An
    environment with a ``rollout_returns(tensordict, actions)`` method is scored through
    it; others through ``env.rollout``.

    Reference: Bharadhwaj, Xie and Shkurti, "Model-Predictive Control via Cross-Entropy and
    Gradient-Based Optimization", L4DC 2020.

    Args:
        env (EnvBase): a batch-unlocked environment with a differentiable step.
        planning_horizon (int): H, the length of the planned sequences.
        optim_steps (int): T, the search iterations.
        num_candidates (int): G, the population size.
        top_k (int): K, the elites the Gaussian is refitted to (``1 <= K < G``).
        reward_key (NestedKey): the reward key of ``env.rollout``. Defaults to
            ``("next", "reward")``.
        action_key (NestedKey): where the action is written. Defaults to ``"action"``.

    Keyword Args:
        grad_steps (int): J, gradient steps per iteration. Defaults to ``1``.
        optimizer (str): ``"sgd"`` (the paper's text), ``"rmsprop"`` (the authors' code) or
            ``"adam"``. Defaults to ``"adam"`` (chosen on the tuning data: the toy task in
            MPC mode and the shipped cartpole model; ``planner_settings("authors")`` gives
            the authors' RMSprop).
        lr (float): gradient learning rate. Defaults to ``0.1``.
        max_grad_norm (float or None): clips each time step's action-gradient to this
            norm, as the authors' code does; ``None`` disables it. Defaults to ``1.0``.
        rank (str): ``"rescore"`` evaluates after the gradient steps before ranking, as
            Algorithm 1 does; ``"stale"`` ranks by the returns computed before the step,
            as the authors' code does (one rollout fewer per iteration). Defaults to
            ``"rescore"``.
        init_std (float): the initial standard deviation. Defaults to ``1.0``.
        min_std (float): lower bound of the refitted standard deviation. Defaults to ``0``.
        act_on (str): ``"best"`` acts on the best sequence whose return was evaluated;
            ``"final"`` on what the authors' code acts on (the slot ranked first last, after
            its last gradient step). Defaults to ``"best"``.
        grad_top (int, optional): ``None`` takes the gradient steps on all G candidates, as
            Algorithm 1 does; ``M`` scores the population first and steps only its best M
            (one forward pass over G and J gradient passes over M per iteration). Defaults
            to ``None``.
        reset_redrawn (bool): redrawn candidates start with fresh optimiser state;
            ``False`` keeps the replaced slot's state, as the authors' code does. Defaults
            to ``True``.
        warm_start (bool): start each call from the previous call's final mean shifted by
            one step (reset with :meth:`reset`, or per batch entry where the input's
            ``reset_key`` is ``True``). Defaults to ``True``.
        bounds (str): ``"clamp"`` keeps every candidate inside a bounded action spec;
            ``"none"`` leaves bounds to the environment (the returned action is still
            projected onto the spec). Defaults to ``"clamp"``.
        reset_key (NestedKey): the episode-start flag read for warm starts. Defaults to
            ``"is_init"`` (:class:`~torchrl.envs.transforms.InitTracker`).
        compile (bool): score through :func:`torch.compile` of the env's direct rollout
            (``rollout_returns``; see :func:`~gradcem_torchrl.planners.compiled_rollout`).
            The first calls compile; results match the eager path up to float rounding.
            Defaults to ``False``.
        compile_mode (str, optional): the :func:`torch.compile` mode, e.g.
            ``"reduce-overhead"`` for CUDA graphs on a GPU. Defaults to ``None`` (its default).

    Examples:
        >>> import torch
        >>> from gradcem_torchrl import GradCEMPlanner, PointMassEnv
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> env = PointMassEnv.single_obstacle(dims=2)
        >>> planner = GradCEMPlanner(env, 50, 10, 20, 4)
        >>> td = planner(env.reset())
        >>> td["action"].shape, planner.last_plan["action_sequence"].shape
        (torch.Size([2]), torch.Size([50, 2]))
    """

    def __init__(
        self,
        env: EnvBase,
        planning_horizon: int,
        optim_steps: int,
        num_candidates: int,
        top_k: int,
        reward_key: NestedKey = ("next", "reward"),
        action_key: NestedKey = "action",
        *,
        grad_steps: int = 1,
        optimizer: GradientOptimizer = "adam",
        lr: float = 0.1,
        max_grad_norm: float | None = 1.0,
        rank: Rank = "rescore",
        init_std: float = 1.0,
        min_std: float = 0.0,
        act_on: ActOn = "best",
        grad_top: int | None = None,
        reset_redrawn: bool = True,
        warm_start: bool = True,
        bounds: Bounds = "clamp",
        reset_key: NestedKey = "is_init",
        compile: bool = False,
        compile_mode: str | None = None,
    ) -> None:
        if grad_steps < 1:
            raise ValueError(
                f"GradCEMPlanner needs grad_steps >= 1 (use CEMPlanner for 0), got {grad_steps}."
            )
        search = SearchConfig(
            num_candidates=num_candidates,
            top_k=top_k,
            iterations=optim_steps,
            grad_steps=grad_steps,
            resample="bottom",
            rank=rank,
            optimizer=optimizer,
            lr=lr,
            max_grad_norm=max_grad_norm,
            min_std=min_std,
            act_on=act_on,
            grad_top=grad_top,
            reset_redrawn=reset_redrawn,
        )
        super().__init__(
            env,
            planning_horizon,
            search,
            init_std=init_std,
            warm_start=warm_start,
            bounds=bounds,
            reward_key=reward_key,
            action_key=action_key,
            reset_key=reset_key,
            compile=compile,
            compile_mode=compile_mode,
        )


class CEMPlanner(SequencePlanner):
    """The cross-entropy method, with the conventions of :class:`GradCEMPlanner`.

    Each of the ``optim_steps`` iterations samples ``num_candidates`` action sequences from
    a per-time-step diagonal Gaussian, scores them, and refits the Gaussian to the
    ``top_k`` best. Unlike TorchRL's ``CEMPlanner`` it acts on the best evaluated sequence,
    can warm start, scores through an environment's direct rollout when it has one,
    expands only the planning env's keys over candidates, and gives no NaN with
    ``top_k=1`` (the refitted standard deviation is the population one, floored at
    ``min_std``). No gradients are taken, so any batch-unlocked environment will do.

    Reference: Rubinstein, "The cross-entropy method for combinatorial and continuous
    optimization", 1999; as used by PlaNet (Hafner et al., 2019) and as the baseline of
    Bharadhwaj, Xie and Shkurti, L4DC 2020.

    Args:
        env (EnvBase): a batch-unlocked environment.
        planning_horizon (int): H, the length of the planned sequences.
        optim_steps (int): T, the search iterations.
        num_candidates (int): G, the population size.
        top_k (int): K, the elites (``1 <= K < G``).
        reward_key, action_key (NestedKey): as in :class:`GradCEMPlanner`.

    Keyword Args:
        keep_elites (bool): keep the top K in the population and redraw only the bottom
            ``G - K`` (Grad+CEM with ``lr=0`` is exactly this). Defaults to ``False``: all
            G are redrawn, as in classic CEM.
        act_on (str): ``"best"`` acts on the best evaluated sequence; ``"final"`` on the
            final refitted mean, never evaluated, as TorchRL's ``CEMPlanner``, PlaNet and
            the authors' code do. Defaults to ``"best"``.
        init_std, min_std, warm_start, bounds, reset_key, compile, compile_mode: as in
            :class:`GradCEMPlanner`.

    Examples:
        >>> import torch
        >>> from gradcem_torchrl import CEMPlanner, PointMassEnv
        >>> env = PointMassEnv.single_obstacle(dims=3)
        >>> planner = CEMPlanner(env, 50, 10, 20, 4)
        >>> planner(env.reset())["action"].shape
        torch.Size([3])
    """

    def __init__(
        self,
        env: EnvBase,
        planning_horizon: int,
        optim_steps: int,
        num_candidates: int,
        top_k: int,
        reward_key: NestedKey = ("next", "reward"),
        action_key: NestedKey = "action",
        *,
        keep_elites: bool = False,
        init_std: float = 1.0,
        min_std: float = 0.0,
        act_on: ActOn = "best",
        warm_start: bool = True,
        bounds: Bounds = "clamp",
        reset_key: NestedKey = "is_init",
        compile: bool = False,
        compile_mode: str | None = None,
    ) -> None:
        search = SearchConfig(
            num_candidates=num_candidates,
            top_k=top_k,
            iterations=optim_steps,
            grad_steps=0,
            resample="bottom" if keep_elites else "all",
            min_std=min_std,
            act_on=act_on,
        )
        super().__init__(
            env,
            planning_horizon,
            search,
            init_std=init_std,
            warm_start=warm_start,
            bounds=bounds,
            reward_key=reward_key,
            action_key=action_key,
            reset_key=reset_key,
            compile=compile,
            compile_mode=compile_mode,
        )


class GradPlanner(SequencePlanner):
    """Grad: independent gradient ascents on ``num_candidates`` random action sequences.

    The paper's gradient baseline: sample G sequences once from ``N(centre, init_std²)``,
    take ``optim_steps × grad_steps`` gradient-ascent steps on each (no distribution
    update, no resampling), and act on the best sequence whose return was evaluated.

    Reference: Bharadhwaj, Xie and Shkurti, L4DC 2020, Section 4 ("Grad").

    Args:
        env (EnvBase): a batch-unlocked environment with a differentiable step.
        planning_horizon (int): H, the length of the planned sequences.
        optim_steps (int): T, the iterations.
        num_candidates (int): G, the independent starts.
        top_k (int, optional): accepted for drop-in compatibility with the CEM planners'
            positional signature and otherwise unused (Grad keeps every start); when given,
            it must still be a valid ``1 <= top_k < num_candidates``.
        reward_key, action_key (NestedKey): as in :class:`GradCEMPlanner`.

    Keyword Args:
        grad_steps, optimizer, lr, max_grad_norm, rank, init_std, act_on, warm_start, bounds,
            reset_key, compile, compile_mode: as in
            :class:`GradCEMPlanner`. With ``rank="rescore"`` the final sequences are
            evaluated once more after the last step; with ``"stale"`` they are not.

    Examples:
        >>> import torch
        >>> from gradcem_torchrl import GradPlanner, PointMassEnv
        >>> env = PointMassEnv.single_obstacle(dims=2)
        >>> planner = GradPlanner(env, 50, 10, 20)
        >>> planner(env.reset().expand(4).clone())["action"].shape
        torch.Size([4, 2])
    """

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
        grad_steps: int = 1,
        optimizer: GradientOptimizer = "adam",
        lr: float = 0.1,
        max_grad_norm: float | None = 1.0,
        rank: Rank = "rescore",
        init_std: float = 1.0,
        act_on: ActOn = "best",
        warm_start: bool = True,
        bounds: Bounds = "clamp",
        reset_key: NestedKey = "is_init",
        compile: bool = False,
        compile_mode: str | None = None,
    ) -> None:
        if grad_steps < 1:
            raise ValueError(f"GradPlanner needs grad_steps >= 1, got {grad_steps}.")
        if top_k is not None and not 1 <= top_k < num_candidates:
            raise ValueError(
                f"top_k ({top_k}) must be None or between 1 and num_candidates - 1 "
                f"({num_candidates - 1}); GradPlanner does not use it."
            )
        search = SearchConfig(
            num_candidates=num_candidates,
            top_k=1,
            iterations=optim_steps,
            grad_steps=grad_steps,
            resample="none",
            rank=rank,
            optimizer=optimizer,
            lr=lr,
            max_grad_norm=max_grad_norm,
            act_on=act_on,
        )
        super().__init__(
            env,
            planning_horizon,
            search,
            init_std=init_std,
            warm_start=warm_start,
            bounds=bounds,
            reward_key=reward_key,
            action_key=action_key,
            reset_key=reset_key,
            compile=compile,
            compile_mode=compile_mode,
        )
