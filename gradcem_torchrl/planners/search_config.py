"""What the planners' search is told: :class:`SearchConfig`, every hyper-parameter of
Grad+CEM, CEM and Grad once, checked when it is built, and the fields each method reads."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Literal

from gradcem_torchrl.planners.ascent import GradientOptimizer

__all__ = [
    "METHODS",
    "METHOD_FIELDS",
    "ActOn",
    "Method",
    "Rank",
    "SearchConfig",
    "check_planning_horizon",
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
    with ``lr=0`` and ``act_on="best"`` is exactly this) instead of redrawing all G."""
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

    def check(self, method: Method, *, name: str | None = None) -> None:
        """Raises the ``ValueError`` of a configuration that ``method`` cannot run (``name``:
        the planner the message names, if not the method: TorchRL's CEM checks as ``cem``)."""
        _check_choice("search method", method, METHODS)
        if method != "grad" and self.top_k is None:
            raise ValueError(f"{name or method} needs top_k (K, the elites), got None.")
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


def check_planning_horizon(planning_horizon: int) -> None:
    """Raises the ``ValueError`` of a horizon H that is not a positive integer."""
    integral = isinstance(planning_horizon, numbers.Integral)
    if not integral or isinstance(planning_horizon, bool) or planning_horizon < 1:
        raise ValueError(f"planning_horizon must be a positive integer, got {planning_horizon!r}.")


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
        if value is None:
            continue
        if not isinstance(value, numbers.Real) or isinstance(value, bool):
            raise ValueError(f"{name} must be a number, got {value!r}.")
        if not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value}.")


def _check_choice(what: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"Unknown {what} {value!r}: choose one of {choices}.")
