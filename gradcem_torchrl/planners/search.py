"""The optimiser of Grad+CEM, CEM and Grad, separate from any environment.

:func:`optimize_sequences` maximises any differentiable objective that maps action
sequences ``[*batch, G, H, A]`` to returns ``[*batch, G]``. The planners wrap an
environment into such an objective; tests use analytic functions.

Reference: Bharadhwaj, Xie and Shkurti, "Model-Predictive Control via Cross-Entropy
and Gradient-Based Optimization", L4DC 2020, Algorithm 1.
"""

from __future__ import annotations

import math
import numbers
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

__all__ = [
    "METHODS",
    "METHOD_FIELDS",
    "Method",
    "NonDifferentiableObjectiveError",
    "Objective",
    "SearchConfig",
    "optimize_sequences",
]


Method = Literal["gradcem", "cem", "grad"]
Rank = Literal["rescore", "stale"]
ActOn = Literal["best", "final"]
METHODS: tuple[str, ...] = ("gradcem", "cem", "grad")


@dataclass(frozen=True)
class SearchConfig:
    """How the planners search: every hyper-parameter of Grad+CEM, CEM and Grad, once.

    The defaults are PlaNet's budget and the library's settings (``SETTINGS["default"]``:
    Adam, lr 0.1, warm start; chosen on the tuning data, see the README's receding-horizon
    section). Each method reads its own fields (see :data:`METHOD_FIELDS`); ``init_std`` and
    ``warm_start`` are read by the planners around :func:`optimize_sequences`.
    """

    num_candidates: int = 1000
    """G: action sequences in the population."""
    top_k: int | None = 100
    """K: elites the Gaussian is refitted to (CEM and Grad+CEM; Grad has none)."""
    optim_steps: int = 10
    """T: search iterations."""
    grad_steps: int = 1
    """J: gradient-ascent steps on the population per iteration (Grad and Grad+CEM)."""
    optimizer: GradientOptimizer = "adam"
    """Gradient rule: ``sgd`` (the paper's text), ``rmsprop`` (the authors' code) or ``adam``."""
    lr: float = 0.1
    """Gradient-ascent learning rate."""
    max_grad_norm: float | None = 1.0
    """Per-time-step clip on the action-gradient norm; ``None`` disables clipping."""
    rank: Rank = "rescore"
    """``rescore`` evaluates after the gradient steps before ranking (Algorithm 1);
    ``stale`` ranks by the returns computed before the last step (the authors' code)."""
    init_std: float = 1.0
    """Standard deviation of the Gaussian a planner call starts from."""
    min_std: float = 0.0
    """Lower bound of the refitted standard deviation (CEM and Grad+CEM)."""
    keep_elites: bool = False
    """CEM only: keep the top K in the population and redraw the bottom ``G - K`` (Grad+CEM
    with ``lr=0`` is exactly this) instead of redrawing all G."""
    act_on: ActOn = "best"
    """``best``: the best sequence whose return was evaluated during the search (Algorithm
    1's "highest model return"). ``final``: what the authors' code acts on: for CEM the
    final refitted mean, for Grad and Grad+CEM the slot ranked first by the last ranking,
    after its last (with ``rank="stale"``: unevaluated) gradient step."""
    grad_top: int | None = None
    """Grad+CEM: ``None`` takes the gradient steps on all G candidates (Algorithm 1); ``M``
    scores the population first and steps only its best M (then rescores them, or keeps
    their pre-step returns with ``rank="stale"``): per iteration one forward pass over G and
    J gradient passes over M, instead of J gradient passes over G."""
    reset_redrawn: bool = True
    """Grad+CEM: redrawn candidates start with fresh optimiser state. ``False`` keeps the
    state of the slot they replace, as the authors' single ``torch.optim.RMSprop`` over the
    whole population does."""
    warm_start: bool = True
    """Planners start each call from the previous call's final mean shifted by one step."""

    def __post_init__(self) -> None:
        _check_positive(num_candidates=self.num_candidates, optim_steps=self.optim_steps)
        _check_integers(top_k=self.top_k, grad_steps=self.grad_steps, grad_top=self.grad_top)
        _check_finite(lr=self.lr, max_grad_norm=self.max_grad_norm, init_std=self.init_std)
        _check_finite(min_std=self.min_std)
        if self.top_k is not None and self.top_k < 1:
            raise ValueError(f"top_k must be at least 1, got {self.top_k}.")
        if self.grad_steps < 0:
            raise ValueError(f"grad_steps must be non-negative, got {self.grad_steps}.")
        _check_choice("gradient optimiser", self.optimizer, ("sgd", "rmsprop", "adam"))
        _check_choice("rank mode", self.rank, ("rescore", "stale"))
        _check_choice("act_on", self.act_on, ("best", "final"))
        if self.lr < 0:
            raise ValueError(f"The learning rate must be non-negative, got {self.lr}.")
        if self.max_grad_norm is not None and self.max_grad_norm <= 0:
            raise ValueError(f"max_grad_norm must be positive or None, got {self.max_grad_norm}.")
        if self.init_std <= 0:
            raise ValueError(f"init_std must be positive, got {self.init_std}.")
        if self.min_std < 0:
            raise ValueError(f"min_std must be non-negative, got {self.min_std}.")
        if self.grad_top is not None and not 1 <= self.grad_top <= self.num_candidates:
            raise ValueError(
                f"grad_top must be between 1 and num_candidates ({self.num_candidates}) or "
                f"None, got {self.grad_top}."
            )

    def check(self, method: Method) -> None:
        """Raises the ``ValueError`` of a configuration that ``method`` cannot run."""
        _check_choice("search method", method, METHODS)
        if method != "grad" and self.top_k is None:
            raise ValueError(f"{method} needs top_k (K, the elites), got None.")
        if method != "grad" and self.top_k >= self.num_candidates:
            raise ValueError(
                f"top_k ({self.top_k}) must be smaller than num_candidates "
                f"({self.num_candidates}): the elites are a strict subset of the population."
            )
        if method != "cem" and self.grad_steps < 1:
            raise ValueError(
                f"{method} needs grad_steps >= 1 (use the method 'cem' for 0), "
                f"got {self.grad_steps}."
            )


