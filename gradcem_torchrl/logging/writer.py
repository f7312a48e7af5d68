"""One episode, step by step, into one crash-safe MCAP file."""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer
from tensordict import TensorDictBase

from gradcem_torchrl import __version__
from gradcem_torchrl.logging.config import RecorderConfig, RunInfo, json_float, to_json
from gradcem_torchrl.logging.dtypes import as_float64
from gradcem_torchrl.logging.episode_files import CloseOrAbort, episode_path
from gradcem_torchrl.logging.layout import OBSERVATION, StepLayout, Stream, as_tuple, take
from gradcem_torchrl.logging.lock import hold_write_lock
from gradcem_torchrl.logging.schemas import ENCODING, schema_data
from gradcem_torchrl.logging.step_buffer import StepBuffer, check_arrays, equal_arrays

__all__ = ["FORMAT", "PART_SUFFIX", "CloseOrAbort", "EpisodeWriter", "episode_path"]

FORMAT = "gradcem_torchrl.episode/1"
PART_SUFFIX = ".part"
_CHUNK_LIMIT = 32 * 2**20  # chunks close at flushes, this only caps memory
_BUFFERED_STEPS = 128  # steps encoded together at most (given one at a time, or in a batch)
_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


class EpisodeWriter(CloseOrAbort):
    """Writes one episode to ``path`` as MCAP, from TensorDicts in TorchRL layout.

    The file is written as ``path + ".part"`` and renamed to ``path`` by :meth:`close`; every
    ``config.flush_every`` steps the current chunk is closed and flushed to the OS, so a crash
    loses at most that many steps. Observations (and pixels) are logged once per step index
    ``0..T`` from the root entry of the first step and the ``"next"`` entries of every step;
    action, reward, done flags and planner diagnostics once per step ``0..T-1``. Steps given
    one at a time are checked and copied as they come, and encoded together at the next
    flush (or :meth:`close` / :meth:`abort`): what reaches the file, and when, is the same.
    Every step must hold the entries of the first, with their shapes and dtypes (values are
    never cast); a step that does not, or that breaks TorchRL's layout, is refused whole
    before anything of it is kept: the episode goes on from the step before it.
    Used as a context manager, an exception aborts the episode (:meth:`abort`).

    Args:
        path (str or Path): the final ``.mcap`` path; an existing file is never overwritten.
        run (RunInfo): the run's metadata and config attachment.
        episode (int): the episode's index, written into its metadata.
        config (RecorderConfig, optional): keys, flush interval and control period.
        start_time (int, optional): nanoseconds since the epoch of step 0; default: now.
        extra (dict, optional): further ``episode_start`` metadata entries.
        layout (StepLayout, optional): the streams to write; default: resolved from the first
            :meth:`write`.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> obs = torch.randn(4, 2)  # next obs at step t = root obs at step t + 1
        >>> steps = TensorDict({"obs": obs[:-1], "action": torch.randn(3, 1),
        ...     "next": {"obs": obs[1:], "reward": torch.randn(3, 1),
        ...              "done": torch.tensor([[False], [False], [True]])}}, [3])
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     with EpisodeWriter(f"{tmp}/episode.mcap", run=RunInfo("demo")) as writer:
        ...         for step in steps.unbind(0):
        ...             writer.write(step)
        ...     writer.steps, writer.path.exists(), writer.part_path.exists()
        (3, True, False)
    """

    def __init__(
        self,
        path: str | Path,
        *,
        run: RunInfo,
        episode: int = 0,
        config: RecorderConfig | None = None,
        start_time: int | None = None,
        extra: Mapping[str, object] | None = None,
        layout: StepLayout | None = None,
    ) -> None:
        self.config = config or RecorderConfig()
        self.path = Path(path)
        self.part_path = self.path.with_name(self.path.name + PART_SUFFIX)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists: episode logs are never overwritten")
        self.start_time = time.time_ns() if start_time is None else int(start_time)
        self._period = round(self.config.control_period * 1e9)
        self._layout = layout
        self._steps = 0
        self._return = 0.0
        self._last_done: dict[str, bool] = {}
        flags = ("terminated", "truncated", "done")
        self._flag_keys = {
            name: as_tuple(key)
            for name in flags
            if (key := getattr(self.config, f"{name}_key")) is not None
        }
        self._reward_key = as_tuple(self.config.reward_key)
        self._last_obs: dict[tuple, np.ndarray] = {}
        self._buffer: StepBuffer | None = None  # steps given one at a time, not yet encoded
        self._channel_ids: dict[str, int] = {}  # per file: a layout may serve several files
        self._closed = False
        self._wall = time.perf_counter()
        # Encoded before the file exists: a run config that cannot be written leaves no file.
        start = run.start_metadata(
            episode=episode,
            format=FORMAT,
            start_time_ns=self.start_time,
            control_period_s=self.config.control_period,
            **dict(extra or {}),
        )
        self._open(start, run.config_attachment())

    def _open(self, start: dict[str, str], attachment: tuple[str, str, bytes] | None) -> None:
        """Creates the ``.part`` file, locked, with its start record and config attachment."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.part_path, "xb")  # noqa: SIM115 (closed by close/abort)
        try:
            hold_write_lock(self._file)  # recover refuses the file while this writer has it
            self._writer = Writer(
                self._file,
                chunk_size=_CHUNK_LIMIT,
                compression=_COMPRESSION[self.config.compression],
                enable_data_crcs=True,
            )
            self._writer.start(library=f"gradcem_torchrl/{__version__}")
            self._writer.add_metadata("episode_start", start)
            if attachment is not None:
                name, media_type, data = attachment
                self._writer.add_attachment(
                    self.start_time, self.start_time, name, media_type, data
                )
            self._writer.flush()
        except BaseException:  # no step written yet: nothing to keep, and the name stays free
            self._file.close()
            self.part_path.unlink(missing_ok=True)
            raise

    @property
    def steps(self) -> int:
        """Steps written so far (those buffered for the next flush included)."""
        return self._steps + self._buffered()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def layout(self) -> StepLayout | None:
        """The streams of the episode: given, or resolved from the first :meth:`write`."""
        return self._layout

    @property
    def episode_return(self) -> float:
        """Sum of the rewards written so far (in float64)."""
        if not self._buffered():
            return self._return
        rewards = self._buffer.arrays[self._reward_key][: self._buffer.count]
        return self._return + float(as_float64(rewards).sum())

    def _buffered(self) -> int:
        return 0 if self._buffer is None else self._buffer.count

    def write(self, steps: TensorDictBase) -> None:
        """Appends one step (batch ``[]``) or consecutive steps (batch ``[T]``).

        Args:
            steps (TensorDictBase): TorchRL layout: observations at the root and under
                ``"next"``, the action, ``("next", "reward")`` and the done flags; optionally
                the planner diagnostics sub-tensordict. Not modified.
        """
        if steps.batch_dims > 1:
            raise ValueError(f"expected a batch [] or [T], got {tuple(steps.batch_size)}")
        if self._layout is None:
            self._layout = StepLayout(self.config, steps, batch_dims=steps.batch_dims)
        arrays = self._layout.arrays(steps, where=self.path)
        if steps.batch_dims == 0:
            self.write_step_arrays(arrays)
        else:
            self.write_arrays(arrays, steps.batch_size[0])

    def write_arrays(self, arrays: Mapping[tuple, np.ndarray], n: int) -> None:
        """Appends ``n`` steps given as numpy arrays ``[n, ...]`` keyed like
        :meth:`StepLayout.arrays` (the fast path of :class:`CollectorRecorder`). Refused
        steps (see the class) leave the episode as it was."""
        self._check_open()
        check_arrays(self._layout.specs, arrays, self.path, self._steps + self._buffered(), n)
        self._check_layout(arrays, n, self._layout.observations)
        self._write_buffered()
        self._encode(arrays, n)
        if n:  # written: the next steps continue from these
            for stream in self._layout.observations:
                key = stream.keys[0]
                self._last_obs[key] = arrays[("next", *key)][n - 1].copy()

    def write_step_arrays(self, arrays: Mapping[tuple, np.ndarray]) -> None:
        """Appends one step given as numpy arrays without the step dimension, keyed like
        :meth:`StepLayout.arrays` (the per-step path of :class:`RecordSteps`). The step is
        checked and copied now, and encoded with the others at the next flush."""
        self._check_open()
        check_arrays(self._layout.specs, arrays, self.path, self._steps + self._buffered())
        for stream in self._layout.observations:
            key = stream.keys[0]
            previous = self._last_obs.get(key)
            if previous is not None and not equal_arrays(arrays[key], previous):
                raise ValueError(_layout_error(self.path, key))
        if self._buffer is None:
            capacity = min(self.config.flush_every, _BUFFERED_STEPS)
            self._buffer = StepBuffer(self._layout.specs, capacity)
        self._buffer.add(arrays)
        for stream in self._layout.observations:
            key = stream.keys[0]
            self._last_obs[key] = np.array(arrays[("next", *key)])
        stored = self._steps + self._buffer.count
        if self._buffer.count == self._buffer.capacity or stored % self.config.flush_every == 0:
            self._write_buffered()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self.path}: the episode is closed")
        if self._layout is None:
            raise RuntimeError("writing arrays needs a layout: call write first or pass one")

    def _write_buffered(self) -> None:
        if self._buffered():
            self._encode(*self._buffer.take())

    def _encode(self, arrays: Mapping[tuple, np.ndarray], n: int) -> None:
        """Encodes and adds ``n`` checked steps, flushing every ``flush_every`` steps."""
        if self._steps == 0 and n > 0:
            self._register(arrays)
        for start in range(0, n, _BUFFERED_STEPS):  # a long batch: bounded message memory
            block = slice(start, min(start + _BUFFERED_STEPS, n))
            self._add_messages(take(arrays, block), block.stop - block.start)
        self._track(arrays, n)

    def _add_messages(self, arrays: Mapping[tuple, np.ndarray], n: int) -> None:
        """Encodes the ``n`` steps of ``arrays`` and adds their messages."""
        add, frame_id, period = self._writer.add_message, self.config.frame_id, self._period
        ids, first = self._channel_ids, self._steps
        times = [self.start_time + (first + i) * period for i in range(n + 1)]
        # Every stream's n messages at once (one conversion per entry), then added step by
        # step in the file's order: the step's entries at its time, its next observations after.
        steps = [
            (ids[s.topic], s.encode_rows([arrays[k][:n] for k in s.keys], times[:n], frame_id))
            for s in self._layout.step_streams
        ]
        observations = [
            (ids[s.topic], s.encode_rows([arrays[("next", *s.keys[0])][:n]], times[1:], frame_id))
            for s in self._layout.observations
        ]
        for i in range(n):
            now, after = times[i], times[i + 1]
            for channel, messages in steps:
                add(channel, now, messages[i], now, first + i)
            for channel, messages in observations:
                add(channel, after, messages[i], after, first + i + 1)
            self._steps = first + i + 1
            if self._steps % self.config.flush_every == 0:
                self._writer.flush()

    def _check_layout(
        self, arrays: Mapping[tuple, np.ndarray], n: int, observations: list[Stream]
    ) -> None:
        """Only the ``"next"`` observations are logged after step 0: check that they are
        the root observations of the following steps (TorchRL's layout), so nothing is lost.
        Changes nothing: the steps are remembered only once written."""
        for stream in observations:
            key = stream.keys[0]
            root, after = arrays[key][:n], arrays[("next", *key)][:n]
            previous = self._last_obs.get(key)
            if not equal_arrays(root[1:], after[:-1]) or (
                previous is not None and n and not equal_arrays(root[0], previous)
            ):
                raise ValueError(_layout_error(self.path, key))

    def _register(self, arrays: Mapping[tuple, np.ndarray]) -> None:
        """Registers schemas and channels, then writes the first observations (step 0)."""
        assert self._layout is not None
        schemas: dict[str, int] = {}
        for stream in self._layout.streams:
            if stream.schema not in schemas:
                data = schema_data(stream.schema)
                schemas[stream.schema] = self._writer.register_schema(stream.schema, ENCODING, data)
            self._channel_ids[stream.topic] = self._writer.register_channel(
                stream.topic, ENCODING, schemas[stream.schema], stream.channel_metadata()
            )
        now = self.start_time
        for stream in self._layout.streams:
            if stream.role == OBSERVATION:
                data = stream.encode([arrays[stream.keys[0]][0]], now, self.config.frame_id)
                self._writer.add_message(self._channel_ids[stream.topic], now, data, now, 0)

    def _track(self, arrays: Mapping[tuple, np.ndarray], n: int) -> None:
        if n == 0:
            return
        self._return += float(as_float64(arrays[self._reward_key][:n]).sum())
        for name, key in self._flag_keys.items():
            if key in arrays:
                self._last_done[name] = bool(arrays[key][n - 1].any())

    def close(self) -> Path:
        """Writes the ``episode_end`` metadata and the index, then renames ``.part`` away.

        Returns:
            the final path.
        """
        if not self._closed:
            self._write_buffered()
            self._finish(clean=True, reason="")
            os.replace(self.part_path, self.path)
        return self.path

    def abort(self, reason: str = "aborted") -> Path:
        """Finishes a valid, indexed file but keeps the ``.part`` name: the episode did not
        close cleanly (``clean_close`` is false in its ``episode_end`` metadata).

        Returns:
            the ``.part`` path.
        """
        if not self._closed:
            self._write_buffered()  # checked when they came: they encode
            self._finish(clean=False, reason=reason)
        return self.part_path

    def _finish(self, *, clean: bool, reason: str) -> None:
        end = {
            "length": self._steps,
            "return": json_float(self._return),
            "clean_close": clean,
            **self._last_done,
            "wall_time_s": round(time.perf_counter() - self._wall, 3),
        }
        if reason:
            end["reason"] = reason
        # The last chunk first: a crash after the end record then has lost no step of it.
        self._writer.flush()
        self._writer.add_metadata("episode_end", {k: to_json(v) for k, v in end.items()})
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._closed = True


def _layout_error(path: Path, key: tuple) -> str:
    return (
        f"{path}: {key} at the root of a step differs from {('next', *key)} of the step "
        "before; episode logs expect TorchRL's layout (consecutive steps of one episode, as "
        "collectors return them)"
    )
