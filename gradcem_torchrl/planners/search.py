"""The optimiser of Grad+CEM, CEM and Grad, separate from any environment.

:func:`optimize_sequences` maximises any differentiable objective that maps action
sequences ``[*batch, G, H, A]`` to returns ``[*batch, G]``. The planners wrap an
environment into such an objective; tests use analytic functions.

Reference: Bharadhwaj, Xie and Shkurti, "Model-Predictive Control via Cross-Entropy
and Gradient-Based Optimization", L4DC 2020, Algorithm 1.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict
from torch import Tensor

from gradcem_torchrl.planners.ascent import (
    ActionAscent,
    GradientOptimizer,
    clip_per_step,
    scatter_candidates,
)
from gradcem_torchrl.planners.scoring import NonDifferentiableObjectiveError, Objective, Scorer

__all__ = [
    "NonDifferentiableObjectiveError",
    "Objective",
    "SearchConfig",
    "optimize_sequences",
]


Resample = Literal["bottom", "all", "none"]
Rank = Literal["rescore", "stale"]
ActOn = Literal["best", "final"]
_Clamp = Callable[[Tensor], Tensor]


@dataclass(frozen=True)
class SearchConfig:
    """Hyper-parameters of the population search; see :func:`optimize_sequences`."""

    num_candidates: int
    """G: action sequences in the population."""
    top_k: int
    """K: elites the Gaussian is refitted to."""
    iterations: int
    """T: search iterations."""
    grad_steps: int = 1
    """J: gradient-ascent steps on the whole population per iteration (0: pure CEM)."""
    resample: Resample = "bottom"
    """Which candidates are redrawn each iteration: the bottom ``G - K`` (Grad+CEM),
    ``all`` (CEM), or ``none`` (Grad: no distribution update)."""
    rank: Rank = "rescore"
    """``rescore`` evaluates after the gradient steps before ranking (Algorithm 1);
    ``stale`` ranks by the returns computed before the last step (the authors' code)."""
    optimizer: GradientOptimizer = "adam"
    """Gradient-ascent rule."""
    lr: float = 0.1
    """Gradient-ascent learning rate."""
    max_grad_norm: float | None = 1.0
    """Per-time-step clip on the action-gradient norm; ``None`` disables clipping."""
    min_std: float = 0.0
    """Lower bound of the refitted standard deviation."""
    act_on: ActOn = "best"
    """``best``: the best sequence whose return was evaluated during the search (Algorithm
    1's "highest model return"). ``final``: what the authors' code acts on: for CEM the
    final refitted mean, for Grad and Grad+CEM the slot ranked first by the last ranking,
    after its last (with ``rank="stale"``: unevaluated) gradient step."""
    grad_top: int | None = None
    """``None``: the gradient steps are taken on all G candidates (Algorithm 1). ``M``: the
    population is scored first and only its best M take the J steps (then are rescored, or
    keep their pre-step returns with ``rank="stale"``): per iteration one forward pass over G
    and J gradient passes over M, instead of J gradient passes over G."""
    reset_redrawn: bool = True
    """Redrawn candidates start with fresh optimiser state. ``False`` keeps the state of
    the slot they replace, as the authors' single ``torch.optim.RMSprop`` over the whole
    population does."""

    def __post_init__(self) -> None:
        if self.top_k < 1:
            raise ValueError(f"top_k must be at least 1, got {self.top_k}.")
        if self.resample != "none" and self.top_k >= self.num_candidates:
            raise ValueError(
                f"top_k ({self.top_k}) must be smaller than num_candidates "
                f"({self.num_candidates}): the elites are a strict subset of the population."
            )
        if self.num_candidates < 1 or self.iterations < 1:
            raise ValueError(
                f"num_candidates and optim_steps must be positive, got "
                f"{self.num_candidates} and {self.iterations}."
            )
        if self.grad_steps < 0:
            raise ValueError(f"grad_steps must be non-negative, got {self.grad_steps}.")
        if self.resample not in ("bottom", "all", "none"):
            raise ValueError(f"Unknown resample mode {self.resample!r}.")
        if self.rank not in ("rescore", "stale"):
            raise ValueError(f"Unknown rank mode {self.rank!r}: use 'rescore' or 'stale'.")
        if self.resample == "none" and self.grad_steps == 0:
            raise ValueError("A search with neither resampling nor gradient steps does nothing.")
        if self.optimizer not in ("sgd", "rmsprop", "adam"):
            raise ValueError(
                f"Unknown gradient optimiser {self.optimizer!r}: use 'sgd', 'rmsprop' or 'adam'."
            )
        if self.lr < 0:
            raise ValueError(f"The learning rate must be non-negative, got {self.lr}.")
        if self.max_grad_norm is not None and self.max_grad_norm <= 0:
            raise ValueError(f"max_grad_norm must be positive or None, got {self.max_grad_norm}.")
        if self.min_std < 0:
            raise ValueError(f"min_std must be non-negative, got {self.min_std}.")
        if self.grad_top is not None and not 1 <= self.grad_top <= self.num_candidates:
            raise ValueError(
                f"grad_top must be between 1 and num_candidates ({self.num_candidates}) or "
                f"None, got {self.grad_top}."
            )
        if self.grad_top is not None and self.grad_steps == 0:
            raise ValueError("grad_top needs gradient steps (grad_steps >= 1).")
        if self.act_on not in ("best", "final"):
            raise ValueError(f"Unknown act_on {self.act_on!r}: use 'best' or 'final'.")


def optimize_sequences(
    objective: Objective,
    mean: Tensor,
    std: Tensor,
    config: SearchConfig,
    *,
    low: Tensor | None = None,
    high: Tensor | None = None,
) -> TensorDict:
    """Maximises ``objective`` over action sequences by CEM, gradient ascent, or both.

    Each of the ``T`` iterations: (re)sample candidates from the per-time-step diagonal
    Gaussian, take ``J`` gradient-ascent steps on all of them, rank, refit the Gaussian to
    the top ``K``, and mark the bottom candidates for replacement. The best sequence whose
    return was actually evaluated is kept throughout.

    Args:
        objective (Objective): returns ``[*batch, G]`` of action sequences ``[*batch, G, H, A]``.
        mean (Tensor): the initial mean ``[*batch, H, A]``.
        std (Tensor): the initial standard deviation ``[*batch, H, A]``.
        config (SearchConfig): the search hyper-parameters.
        low, high (Tensor, optional): action bounds broadcastable to ``[A]``; candidates are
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
        >>> config = SearchConfig(num_candidates=20, top_k=4, iterations=10, optimizer="sgd")
        >>> plan = optimize_sequences(objective, torch.zeros(3, 2), torch.ones(3, 2), config)
        >>> plan["action_sequence"].shape, bool(plan["return"] > -0.01)
        (torch.Size([3, 2]), True)
    """
    with torch.no_grad():  # only the gradient steps record a graph (see Scorer)
        return _search(Scorer(objective), mean, std, config, _bounds(low, high))


def _search(
    scorer: Scorer, mean: Tensor, std: Tensor, config: SearchConfig, clamp: _Clamp
) -> TensorDict:
    """The loop of :func:`optimize_sequences`; populations are updated in place."""
    num_candidates, horizon_dims = config.num_candidates, mean.shape[-2:]
    batch_dims = mean.dim() - 2
    # Sample phase: the initial population, [*batch, G, H, A].
    actions = clamp(_sample(mean, std, num_candidates))
    ascent = ActionAscent(config.optimizer, config.lr, actions) if config.grad_steps else None
    best = _RunningBest(actions.shape[:batch_dims], horizon_dims, actions)
    history: list[Tensor] = []
    replace: Tensor | None = None  # [*batch, G - K] candidates to redraw, or None: all
    for iteration in range(config.iterations):
        if iteration > 0 and config.resample != "none":
            reset = ascent if config.reset_redrawn else None
            actions = _resample(actions, mean, std, replace, clamp, reset)
        # Gradient phase: J ascent steps on every candidate (or on the scored best M).
        if config.grad_top is None:
            returns = _ascend(scorer, actions, None, config, clamp, ascent, best)
        else:
            returns = _ascend_top(scorer, actions, config, clamp, ascent, best)
        # Score phase: rank by fresh returns (Algorithm 1) or by the pre-step ones.
        last = iteration == config.iterations - 1
        needs_ranking = config.resample != "none" or last
        rescored = config.grad_top is not None and config.rank == "rescore"
        if returns is None or (config.rank == "rescore" and needs_ranking and not rescored):
            returns = scorer.evaluate(actions)
            best.update(actions, returns)
        history.append(torch.stack([returns.amax(-1), returns.mean(-1)], -1))
        # Refit phase: the Gaussian follows the top K.
        if config.resample != "none":
            order = returns.argsort(dim=-1, descending=True)  # [*batch, G]
            elites = _gather(actions, order[..., : config.top_k])  # [*batch, K, H, A]
            mean = elites.mean(-3)
            std = elites.std(-3, correction=0).clamp_min(config.min_std)
            replace = order[..., config.top_k :] if config.resample == "bottom" else None
    scorer.raise_on_nan()
    if bool((best.returns == -torch.inf).any()):
        raise FloatingPointError(
            "Every evaluated action sequence had a return of -inf (or the objective's states "
            "diverged): there is no plan to act on."
        )
    stats = torch.stack(history, -2)  # [*batch, T, 2]
    acted, acted_return = best.actions, best.returns
    if config.act_on == "final":
        acted = _final_sequence(actions, returns, mean, config)
        # Scored once, for the diagnostics only: the choice above never looked at it.
        acted_return = scorer.evaluate(acted.unsqueeze(-3)).squeeze(-1)
        scorer.raise_on_nan()
    return TensorDict(
        {
            "action_sequence": acted,
            "return": acted_return,
            "mean": mean if config.resample != "none" else acted,
            "std": std,
            "iteration_best_return": stats[..., 0],
            "iteration_mean_return": stats[..., 1],
        },
        batch_size=mean.shape[:batch_dims],
    )


def _ascend(
    scorer: Scorer,
    actions: Tensor,
    index: Tensor | None,
    config: SearchConfig,
    clamp: _Clamp,
    ascent: ActionAscent | None,
    best: _RunningBest,
) -> Tensor | None:
    """J gradient steps on ``actions`` in place (the candidates ``index`` of the population,
    or all); returns the returns before the last step (``None`` without gradient steps)."""
    returns = None
    for _ in range(config.grad_steps):
        returns, grad = scorer.value_and_grad(actions)
        best.update(actions, returns)
        if config.max_grad_norm is not None:
            grad = clip_per_step(grad, config.max_grad_norm)
        clamp(ascent.step(actions, grad, index=index, inplace=True))
    return returns


def _ascend_top(
    scorer: Scorer,
    actions: Tensor,
    config: SearchConfig,
    clamp: _Clamp,
    ascent: ActionAscent,
    best: _RunningBest,
) -> Tensor:
    """Scores all G, takes the J steps on the best ``grad_top`` only, writes them back.

    Returns the population's returns ``[*batch, G]``: the stepped candidates' rescored ones
    (``rank="rescore"``) or their pre-step ones (``"stale"``).
    """
    returns = scorer.evaluate(actions)  # [*batch, G]
    best.update(actions, returns)
    top = returns.topk(config.grad_top, dim=-1).indices  # [*batch, M]
    chosen = _gather(actions, top)  # [*batch, M, H, A], a copy
    chosen_returns = _ascend(scorer, chosen, top, config, clamp, ascent, best)
    if config.rank == "rescore":
        chosen_returns = scorer.evaluate(chosen)
        best.update(chosen, chosen_returns)
    scatter_candidates(actions, top, chosen, inplace=True)
    return returns.scatter(-1, top, chosen_returns)


def _final_sequence(actions: Tensor, returns: Tensor, mean: Tensor, config: SearchConfig) -> Tensor:
    """What the authors' code acts on (``act_on="final"``), ``[*batch, H, A]``.

    CEM: the last refitted mean. Grad and Grad+CEM: the slot with the highest last ranking
    return, as it is now (after its last gradient step).
    """
    if config.grad_steps == 0:
        return mean
    first = returns.argmax(dim=-1, keepdim=True)  # [*batch, 1]
    return _gather(actions, first).squeeze(-3)


class _RunningBest:
    """The best evaluated sequence so far per batch entry."""

    def __init__(self, batch: torch.Size, sequence: torch.Size, like: Tensor) -> None:
        self.actions = like.new_zeros(*batch, *sequence)  # [*batch, H, A]
        self.returns = like.new_full(batch, -torch.inf)  # [*batch]

    def update(self, actions: Tensor, returns: Tensor) -> None:
        value, index = returns.max(dim=-1)  # [*batch]
        improved = value > self.returns
        candidate = _gather(actions, index.unsqueeze(-1)).squeeze(-3)  # [*batch, H, A]
        self.actions = torch.where(improved[..., None, None], candidate, self.actions)
        self.returns = torch.where(improved, value, self.returns)


def _sample(mean: Tensor, std: Tensor, n: int) -> Tensor:
    """``n`` draws per batch entry: ``[*batch, H, A]`` → ``[*batch, n, H, A]``."""
    noise = torch.randn(*mean.shape[:-2], n, *mean.shape[-2:], dtype=mean.dtype, device=mean.device)
    return noise.mul_(std.unsqueeze(-3)).add_(mean.unsqueeze(-3))


def _resample(
    actions: Tensor,
    mean: Tensor,
    std: Tensor,
    replace: Tensor | None,
    clamp: _Clamp,
    ascent: ActionAscent | None,
) -> Tensor:
    """Resample phase: redraws the candidates ``replace`` (or all) from the Gaussian."""
    if replace is None:
        if ascent is not None:
            ascent.reset()
        return clamp(_sample(mean, std, actions.shape[-3]))
    if ascent is not None:
        ascent.reset(replace)
    fresh = clamp(_sample(mean, std, replace.shape[-1]))  # [*batch, G - K, H, A]
    return scatter_candidates(actions, replace, fresh, inplace=True)


def _gather(actions: Tensor, index: Tensor) -> Tensor:
    """Candidates ``index`` (``[*batch, n]``) of ``actions`` ``[*batch, G, H, A]``."""
    expanded = index[..., None, None].expand(*index.shape, *actions.shape[-2:])
    return actions.gather(index.dim() - 1, expanded)


def _bounds(low: Tensor | None, high: Tensor | None) -> _Clamp:
    """Clamps a population in place (populations are the search's own tensors)."""
    if low is None and high is None:
        return lambda actions: actions
    return lambda actions: actions.clamp_(low, high)
