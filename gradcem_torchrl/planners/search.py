"""The optimiser of Grad+CEM, CEM and Grad, separate from any environment.

:func:`optimize_sequences` maximises any differentiable objective that maps action
sequences ``[*batch, G, H, A]`` to returns ``[*batch, G]``. The planners wrap an
environment into such an objective; tests use analytic functions.

Reference: Bharadhwaj, Xie and Shkurti, "Model-Predictive Control via Cross-Entropy
and Gradient-Based Optimization", L4DC 2020, Algorithm 1.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict
from torch import Tensor

from gradcem_torchrl.planners.ascent import (
    ActionAscent,
    clip_per_step,
    scatter_candidates,
)
from gradcem_torchrl.planners.population import (
    Clamp,
    RunningBest,
    bounds,
    first_ranked,
    gather,
    resample,
    sample,
)
from gradcem_torchrl.planners.scoring import NonDifferentiableObjectiveError, Objective, Scorer
from gradcem_torchrl.planners.search_config import (
    METHOD_FIELDS,
    METHODS,
    Method,
    SearchConfig,
)

__all__ = [
    "METHODS",
    "METHOD_FIELDS",
    "Method",
    "NonDifferentiableObjectiveError",
    "Objective",
    "SearchConfig",
    "optimize_sequences",
]


@dataclass(frozen=True)
class _Schedule:
    """What a method does each iteration: which candidates it redraws, how many steps, on
    how many of them (``grad_top``: the best M, Grad+CEM only; ``None``: all)."""

    resample: Literal["bottom", "all", "none"]
    grad_steps: int
    grad_top: int | None = None

    @classmethod
    def of(cls, method: Method, config: SearchConfig) -> _Schedule:
        if method == "gradcem":
            return cls("bottom", config.grad_steps, config.grad_top)
        if method == "cem":
            return cls("bottom" if config.keep_elites else "all", 0)
        return cls("none", config.grad_steps)


def _check_distribution(mean: Tensor, std: Tensor) -> None:
    """The Gaussian's mean and std are both ``[*batch, H, A]``."""
    if mean.ndim < 2:
        raise ValueError(
            f"mean has shape {list(mean.shape)}: it is [*batch, H, A], a horizon of action "
            "vectors (a one-step plan of one action is [1, 1])."
        )
    if std.shape != mean.shape:
        raise ValueError(
            f"std has shape {list(std.shape)} and mean {list(mean.shape)}: both are [*batch, H, A]."
        )


def _check_bounds(mean: Tensor, **named: Tensor | None) -> None:
    """Bounds are a scalar, ``[A]`` (shared) or ``[*batch, 1, 1, A]`` (one per batch entry):
    one of another shape would broadcast along the horizon or the candidates."""
    batch, actions = tuple(mean.shape[:-2]), mean.shape[-1]
    for name, bound in named.items():
        if bound is None or bound.ndim == 0:
            continue
        shape = tuple(bound.shape)
        lead = shape[:-3]  # aligned with the batch's last dims, as broadcasting aligns them
        per_entry = (
            bound.ndim >= 3
            and shape[-3:-1] == (1, 1)
            and len(lead) <= len(batch)
            and all(b in (1, m) for b, m in zip(lead, batch[len(batch) - len(lead) :], strict=True))
        )
        if shape[-1] in (1, actions) and (bound.ndim == 1 or per_entry):
            continue
        raise ValueError(
            f"{name} has shape {list(shape)}: bounds are [A] = [{actions}] (shared) or "
            f"[*batch, 1, 1, A] = {[*batch, 1, 1, actions]} (one per batch entry); bounds per "
            "time step or candidate are not taken ([B, A] would read as [H, A])."
        )


