"""The search's operations on a population of action sequences ``[*batch, G, H, A]``.

Sampling from the per-time-step diagonal Gaussian, redrawing some candidates, picking
candidates by index, clamping to the action bounds, and keeping the best evaluated
sequence: what :func:`~gradcem_torchrl.planners.search.optimize_sequences` does between
scoring the population and stepping it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from gradcem_torchrl.planners.ascent import ActionAscent, scatter_candidates

__all__ = ["Clamp", "RunningBest", "bounds", "first_ranked", "gather", "resample", "sample"]

Clamp = Callable[[Tensor], Tensor]
"""Projects a population onto the action bounds, in place."""


class RunningBest:
    """The best evaluated sequence so far per batch entry.

    Args:
        batch (torch.Size): the batch shape ``[*batch]``.
        sequence (torch.Size): one sequence's shape ``[H, A]``.
        like (Tensor): a tensor whose dtype and device the state takes.

    Examples:
        >>> best = RunningBest(torch.Size([2]), torch.Size([3, 1]), torch.zeros(1))
        >>> best.update(torch.arange(12.0).view(2, 2, 3, 1), torch.tensor([[0.0, 1.0], [5.0, 2.0]]))
        >>> best.returns, best.actions[:, 0, 0]
        (tensor([1., 5.]), tensor([3., 6.]))
    """

    def __init__(self, batch: torch.Size, sequence: torch.Size, like: Tensor) -> None:
        self.actions = like.new_zeros(*batch, *sequence)  # [*batch, H, A]
        self.returns = like.new_full(batch, -torch.inf)  # [*batch]

    def update(self, actions: Tensor, returns: Tensor) -> None:
        """Keeps the best of ``actions`` ``[*batch, G, H, A]`` where it beats the best so far."""
        value, index = returns.max(dim=-1)  # [*batch]
        improved = value > self.returns
        candidate = gather(actions, index.unsqueeze(-1)).squeeze(-3)  # [*batch, H, A]
        self.actions = torch.where(improved[..., None, None], candidate, self.actions)
        self.returns = torch.where(improved, value, self.returns)


def sample(mean: Tensor, std: Tensor, n: int) -> Tensor:
    """``n`` draws per batch entry: ``[*batch, H, A]`` → ``[*batch, n, H, A]``.

    Examples:
        >>> sample(torch.zeros(2, 3, 1), torch.ones(2, 3, 1), 5).shape
        torch.Size([2, 5, 3, 1])
    """
    noise = torch.randn(*mean.shape[:-2], n, *mean.shape[-2:], dtype=mean.dtype, device=mean.device)
    return noise.mul_(std.unsqueeze(-3)).add_(mean.unsqueeze(-3))


def resample(
    actions: Tensor,
    mean: Tensor,
    std: Tensor,
    replace: Tensor | None,
    clamp: Clamp,
    ascent: ActionAscent | None,
) -> Tensor:
    """Redraws the candidates ``replace`` (``[*batch, n]``; ``None``: all) from the Gaussian,
    in place, and forgets their gradient-ascent state when ``ascent`` is given."""
    if replace is None:
        if ascent is not None:
            ascent.reset()
        return clamp(sample(mean, std, actions.shape[-3]))
    if ascent is not None:
        ascent.reset(replace)
    fresh = clamp(sample(mean, std, replace.shape[-1]))  # [*batch, G - K, H, A]
    return scatter_candidates(actions, replace, fresh, inplace=True)


def gather(actions: Tensor, index: Tensor) -> Tensor:
    """Candidates ``index`` (``[*batch, n]``) of ``actions`` ``[*batch, G, H, A]``, a copy.

    Examples:
        >>> gather(torch.arange(6.0).view(1, 3, 2, 1), torch.tensor([[2, 0]]))[..., 0]
        tensor([[[4., 5.],
                 [0., 1.]]])
    """
    expanded = index[..., None, None].expand(*index.shape, *actions.shape[-2:])
    return actions.gather(index.dim() - 1, expanded)


def first_ranked(actions: Tensor, returns: Tensor) -> Tensor:
    """The slot with the highest last ranking return, as it is now (after its last
    gradient step): what the authors' Grad and Grad+CEM act on. ``[*batch, H, A]``."""
    first = returns.argmax(dim=-1, keepdim=True)  # [*batch, 1]
    return gather(actions, first).squeeze(-3)


def bounds(low: Tensor | None, high: Tensor | None) -> Clamp:
    """Clamps a population in place (populations are the search's own tensors).

    Examples:
        >>> bounds(torch.tensor(-1.0), torch.tensor(1.0))(torch.tensor([-3.0, 0.5, 2.0]))
        tensor([-1.0000,  0.5000,  1.0000])
    """
    if low is None and high is None:
        return lambda actions: actions
    return lambda actions: actions.clamp_(low, high)
