"""Gradient ascent on a population of action sequences.

The population changes between iterations (Grad+CEM replaces its bottom ``G - K``
sequences with fresh samples), so the optimiser keeps its state per candidate and
can forget the state of replaced candidates. The update rules are those of
:class:`torch.optim.SGD`, :class:`torch.optim.RMSprop` and :class:`torch.optim.Adam`
with their default hyper-parameters, in the ascent direction.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

__all__ = ["ActionAscent", "GradientOptimizer", "clip_per_step", "scatter_candidates"]

GradientOptimizer = Literal["sgd", "rmsprop", "adam"]

_RMSPROP_ALPHA = 0.99
_ADAM_BETAS = (0.9, 0.999)
_EPS = 1e-8


def clip_per_step(grad: Tensor, max_norm: float) -> Tensor:
    """Rescales each time step's action-gradient to an L2 norm of at most ``max_norm``.

    Args:
        grad (Tensor): gradients of shape ``[*batch, G, H, A]``.
        max_norm (float): the largest norm allowed for one time step's ``[A]`` vector.
    """
    norm = grad.norm(dim=-1, keepdim=True)
    return grad * (max_norm / (norm + 1e-6)).clamp(max=1.0)


def scatter_candidates(
    population: Tensor, index: Tensor, values: Tensor | float, *, inplace: bool = False
) -> Tensor:
    """Writes ``values`` into the candidates ``index`` of ``population``.

    Args:
        population (Tensor): ``[*batch, G, *rest]``, candidates on dim ``len(batch)``.
        index (Tensor): ``[*batch, n]`` candidate indices.
        values (Tensor or float): ``[*batch, n, *rest]`` or a scalar.

    Keyword Args:
        inplace (bool): write into ``population`` itself. Defaults to ``False`` (a copy).

    Examples:
        >>> population = torch.zeros(2, 4, 3)
        >>> scatter_candidates(population, torch.tensor([[1], [3]]), 1.0).sum((0, 2))
        tensor([0., 3., 0., 3.])
    """
    dim = index.dim() - 1
    rest = population.shape[dim + 1 :]
    index = index.reshape(*index.shape, *(1,) * len(rest)).expand(*index.shape, *rest)
    if not isinstance(values, Tensor):
        values = torch.full(index.shape, values, dtype=population.dtype, device=population.device)
    if inplace:
        return population.scatter_(dim, index, values)
    return population.scatter(dim, index, values)


def _take(state: Tensor | None, index: Tensor) -> Tensor | None:
    """The candidates ``index`` (``[*batch, n]``) of a state ``[*batch, G, ...]``, a copy."""
    if state is None:
        return None
    dim = index.dim() - 1
    rest = state.shape[dim + 1 :]
    expanded = index.reshape(*index.shape, *(1,) * len(rest)).expand(*index.shape, *rest)
    return state.gather(dim, expanded)


class ActionAscent:
    """Per-candidate gradient-ascent optimiser over action sequences ``[*batch, G, H, A]``.

    Args:
        kind (str): ``"sgd"``, ``"rmsprop"`` or ``"adam"``.
        lr (float): the learning rate (``β`` in the paper).
        like (Tensor): a population tensor whose shape, dtype and device the state takes.

    Examples:
        >>> actions = torch.zeros(4, 3, 2)
        >>> ascent = ActionAscent("sgd", lr=0.5, like=actions)
        >>> ascent.step(actions, torch.ones_like(actions))[0, 0]
        tensor([0.5000, 0.5000])
    """

    def __init__(self, kind: GradientOptimizer, lr: float, like: Tensor) -> None:
        if kind not in ("sgd", "rmsprop", "adam"):
            raise ValueError(
                f"Unknown gradient optimiser {kind!r}: use 'sgd', 'rmsprop' or 'adam'."
            )
        if lr < 0:
            raise ValueError(f"The learning rate must be non-negative, got {lr}.")
        self.kind = kind
        self.lr = lr
        self._square_avg = torch.zeros_like(like) if kind != "sgd" else None
        self._exp_avg = torch.zeros_like(like) if kind == "adam" else None
        # Adam's step counter per candidate, so replaced candidates restart their bias correction.
        self._count = torch.zeros_like(like[..., :1, :1]) if kind == "adam" else None

    def step(
        self,
        actions: Tensor,
        grad: Tensor,
        *,
        index: Tensor | None = None,
        inplace: bool = False,
    ) -> Tensor:
        """Returns the actions moved along ``grad`` (ascent). Updates the internal state.

        With ``index`` (``[*batch, n]``), ``actions`` and ``grad`` are ``[*batch, n, H, A]``:
        the candidates ``index`` of the population, whose state alone is used and updated.
        With ``inplace``, ``actions`` itself is moved and returned.
        """
        if index is None:
            update = self._update(grad, self._square_avg, self._exp_avg, self._count)
        else:
            full = (self._square_avg, self._exp_avg, self._count)
            parts = [_take(state, index) for state in full]
            update = self._update(grad, *parts)
            for state, part in zip(full, parts, strict=True):
                if state is not None:
                    scatter_candidates(state, index, part, inplace=True)
        return actions.add_(update) if inplace else actions + update

    def _update(
        self,
        grad: Tensor,
        square_avg: Tensor | None,
        exp_avg: Tensor | None,
        count: Tensor | None,
    ) -> Tensor:
        """The step for ``grad``; updates the given state tensors in place."""
        if self.kind == "sgd":
            return self.lr * grad
        square_avg.lerp_(grad.square(), 1 - self._beta2)
        if self.kind == "rmsprop":
            return self.lr * grad / (square_avg.sqrt() + _EPS)
        beta1, beta2 = _ADAM_BETAS
        count.add_(1)
        exp_avg.lerp_(grad, 1 - beta1)
        step_size = self.lr / (1 - beta1**count)
        denom = square_avg.sqrt() / (1 - beta2**count).sqrt() + _EPS
        return step_size * exp_avg / denom

    def reset(self, index: Tensor | None = None) -> None:
        """Forgets the state of the candidates ``index`` (``[*batch, n]``), or of all."""
        for state in (self._square_avg, self._exp_avg, self._count):
            if state is None:
                continue
            if index is None:
                state.zero_()
            else:
                scatter_candidates(state, index, 0.0, inplace=True)

    @property
    def _beta2(self) -> float:
        return _RMSPROP_ALPHA if self.kind == "rmsprop" else _ADAM_BETAS[1]
