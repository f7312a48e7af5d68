"""Recording a TorchRL collector's batches, split into one file per episode."""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tensordict import TensorDictBase

from gradcem_torchrl.logging.config import RecorderConfig, RunInfo
from gradcem_torchrl.logging.episode_files import EPISODE_SUFFIX, CloseOrAbort, episode_path
from gradcem_torchrl.logging.layout import StepLayout, as_tuple, take

if TYPE_CHECKING:
    from gradcem_torchrl.logging.writer import EpisodeWriter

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
        self._open: dict[int, EpisodeWriter] = {}  # by trajectory id; each has its layout
        self._rows: dict[int, int] = {}  # the environment row of each open episode
        self._done_key = as_tuple(config.done_key)
        self.closed: list[Path] = []
        """Every episode file this recorder closed, in order."""

    def _first_free_index(self) -> int:
        pattern = re.compile(rf"{re.escape(self.prefix)}_(\d+){EPISODE_SUFFIX}")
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

        Each episode records the entries of its first step: one that continues from an
        earlier batch keeps its entries (it ignores entries that appear later, e.g. planner
        diagnostics once the seed steps are over), one that starts in this batch gets this
        batch's. A continuing episode whose entries are missing from the batch is refused
        with a ``KeyError`` before anything of the batch is written.

        Args:
            batch (TensorDictBase): a collector batch ``[T]`` or ``[*envs, T]``.
        """
        if not self.config.enabled or batch.numel() == 0:
            return []
        if batch.batch_dims == 0:
            batch = batch.unsqueeze(0)
        steps = batch.batch_size[-1]
        rows = batch.numel() // steps
        traj, done, valid = self._flags(batch, rows, steps)
        segments = [
            (row, start, stop)
            for row in range(rows)
            for start, stop in _segments(traj[row], done[row], valid[row])
        ]
        layouts = self._segment_layouts(batch, segments, traj, done)
        arrays = {}  # per layout, computed once for the whole batch: rows grouped by layout
        for layout in layouts:
            if id(layout) not in arrays:
                arrays[id(layout)] = self._batch_arrays(layout, batch, rows, steps)
        finished = []
        for (row, start, stop), layout in zip(segments, layouts, strict=True):
            traj_id = int(traj[row, start])
            writer = self._writer(traj_id, layout, row)
            writer.write_arrays(take(arrays[id(layout)], (row, slice(start, stop))), stop - start)
            if done[row, stop - 1]:
                finished.append(self._close(traj_id))
        return finished

    def _segment_layouts(
        self,
        batch: TensorDictBase,
        segments: list[tuple[int, int, int]],
        traj: np.ndarray,
        done: np.ndarray,
    ) -> list[StepLayout]:
        """The layout of each segment's episode: the open episode's, or (an episode that
        starts in this batch) one resolved from the batch, the same for all of them."""
        current = {traj_id: writer.layout for traj_id, writer in self._open.items()}
        fresh: StepLayout | None = None
        out = []
        for row, start, stop in segments:
            traj_id = int(traj[row, start])
            layout = current.get(traj_id)
            if layout is None:
                if fresh is None:
                    fresh = self._shared(StepLayout(self.config, batch, batch.batch_dims))
                layout = current[traj_id] = fresh
            out.append(layout)
            if done[row, stop - 1]:  # the episode ends here: a later segment starts one
                del current[traj_id]
        return out

    def _shared(self, layout: StepLayout) -> StepLayout:
        """An open episode's layout equal to ``layout`` if there is one (one conversion of
        each batch serves both), else ``layout``."""
        for writer in self._open.values():
            if writer.layout is not None and writer.layout.signature == layout.signature:
                return writer.layout
        return layout

    def _batch_arrays(
        self, layout: StepLayout, batch: TensorDictBase, rows: int, steps: int
    ) -> dict[tuple, np.ndarray]:
        """``layout``'s entries of the whole batch, each ``[rows, steps, ...]``."""
        users = [str(w.path) for w in self._open.values() if w.layout is layout]
        where = ", ".join(users[:3]) + (f" (and {len(users) - 3} more)" if len(users) > 3 else "")
        return {
            k: v.reshape(rows, steps, *v.shape[batch.batch_dims :])
            for k, v in layout.arrays(batch, where=where).items()
        }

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
        traj = step.get(self.config.traj_key, None)
        traj_id = 0 if traj is None else int(traj.item())  # one environment: one id
        writer = self._open.get(traj_id)
        if writer is None:  # an episode starts: its layout, from its first step (merged once)
            whole = step if next_step is None else _merged(step, next_step)
            writer = self._writer(traj_id, StepLayout(self.config, whole, batch_dims=0), 0)
        arrays = writer.layout.arrays(step, next_step, where=writer.path)
        writer.write_step_arrays(arrays)
        done = arrays.get(self._done_key)  # logged, so already in numpy
        if done is None:
            whole = step if next_step is None else _merged(step, next_step)
            done = whole.get(self.config.done_key, None)
        if done is not None and bool(done.any()):
            return [self._close(traj_id)]
        return []

    def end_rows(self, rows: Iterable[int] | None = None) -> list[Path]:
        """Closes the open episodes of environment rows (all with ``rows=None``): they end
        without ``done``, e.g. when the environment is reset mid-episode; the next step of
        such a row opens a new episode file.

        Args:
            rows (iterable of int, optional): flat row indices (of the batch dimensions of
                the steps given to :meth:`record` or :meth:`record_step`, which has row 0).

        Returns:
            the files closed.
        """
        chosen = None if rows is None else {int(r) for r in rows}
        ending = [t for t, row in self._rows.items() if chosen is None or row in chosen]
        return [self._close(traj_id) for traj_id in ending]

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

    def _writer(self, traj_id: int, layout: StepLayout, row: int) -> EpisodeWriter:
        """The open episode of ``traj_id``, or a new one with ``layout`` (from ``row``)."""
        writer = self._open.get(traj_id)
        if writer is None:
            from gradcem_torchrl.logging.writer import EpisodeWriter  # needs mcap: [logs]

            index = self._next_index
            self._next_index += 1
            writer = EpisodeWriter(
                episode_path(self.config.folder, self.run.run_id, index, self.prefix),
                run=self.run,
                episode=index,
                config=self.config,
                extra={"traj_id": traj_id},
                layout=layout,
            )
            self._open[traj_id] = writer
            self._rows[traj_id] = row
        return writer

    def _close(self, traj_id: int) -> Path:
        self._rows.pop(traj_id, None)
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
        self._rows.clear()
        return paths
