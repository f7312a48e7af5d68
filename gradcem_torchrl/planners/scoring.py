"""Scoring a population: calls the objective, takes action-gradients, counts what went wrong.

The search (:mod:`gradcem_torchrl.planners.search`) sees the objective only through
:class:`Scorer`, which checks each result's shape and counts NaN returns and non-finite
gradients on the device, reporting them once the search is over.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["NonDifferentiableObjectiveError", "Objective", "Scorer"]

Objective = Callable[[Tensor], Tensor]
"""Maps action sequences ``[*batch, G, H, A]`` to returns ``[*batch, G]``."""


class NonDifferentiableObjectiveError(RuntimeError):
    """Raised when a gradient planner's objective does not depend differentiably on actions."""


class Scorer:
    """Calls the objective, checks its shape, and counts NaN returns and non-finite
    action-gradients on the device.

    They are reported once, at the end of the search, so that an accelerator is not made to
    wait for the host after every evaluation.
    """

    def __init__(self, objective: Objective) -> None:
        self._objective = objective
        self._nan_count: Tensor | None = None
        self._bad_grad_count: Tensor | None = None
        self._scored = 0
        self._graded = 0

    def evaluate(self, actions: Tensor) -> Tensor:
        return self._checked(self._objective(actions), actions)

    def value_and_grad(self, actions: Tensor) -> tuple[Tensor, Tensor]:
        """Returns and their gradient w.r.t. the actions only (parameters get no ``.grad``)."""
        with torch.enable_grad():
            leaf = actions.detach().requires_grad_(True)
            returns = self._objective(leaf)
            if not returns.requires_grad:
                raise NonDifferentiableObjectiveError(
                    "The planning objective's returns do not depend differentiably on the "
                    "actions: a gradient planner (GradCEMPlanner, GradPlanner) needs an "
                    "environment whose step is differentiable (use CEMPlanner for "
                    "non-differentiable environments), and returns that depend on the "
                    "actions within the planning horizon (with planning_horizon=1 and a "
                    "reward of the state before the action they do not)."
                )
            (grad,) = torch.autograd.grad(returns.sum(), leaf, allow_unused=True)
        if grad is None:  # the returns depend on parameters, not on the actions
            raise NonDifferentiableObjectiveError(
                "The planning objective's returns do not depend on the actions (their graph "
                "reaches other tensors only): a gradient planner needs returns that are a "
                "differentiable function of the actions."
            )
        bad = grad.isfinite().logical_not_().sum()
        self._bad_grad_count = bad if self._bad_grad_count is None else self._bad_grad_count + bad
        self._graded += grad.numel()
        return self._checked(returns.detach(), actions), grad

    def raise_on_nan(self) -> None:
        """Raises :class:`FloatingPointError` for NaN returns or non-finite gradients seen."""
        if self._nan_count is not None and bool(self._nan_count):
            raise FloatingPointError(
                f"The objective returned NaN for {int(self._nan_count)} of {self._scored} "
                "evaluated action sequences; check the model (or the environment) for "
                "diverging states."
            )
        if self._bad_grad_count is not None and bool(self._bad_grad_count):
            raise FloatingPointError(
                f"The action-gradient of the objective was NaN or infinite in "
                f"{int(self._bad_grad_count)} of {self._graded} entries although the returns "
                "were not NaN (e.g. sqrt or log in a masked torch.where branch); the gradient "
                "steps would have moved the plans to NaN."
            )

    def _checked(self, returns: Tensor, actions: Tensor) -> Tensor:
        if returns.shape != actions.shape[:-2]:
            raise ValueError(
                f"The objective returned shape {tuple(returns.shape)} for actions of shape "
                f"{tuple(actions.shape)}; expected {tuple(actions.shape[:-2])} ([*batch, G])."
            )
        count = returns.isnan().sum()
        self._nan_count = count if self._nan_count is None else self._nan_count + count
        self._scored += returns.numel()
        return returns