METHOD_FIELDS: dict[str, tuple[str, ...]] = {
    "gradcem": (
        *("grad_steps", "optimizer", "lr", "max_grad_norm", "rank", "init_std", "min_std"),
        *("act_on", "grad_top", "reset_redrawn", "warm_start"),
    ),
    "cem": ("init_std", "min_std", "keep_elites", "act_on", "warm_start"),
    "grad": (
        *("grad_steps", "optimizer", "lr", "max_grad_norm", "rank", "init_std", "act_on"),
        "warm_start",
    ),
}
"""The :class:`SearchConfig` fields each method reads, besides its budget (G, K, T)."""


def _check_positive(**values: int) -> None:
    _check_integers(**values)
    for name, value in values.items():
        if value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value}.")


def _check_integers(**values: int | None) -> None:
    """Each value is an int (not a bool) or ``None``."""
    for name, value in values.items():
        integral = isinstance(value, numbers.Integral) and not isinstance(value, bool)
        if value is not None and not integral:
            raise ValueError(f"{name} must be an integer, got {value!r}.")


def _check_finite(**values: float | None) -> None:
    """Each value is a finite real number or ``None`` (NaN passes every comparison)."""
    for name, value in values.items():
        if value is not None and not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value}.")


def _check_choice(what: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"Unknown {what} {value!r}: choose one of {choices}.")


@dataclass(frozen=True)
class _Schedule:
    """What a method does each iteration: which candidates it redraws, how many steps."""

    resample: Literal["bottom", "all", "none"]
    grad_steps: int

    @classmethod
    def of(cls, method: Method, config: SearchConfig) -> _Schedule:
        if method == "gradcem":
            return cls("bottom", config.grad_steps)
        if method == "cem":
            return cls("bottom" if config.keep_elites else "all", 0)
        return cls("none", config.grad_steps)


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
        >>> config = SearchConfig(num_candidates=20, top_k=4, optim_steps=10, optimizer="sgd")
        >>> plan = optimize_sequences(objective, torch.zeros(3, 2), torch.ones(3, 2), config)
        >>> plan["action_sequence"].shape, bool(plan["return"] > -0.01)
        (torch.Size([3, 2]), True)
    """
    config.check(method)
    schedule = _Schedule.of(method, config)
    with torch.no_grad():  # only the gradient steps record a graph (see Scorer)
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
        elif config.grad_top is None:
            returns = _ascend(scorer, actions, None, steps, config, clamp, ascent, best)
        else:
            returns = _ascend_top(scorer, actions, steps, config, clamp, ascent, best)
        # Score phase: rank by fresh returns (Algorithm 1) or by the pre-step ones.
        last = iteration == config.optim_steps - 1
        needs_ranking = schedule.resample != "none" or last
        rescored = steps > 0 and config.grad_top is not None and config.rank == "rescore"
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
    stats = torch.stack(history, -2)  # [*batch, T, 2]
    acted, acted_return = best.actions, best.returns
    if config.act_on == "final":
        acted, acted_return = _final(scorer, actions, returns, mean, steps)
    return TensorDict(
        {
            "action_sequence": acted,
            "return": acted_return,
            "mean": mean if schedule.resample != "none" else acted,
            "std": std,
            "iteration_best_return": stats[..., 0],
            "iteration_mean_return": stats[..., 1],
        },
        batch_size=mean.shape[:batch_dims],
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
    steps: int,
    config: SearchConfig,
    clamp: Clamp,
    ascent: ActionAscent,
    best: RunningBest,
) -> Tensor:
    """Scores all G, takes the J steps on the best ``grad_top`` only, writes them back.

    Returns the population's returns ``[*batch, G]``: the stepped candidates' rescored ones
    (``rank="rescore"``) or their pre-step ones (``"stale"``).
    """
    returns = scorer.evaluate(actions)  # [*batch, G]
    best.update(actions, returns)
    top = returns.topk(config.grad_top, dim=-1).indices  # [*batch, M]
    chosen = gather(actions, top)  # [*batch, M, H, A], a copy
    chosen_returns = _ascend(scorer, chosen, top, steps, config, clamp, ascent, best)
    if config.rank == "rescore":
        chosen_returns = scorer.evaluate(chosen)
        best.update(chosen, chosen_returns)
    scatter_candidates(actions, top, chosen, inplace=True)
    return returns.scatter(-1, top, chosen_returns)
