"""Episode logs into a TorchRL replay buffer with memory-mapped storage (convert once).

Reading MCAP per sample would be far too slow for training: :func:`convert_to_buffer` decodes
every episode once into a ``LazyMemmapStorage`` folder, and :func:`load_replay_buffer` maps it
back in milliseconds. Offline training calls :func:`episodes_to_replay_buffer`.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler

from gradcem_torchrl.logging.errors import EpisodeFormatError
from gradcem_torchrl.logging.folder import iter_episode_logs, list_episode_files
from gradcem_torchrl.logging.layout import as_tuple
from gradcem_torchrl.logging.summary import summarize

__all__ = ["MANIFEST", "convert_to_buffer", "episodes_to_replay_buffer", "load_replay_buffer"]

MANIFEST = "episodes.json"
_FORMAT = "gradcem_torchrl.buffer/1"


def convert_to_buffer(
    path: str | Path,
    out: str | Path,
    *,
    traj_key: NestedKey = ("collector", "traj_ids"),
    include_partial: bool = False,
    overwrite: bool = False,
    progress: bool = False,
) -> Path:
    """Decodes every episode of ``path`` into a memory-mapped storage folder ``out``.

    Each episode's steps get its number (0, 1, ... in file order) under ``traj_key``, so a
    ``SliceSampler(traj_key=traj_key, strict_length=True)`` never crosses episodes.
    ``out/episodes.json`` lists the episodes (file, first row, steps, return); it is written
    last, so a folder without it is an interrupted conversion.

    Args:
        path (str or Path): an episode file or folder.
        out (str or Path): the buffer folder (created).
        traj_key (NestedKey): where the episode numbers go.
        include_partial (bool): also convert ``.mcap.part`` files.
        overwrite (bool): replace an existing conversion in ``out``.
        progress (bool): show a progress bar.

    Returns:
        ``out``.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from gradcem_torchrl.logging import EpisodeWriter, RunInfo
        >>> obs = torch.randn(7, 2)
        >>> steps = TensorDict({"obs": obs[:-1], "action": torch.randn(6, 1),
        ...     "next": {"obs": obs[1:], "reward": torch.randn(6, 1)}}, [6])
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     for i in range(2):
        ...         with EpisodeWriter(f"{tmp}/logs/e{i}.mcap", run=RunInfo("demo")) as w:
        ...             w.write(steps)
        ...     buffer = load_replay_buffer(convert_to_buffer(f"{tmp}/logs", f"{tmp}/rb"))
        ...     len(buffer), buffer[:]["collector", "traj_ids"].unique().tolist()
        (12, [0, 1])
    """
    out = Path(out)
    _clear(out, overwrite=overwrite)
    files = list_episode_files(path, include_partial=include_partial)
    if not files:
        raise FileNotFoundError(f"{path}: no episode files")
    total = sum(s.steps for s in summarize(path, include_partial=include_partial))
    storage = LazyMemmapStorage(max(total, 1), scratch_dir=out / "storage")
    logs = iter_episode_logs(path, include_partial=include_partial, progress=progress)
    episodes = _extend(TensorDictReplayBuffer(storage=storage), logs, traj_key, total)
    steps = sum(e["steps"] for e in episodes)
    if not steps:
        raise EpisodeFormatError(
            Path(path), f"none of its {len(files)} episode files holds a complete step"
        )
    storage.dumps(out / "storage")
    manifest = {
        "format": _FORMAT,
        "steps": steps,
        "traj_key": list(as_tuple(traj_key)),
        "episodes": episodes,
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1))
    return out


def _clear(out: Path, *, overwrite: bool) -> None:
    """Refuses a finished conversion in ``out`` unless ``overwrite``; drops a partial one."""
    if (out / MANIFEST).exists() and not overwrite:
        raise FileExistsError(f"{out} holds a converted buffer (pass overwrite=True)")
    (out / MANIFEST).unlink(missing_ok=True)
    if (out / "storage").exists():  # an earlier (overwritten or interrupted) conversion
        shutil.rmtree(out / "storage")


def _extend(
    buffer: TensorDictReplayBuffer, logs, traj_key: NestedKey, total: int
) -> list[dict[str, Any]]:
    """Writes each non-empty episode into ``buffer`` numbered by its index under ``traj_key``.

    Returns the manifest's episode entries (file, first row, steps, ids).
    """
    episodes, row = [], 0
    for index, log in enumerate(logs):
        if log.steps == 0:
            continue
        data = log.data
        data.set(traj_key, torch.full((log.steps,), index, dtype=torch.int64))
        if row + log.steps > total:
            raise EpisodeFormatError(log.path, "holds more steps than its summary said")
        buffer.extend(data)
        episodes.append({"file": str(log.path), "row": row, "steps": log.steps, **_ids(log)})
        row += log.steps
    return episodes


def _ids(log) -> dict[str, Any]:
    end = log.end or {}
    return {
        "run_id": log.start.get("run_id"),
        "episode": log.start.get("episode"),
        "return": end.get("return"),
    }


def load_replay_buffer(
    buffer_dir: str | Path,
    *,
    sampler: Sampler | None = None,
    batch_size: int | None = None,
    **kwargs: Any,
) -> TensorDictReplayBuffer:
    """Maps a converted folder back into a ``TensorDictReplayBuffer`` (no copy).

    The storage maps the converted files: extending the buffer overwrites them (from the
    first row, as a full ring buffer does). Keep a copy of the folder if that matters.

    Args:
        buffer_dir (str or Path): a folder written by :func:`convert_to_buffer`.
        sampler (Sampler, optional): e.g. ``SliceSampler(slice_len=L,
            traj_key=("collector", "traj_ids"), strict_length=True)``; default random.
        batch_size (int, optional): the default sample size.
        **kwargs: further ``TensorDictReplayBuffer`` arguments.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     load_replay_buffer(tmp)
        Traceback (most recent call last):
        ...
        FileNotFoundError: ...: not a converted buffer (no episodes.json); run convert_to_buffer
    """
    buffer_dir = Path(buffer_dir)
    manifest_path = buffer_dir / MANIFEST
    if not manifest_path.exists():
        raise FileNotFoundError(
            f"{buffer_dir}: not a converted buffer (no {MANIFEST}); run convert_to_buffer"
        )
    manifest = json.loads(manifest_path.read_text())
    storage = LazyMemmapStorage(max(manifest["steps"], 1), scratch_dir=buffer_dir / "storage")
    storage.loads(buffer_dir / "storage")
    return TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=batch_size, **kwargs)


def episodes_to_replay_buffer(
    path: str | Path,
    buffer_dir: str | Path,
    *,
    sampler: Sampler | None = None,
    batch_size: int | None = None,
    progress: bool = False,
    **kwargs: Any,
) -> TensorDictReplayBuffer:
    """The extension point of offline training: episode logs as a replay buffer.

    Converts ``path`` into ``buffer_dir`` unless it was converted before, then loads it.

    Args:
        path (str or Path): an episode file or folder.
        buffer_dir (str or Path): where the converted buffer lives.
        sampler, batch_size, **kwargs: see :func:`load_replay_buffer`.
        progress (bool): progress bar while converting.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data.replay_buffers.samplers import SliceSampler
        >>> from gradcem_torchrl.logging import EpisodeWriter, RunInfo
        >>> obs = torch.randn(9, 2)
        >>> steps = TensorDict({"obs": obs[:-1], "action": torch.randn(8, 1),
        ...     "next": {"obs": obs[1:], "reward": torch.randn(8, 1)}}, [8])
        >>> sampler = SliceSampler(slice_len=4, traj_key=("collector", "traj_ids"),
        ...                        strict_length=True)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     with EpisodeWriter(f"{tmp}/logs/e.mcap", run=RunInfo("demo")) as w:
        ...         w.write(steps)
        ...     rb = episodes_to_replay_buffer(f"{tmp}/logs", f"{tmp}/rb", sampler=sampler,
        ...                                    batch_size=8)
        ...     rb.sample().batch_size
        torch.Size([8])
    """
    buffer_dir = Path(buffer_dir)
    if not (buffer_dir / MANIFEST).exists():
        convert_to_buffer(path, buffer_dir, progress=progress)
    return load_replay_buffer(buffer_dir, sampler=sampler, batch_size=batch_size, **kwargs)