def optimize_sequences(
    objective: Objective,
    mean: Tensor,
    std: Tensor,
    config: SearchConfig,
    *,
    method: Method = "gradcem",
    low: Tensor | None = None,
    high: Tensor | None = None,
) -> TensorDict:
    """Maximises ``objective`` over action sequences by CEM, gradient ascent, or both.

    Each of the ``T`` iterations of Grad+CEM: (re)sample candidates from the per-time-step
    diagonal Gaussian, take ``J`` gradient-ascent steps on all of them, rank, refit the
    Gaussian to the top ``K``, and mark the bottom ``G - K`` for replacement. CEM takes no
    gradient steps and redraws all G (or, with ``keep_elites``, the bottom ``G - K``); Grad
    never refits nor redraws. The best sequence whose return was actually evaluated is kept
    throughout.

    Args:
        objective (Objective): returns ``[*batch, G]`` of action sequences ``[*batch, G, H, A]``.
        mean (Tensor): the initial mean ``[*batch, H, A]``.
        std (Tensor): the initial standard deviation ``[*batch, H, A]``.
        config (SearchConfig): the search hyper-parameters.
        method (str): ``"gradcem"`` (Algorithm 1), ``"cem"`` or ``"grad"``.
        low, high (Tensor, optional): action bounds broadcastable to ``[*batch, G, H, A]``
            (``[A]``, or ``[*batch, 1, 1, A]`` for bounds per batch entry); candidates are
            clamped to them after every sampling and gradient step.

    Returns:
        a TensorDict of batch ``[*batch]`` with ``action_sequence`` ``[*batch, H, A]`` (the best
        evaluated sequence, or with ``act_on="final"`` the authors' choice), ``return``
        ``[*batch]`` (its return under the objective), ``mean`` and ``std``
        ``[*batch, H, A]`` (the final distribution; for Grad, the mean is the acted sequence),
        and ``iteration_best_return`` / ``iteration_mean_return`` ``[*batch, T]``.

    Raises:
        FloatingPointError: when the objective returned NaN, its action-gradient was NaN or
            infinite, or every return was -inf; these are counted on the device and reported
            once the search is over, so that a GPU never waits for the host.
        NonDifferentiableObjectiveError: when gradient steps are asked of an objective that
            does not depend differentiably on the actions.

    Runs under ``torch.no_grad()`` except for the gradient steps, which differentiate
    w.r.t. the actions only; the population is sampled, stepped, clamped and resampled
    in place.

    Examples:
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> target = torch.tensor([0.5, -0.5])
        >>> objective = lambda a: -((a - target) ** 2).sum((-2, -1))  # [*b, G, H, A] -> [*b, G]
        >>> config = SearchConfig(num_candidates=20, top_k=4, optim_steps=10, optimizer="sgd")
        >>> plan = optimize_sequences(objective, torch.zeros(3, 2), torch.ones(3, 2), config)
        >>> plan["action_sequence"].shape, bool(plan["return"] > -0.01)
        (torch.Size([3, 2]), True)
    """
    config.check(method)
    _check_distribution(mean, std)
    _check_bounds(mean, low=low, high=high)
    schedule = _Schedule.of(method, config)
    with contextlib.ExitStack() as modes:
        if schedule.grad_steps and torch.is_inference_mode_enabled():
            # Inference mode turns autograd off for good (enable_grad cannot undo it): the
            # search runs outside it, on normal copies of its inputs.
            modes.enter_context(torch.inference_mode(False))
            mean, std = mean.clone(), std.clone()
            low, high = (None if b is None else b.clone() for b in (low, high))
        modes.enter_context(torch.no_grad())  # only the gradient steps record a graph (Scorer)
        return _search(Scorer(objective), mean, std, config, schedule, bounds(low, high))


def _search(
    scorer: Scorer,
    mean: Tensor,
    std: Tensor,
    config: SearchConfig,
    schedule: _Schedule,
    clamp: Clamp,
) -> TensorDict:
    """The loop of :func:`optimize_sequences`; populations are updated in place."""
    num_candidates, horizon_dims = config.num_candidates, mean.shape[-2:]
    batch_dims = mean.dim() - 2
    # Sample phase: the initial population, [*batch, G, H, A].
    actions = clamp(sample(mean, std, num_candidates))
    steps = schedule.grad_steps
    ascent = ActionAscent(config.optimizer, config.lr, actions) if steps else None
    best = RunningBest(actions.shape[:batch_dims], horizon_dims, actions)
    history: list[Tensor] = []
    replace: Tensor | None = None  # [*batch, G - K] candidates to redraw, or None: all
    for iteration in range(config.optim_steps):
        if iteration > 0 and schedule.resample != "none":
            reset = ascent if config.reset_redrawn else None
            actions = resample(actions, mean, std, replace, clamp, reset)
        # Gradient phase: J ascent steps on every candidate (or on the scored best M).
        if steps == 0:
            returns = None
        elif schedule.grad_top is None:
            returns = _ascend(scorer, actions, None, steps, config, clamp, ascent, best)
        else:
            top = schedule.grad_top
            returns = _ascend_top(scorer, actions, top, steps, config, clamp, ascent, best)
        # Score phase: rank by fresh returns (Algorithm 1) or by the pre-step ones.
        last = iteration == config.optim_steps - 1
        needs_ranking = schedule.resample != "none" or last
        rescored = steps > 0 and schedule.grad_top is not None and config.rank == "rescore"
        if returns is None or (config.rank == "rescore" and needs_ranking and not rescored):
            returns = scorer.evaluate(actions)
            best.update(actions, returns)
        history.append(torch.stack([returns.amax(-1), returns.mean(-1)], -1))
        # Refit phase: the Gaussian follows the top K.
        if schedule.resample != "none":
            mean, std, replace = _refit(actions, returns, config, schedule)
    scorer.raise_on_nan()
    if bool((best.returns == -torch.inf).any()):
        raise FloatingPointError(
            "Every evaluated action sequence had a return of -inf (or the objective's states "
            "diverged): there is no plan to act on."
        )
    # Act phase: the best sequence evaluated (or the final population's, act_on="final").
    acted, acted_return = best.actions, best.returns
    if config.act_on == "final":
        acted, acted_return = _final(scorer, actions, returns, mean, steps)
    refitted = schedule.resample != "none"
    return _plan(acted, acted_return, mean if refitted else acted, std, history)


