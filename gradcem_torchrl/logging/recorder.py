"""Recording a TorchRL collector's batches, split into one file per episode."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from tensordict import TensorDictBase

from gradcem_torchrl.logging.config import RecorderConfig, RunInfo
from gradcem_torchrl.logging.layout import StepLayout, as_tuple, take
from gradcem_torchrl.logging.writer import CloseOrAbort, EpisodeWriter, episode_path

__all__ = ["CollectorRecorder"]

_MASK = ("collector", "mask")


def _segments(traj: np.ndarray, done: np.ndarray, valid: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` runs of one environment's steps that belong to one episode."""
    bounds = np.ones(traj.shape[0], dtype=bool)
    bounds[1:] = (traj[1:] != traj[:-1]) | done[:-1] | (valid[1:] != valid[:-1])
    starts = np.flatnonzero(bounds)
    stops = np.append(starts[1:], traj.shape[0])
    return [(int(a), int(b)) for a, b in zip(starts, stops, strict=True) if valid[a]]


def _merged(step: TensorDictBase, next_step: TensorDictBase) -> TensorDictBase:
    """``step`` with ``next_step`` as its ``"next"`` (a new TensorDict; neither is modified)."""
    merged = step.exclude("next")
    merged.set("next", next_step)
    return merged


class CollectorRecorder(CloseOrAbort):
    """Writes the episodes of a collector's batches, one MCAP file each.

    A batch is a TensorDict of batch ``[T]`` (one environment) or ``[*envs, T]`` (time last,
    as TorchRL collectors return them). Steps are grouped by trajectory id
    (``config.traj_key``; without it, by environment row) and cut after every ``done``; an
    episode that continues into the next batch stays open until its ``done`` step. Batches
    are read, never modified, so recording does not change what the training sees.
    Evaluation rollouts (``env.rollout(...)``, batch ``[T]`` without trajectory ids) are
    recorded the same way, e.g. with ``prefix="eval"``; :meth:`close` ends the last one.

    Args:
        config (RecorderConfig): switch, folder, keys, flush interval.
        run (RunInfo): the run's metadata; its ``run_id`` names the run's folder.
        prefix (str): file name prefix (e.g. ``"eval"`` for evaluation rollouts).
        start_index (int, optional): index of the first episode; default: one past the
            highest index already in the run's folder.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[False], [True], [False], [False]])
        >>> obs = torch.tensor([[0.0], [1.0], [2.0], [10.0], [11.0], [12.0]])  # 2 episodes
        >>> batch = TensorDict({"obs": obs[[0, 1, 3, 4]], "action": torch.randn(4, 1),
        ...     "collector": {"traj_ids": torch.tensor([0, 0, 1, 1])},
        ...     "next": {"obs": obs[[1, 2, 4, 5]], "reward": torch.randn(4, 1), "done": done}},
        ...     [4])
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     config = RecorderConfig(folder=tmp)
        ...     with CollectorRecorder(config, RunInfo("demo")) as recorder:
        ...         closed = recorder.record(batch)  # episode 0 ends, episode 1 stays open
        ...         [p.name for p in closed], len(recorder.open_episodes)
        ...     sorted(p.name for p in recorder.folder.iterdir())
        (['episode_000000.mcap'], 1)
        ['episode_000000.mcap', 'episode_000001.mcap']
    """

    def __init__(
        self,
        config: RecorderConfig,
        run: RunInfo,
        *,
        prefix: str = "episode",
        start_index: int | None = None,
    ) -> None:
        self.config = config
        self.run = run
        self.prefix = prefix
        self.folder = Path(config.folder) / run.run_id
        self._next_index = self._first_free_index() if start_index is None else start_index
        self._open: dict[int, EpisodeWriter] = {}
        self._layout: StepLayout | None = None
        self._done_key = as_tuple(config.done_key)
        self.closed: list[Path] = []
        """Every episode file this recorder closed, in order."""

    def _first_free_index(self) -> int:
        pattern = re.compile(rf"{re.escape(self.prefix)}_(\d+)\.mcap")
        if not self.folder.is_dir():
            return 0
        taken = [int(m.group(1)) for p in self.folder.iterdir() if (m := pattern.match(p.name))]
        return max(taken, default=-1) + 1

    @property
    def open_episodes(self) -> dict[int, EpisodeWriter]:
        """Episodes still being written, by trajectory id."""
        return dict(self._open)

    def record(self, batch: TensorDictBase) -> list[Path]:
        """Writes a batch; returns the files of the episodes it completed.

        Args:
            batch (TensorDictBase): a collector batch ``[T]`` or ``[*envs, T]``.
        """
        if not self.config.enabled or batch.numel() == 0:
            return []
        if batch.batch_dims == 0:
            batch = batch.unsqueeze(0)
        if self._layout is None or not self._open:
            # Between episodes the recorded entries may change (random seed episodes carry
            # no planner diagnostics, planned ones do): each episode gets the layout of its
            # first step.
            self._layout = StepLayout(self.config, batch, batch_dims=batch.batch_dims)
        steps = batch.batch_size[-1]
        rows = batch.numel() // steps
        arrays = {
            k: v.reshape(rows, steps, *v.shape[batch.batch_dims :])
            for k, v in self._layout.arrays(batch).items()
        }
        traj, done, valid = self._flags(batch, rows, steps)
        finished = []
        for row in range(rows):
            for start, stop in _segments(traj[row], done[row], valid[row]):
                writer = self._writer(int(traj[row, start]))
                writer.write_arrays(take(arrays, (row, slice(start, stop))), stop - start)
                if done[row, stop - 1]:
                    finished.append(self._close(int(traj[row, start])))
        return finished

    def record_step(
        self, step: TensorDictBase, next_step: TensorDictBase | None = None
    ) -> list[Path]:
        """Writes one step of one environment (batch ``[]``): what :class:`RecordSteps`
        hands over at every ``env.step``. Same files as :meth:`record` of those steps, for
        a fraction of its per-call cost (no batch splitting, no reshaping).

        Args:
            step (TensorDictBase): the step, with its ``"next"`` entries.
            next_step (TensorDictBase, optional): the ``"next"`` entries given apart (what
                an env transform holds), saving the merge into ``step``.

        Returns:
            the file of the episode this step completed (``done``), or nothing.
        """
        if not self.config.enabled:
            return []
        if step.batch_dims != 0:
            raise ValueError(
                f"record_step takes one step of one environment (batch []), got batch "
                f"{tuple(step.batch_size)}: use record for batches"
            )
        if self._layout is None or not self._open:  # an episode starts: merge once
            whole = step if next_step is None else _merged(step, next_step)
            self._layout = StepLayout(self.config, whole, batch_dims=0)
        traj = step.get(self.config.traj_key, None)
        traj_id = 0 if traj is None else int(traj.item())  # one environment: one id
        arrays = self._layout.arrays(step, next_step)
        self._writer(traj_id).write_step_arrays(arrays)
        done = arrays.get(self._done_key)  # logged, so already in numpy
        if done is None:
            whole = step if next_step is None else _merged(step, next_step)
            done = whole.get(self.config.done_key, None)
        if done is not None and bool(done.any()):
            return [self._close(traj_id)]
        return []

    def _flags(
        self, batch: TensorDictBase, rows: int, steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Trajectory ids, done flags and the validity mask, each ``[rows, steps]``."""
        keys = {as_tuple(k) for k in batch.keys(include_nested=True, leaves_only=True)}

        def get(key) -> np.ndarray | None:
            if as_tuple(key) not in keys:
                return None
            return batch.get(key).detach().cpu().numpy().reshape(rows, steps, -1)

        ids = get(self.config.traj_key)
        # Without trajectory ids (e.g. env.rollout): one trajectory per environment row.
        traj = np.repeat(np.arange(rows)[:, None], steps, 1) if ids is None else ids[..., 0]
        done, valid = get(self.config.done_key), get(_MASK)
        done = np.zeros((rows, steps), bool) if done is None else done.any(-1)
        valid = np.ones((rows, steps), bool) if valid is None else valid.all(-1)
        return traj, done, valid

    def _writer(self, traj_id: int) -> EpisodeWriter:
        writer = self._open.get(traj_id)
        if writer is None:
            index = self._next_index
            self._next_index += 1
            writer = EpisodeWriter(
                episode_path(self.config.folder, self.run.run_id, index, self.prefix),
                run=self.run,
                episode=index,
                config=self.config,
                extra={"traj_id": traj_id},
                layout=self._layout,
            )
            self._open[traj_id] = writer
        return writer

    def _close(self, traj_id: int) -> Path:
        path = self._open.pop(traj_id).close()
        self.closed.append(path)
        return path

    def close(self) -> list[Path]:
        """Closes (cleanly, renaming them) the episodes still open: they end without ``done``
        (recorded as ``"done": false`` in their ``episode_end`` metadata)."""
        return [self._close(traj_id) for traj_id in list(self._open)]

    def abort(self, reason: str = "aborted") -> list[Path]:
        """Finishes the open episodes as ``.part`` files (not a clean close)."""
        paths = [writer.abort(reason) for writer in self._open.values()]
        self._open.clear()
        return paths
