"""Trajectory bookkeeping of collected batches: run-unique ids, and who made which episode.

TorchRL numbers trajectories per collector (``("collector", "traj_ids")``): the workers of
one multi-process collector share a counter, but each Ray actor and each resumed session
starts again at 0. A :class:`~torchrl.data.SliceSampler` cuts trajectories where the id
changes between neighbouring steps of the storage, so two episodes with one id stored side
by side would be glued into one. The learner therefore renumbers every batch it stores
with ids that are unique over the whole run (:func:`renumber_trajectories`).
"""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase

__all__ = ["DONE_KEY", "TRAJ_KEY", "WORKER_KEY", "renumber_trajectories", "worker_episode_counts"]

TRAJ_KEY: NestedKey = ("collector", "traj_ids")
"""Where TorchRL's collectors put trajectory ids (and where the replay buffer reads them)."""

DONE_KEY: NestedKey = ("next", "done")
"""Where a step's done flag is (what cuts one trajectory from the next)."""

WORKER_KEY: NestedKey = "worker"
"""The index of the worker that made a step (an int64 ``[1]`` entry of every step)."""


def renumber_trajectories(batch: TensorDictBase, first: int, done_key: NestedKey = DONE_KEY) -> int:
    """Gives the trajectories of ``batch`` (``[*envs, T]``, time last) the ids ``first``,
    ``first + 1``, ... in place, and returns the next free id.

    A trajectory is a run of one env row's steps with one collector id, cut after each
    ``done``: an env row never shares an id with another, whatever the collector gave.

    Examples:
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({"collector": {"traj_ids": torch.tensor([[0, 0, 1], [0, 0, 0]])},
        ...     "next": {"done": torch.tensor([[0, 1, 0], [0, 0, 1]]).bool()[..., None]}}, [2, 3])
        >>> renumber_trajectories(batch, first=7), batch["collector", "traj_ids"].tolist()
        (10, [[7, 7, 8], [9, 9, 9]])
    """
    ids = batch.get(TRAJ_KEY)
    steps = batch.batch_size[-1] if batch.batch_dims else 1
    rows = ids.reshape(-1, steps)
    done = batch.get(done_key).reshape(rows.shape[0], steps, -1).any(-1)
    new = torch.ones_like(rows, dtype=torch.bool)
    new[:, 1:] = (rows[:, 1:] != rows[:, :-1]) | done[:, :-1]
    numbered = first + torch.cumsum(new.reshape(-1), 0) - 1
    batch.set(TRAJ_KEY, numbered.reshape(ids.shape).to(ids.dtype))
    return first + int(new.sum())


def worker_episode_counts(batch: TensorDictBase, done_key: NestedKey = DONE_KEY) -> dict[int, int]:
    """Episodes that end in ``batch``, by the worker that made them (``("next", WORKER_KEY)``).

    Examples:
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({"next": {"worker": torch.tensor([[0], [0], [1]]),
        ...     "done": torch.tensor([[True], [False], [True]])}}, [3])
        >>> worker_episode_counts(batch)
        {0: 1, 1: 1}
    """
    done = batch.get(done_key).reshape(-1).bool()
    workers = batch.get(("next", WORKER_KEY)).reshape(-1)
    values, counts = torch.unique(workers[done], return_counts=True)
    return dict(zip(values.tolist(), counts.tolist(), strict=True))