def _plan(
    actions: Tensor, returns: Tensor, mean: Tensor, std: Tensor, history: list[Tensor]
) -> TensorDict:
    """The search's result over ``[*batch]``: the sequence to act on ``[*batch, H, A]``, its
    return, the last Gaussian, and the best and mean return of each iteration
    ``[*batch, T]`` (``history``: one ``[*batch, 2]`` per iteration)."""
    stats = torch.stack(history, -2)  # [*batch, T, 2]
    return TensorDict(
        {
            "action_sequence": actions,
            "return": returns,
            "mean": mean,
            "std": std,
            "iteration_best_return": stats[..., 0],
            "iteration_mean_return": stats[..., 1],
        },
        batch_size=returns.shape,
    )


def _refit(
    actions: Tensor, returns: Tensor, config: SearchConfig, schedule: _Schedule
) -> tuple[Tensor, Tensor, Tensor | None]:
    """The Gaussian of the top K (mean, std ``[*batch, H, A]``) and the candidates to redraw
    next (``[*batch, G - K]``, or ``None``: all)."""
    order = returns.argsort(dim=-1, descending=True)  # [*batch, G]
    elites = gather(actions, order[..., : config.top_k])  # [*batch, K, H, A]
    mean = elites.mean(-3)
    std = elites.std(-3, correction=0).clamp_min(config.min_std)
    replace = order[..., config.top_k :] if schedule.resample == "bottom" else None
    return mean, std, replace


def _final(
    scorer: Scorer, actions: Tensor, returns: Tensor, mean: Tensor, steps: int
) -> tuple[Tensor, Tensor]:
    """``act_on="final"``: the authors' choice (CEM's mean, or the first-ranked slot after its
    last step) and its return, scored once for the diagnostics only (the choice never
    looked at it)."""
    acted = mean if steps == 0 else first_ranked(actions, returns)
    acted_return = scorer.evaluate(acted.unsqueeze(-3)).squeeze(-1)
    scorer.raise_on_nan()
    return acted, acted_return


def _ascend(
    scorer: Scorer,
    actions: Tensor,
    index: Tensor | None,
    steps: int,
    config: SearchConfig,
    clamp: Clamp,
    ascent: ActionAscent,
    best: RunningBest,
) -> Tensor:
    """``steps`` (J >= 1) gradient steps on ``actions`` in place (the candidates ``index`` of
    the population, or all); returns the returns before the last step."""
    for _ in range(steps):
        returns, grad = scorer.value_and_grad(actions)
        best.update(actions, returns)
        if config.max_grad_norm is not None:
            grad = clip_per_step(grad, config.max_grad_norm)
        clamp(ascent.step(actions, grad, index=index, inplace=True))
    return returns


def _ascend_top(
    scorer: Scorer,
    actions: Tensor,
    grad_top: int,
    steps: int,
    config: SearchConfig,
    clamp: Clamp,
    ascent: ActionAscent,
    best: RunningBest,
) -> Tensor:
    """Scores all G, takes the J steps on the best ``grad_top`` (M) only, writes them back.

    Returns the population's returns ``[*batch, G]``: the stepped candidates' rescored ones
    (``rank="rescore"``) or their pre-step ones (``"stale"``).
    """
    returns = scorer.evaluate(actions)  # [*batch, G]
    best.update(actions, returns)
    top = returns.topk(grad_top, dim=-1).indices  # [*batch, M]
    chosen = gather(actions, top)  # [*batch, M, H, A], a copy
    chosen_returns = _ascend(scorer, chosen, top, steps, config, clamp, ascent, best)
    if config.rank == "rescore":
        chosen_returns = scorer.evaluate(chosen)
        best.update(chosen, chosen_returns)
    scatter_candidates(actions, top, chosen, inplace=True)
    return returns.scatter(-1, top, chosen_returns)
