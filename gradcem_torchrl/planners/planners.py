"""Grad+CEM and its two baselines, CEM and Grad, as TorchRL MPC planners.

Reference: Bharadhwaj, Xie and Shkurti, "Model-Predictive Control via Cross-Entropy
and Gradient-Based Optimization", L4DC 2020.
"""

from __future__ import annotations

from gradcem_torchrl.planners.base import SequencePlanner

__all__ = ["CEMPlanner", "GradCEMPlanner", "GradPlanner"]


class GradCEMPlanner(SequencePlanner):
    """Grad+CEM: the cross-entropy method interleaved with gradient ascent (Algorithm 1).

    Each of the ``optim_steps`` (T) iterations samples ``num_candidates`` (G) action
    sequences from a per-time-step diagonal Gaussian (first iteration: ``N(centre,
    init_std²)``, or with ``warm_start`` the previous call's mean shifted by one step and
    ``init_std``), takes ``grad_steps`` (J) gradient-ascent steps on the predicted return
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
        grad_steps, optimizer, lr, max_grad_norm, rank, init_std, min_std, act_on, grad_top,
            reset_redrawn, warm_start: the search options, fields of ``SearchConfig``
            (each documented and defaulted there, once). ``planner_settings("authors")``
            gives the authors' code, ``"paper"`` the paper's text. Warm starts are reset
            with :meth:`reset`, or per batch entry where the input's ``reset_key`` is
            ``True``.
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

    search_method = "gradcem"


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
        init_std, min_std, keep_elites, act_on, warm_start: the search options, fields of
            ``SearchConfig``. ``keep_elites=True`` redraws only the bottom ``G - K``
            (Grad+CEM with ``lr=0`` and ``act_on="best"`` is exactly this);
            ``act_on="final"`` acts on the final
            refitted mean, never evaluated, as TorchRL's ``CEMPlanner``, PlaNet and the
            authors' code do. The gradient options are not CEM's: passing one is an error.
        bounds, reset_key, compile, compile_mode: as in :class:`GradCEMPlanner`.

    Examples:
        >>> import torch
        >>> from gradcem_torchrl import CEMPlanner, PointMassEnv
        >>> env = PointMassEnv.single_obstacle(dims=3)
        >>> planner = CEMPlanner(env, 50, 10, 20, 4)
        >>> planner(env.reset())["action"].shape
        torch.Size([3])
    """

    search_method = "cem"


class GradPlanner(SequencePlanner):
    """Grad: independent gradient ascents on ``num_candidates`` random action sequences.

    The paper's gradient baseline: sample G sequences once from ``N(centre, init_std²)``
    (with ``warm_start``, centred on the previous call's mean shifted by one step), take
    ``optim_steps × grad_steps`` gradient-ascent steps on each (no distribution update, no
    resampling), and act on the best sequence whose return was evaluated.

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
        grad_steps, optimizer, lr, max_grad_norm, rank, init_std, act_on, warm_start: the
            search options, fields of ``SearchConfig``. With ``rank="rescore"`` the
            final sequences are evaluated once more after the last step; with ``"stale"``
            they are not.
        bounds, reset_key, compile, compile_mode: as in :class:`GradCEMPlanner`.

    Examples:
        >>> import torch
        >>> from gradcem_torchrl import GradPlanner, PointMassEnv
        >>> env = PointMassEnv.single_obstacle(dims=2)
        >>> planner = GradPlanner(env, 50, 10, 20)
        >>> planner(env.reset().expand(4).clone())["action"].shape
        torch.Size([4, 2])
    """

    search_method = "grad"
