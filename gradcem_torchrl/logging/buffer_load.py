"""Converted episode logs back into a TorchRL replay buffer: :func:`load_replay_buffer` maps
a folder written by :func:`~gradcem_torchrl.logging.buffer.convert_to_buffer`, and
:func:`episodes_to_replay_buffer` (offline training's entry point) converts once, then loads,
refusing a conversion of other episode files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler

from gradcem_torchrl.files import write_atomic
from gradcem_torchrl.logging.buffer import (
    CONVERTING,
    MANIFEST,
    STAGING,
    convert_to_buffer,
    finish_swap,
)
from gradcem_torchrl.logging.buffer_files import (
    changed_sources,
    check_storage_sizes,
    moved_sources,
)
from gradcem_torchrl.logging.errors import EpisodeFormatError
from gradcem_torchrl.logging.folder import list_episode_files

__all__ = ["converted_episodes", "episodes_to_replay_buffer", "load_replay_buffer"]


def load_replay_buffer(
    buffer_dir: str | Path,
    *,
    sampler: Sampler | None = None,
    batch_size: int | None = None,
    **kwargs: Any,
) -> TensorDictReplayBuffer:
    """Maps a converted folder back into a ``TensorDictReplayBuffer`` (no copy).

    The storage maps the converted files: extending the buffer overwrites them (from the
    first row, as a full ring buffer does). Keep a copy of the folder if that matters. A
    conversion killed while it replaced the one there, its own whole in the staging folder,
    is moved in first (:func:`~gradcem_torchrl.logging.buffer.finish_swap`).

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
    finish_swap(buffer_dir)  # a conversion killed while it replaced the earlier one
    # The manifest is written last, whole: with it the folder holds a conversion (an
    # overwrite under way leaves the earlier one until its own manifest replaces it).
    interrupted = any((buffer_dir / name).exists() for name in (CONVERTING, STAGING))
    if interrupted and not (buffer_dir / MANIFEST).exists():
        raise FileNotFoundError(
            f"{buffer_dir}: a conversion into it did not finish (interrupted); run "
            "convert_to_buffer again with overwrite=True"
        )
    if not (buffer_dir / MANIFEST).exists():
        raise FileNotFoundError(
            f"{buffer_dir}: not a converted buffer (no {MANIFEST}); run convert_to_buffer"
        )
    manifest = _read_manifest(buffer_dir)
    if "storage_files" in manifest:  # conversions before it was recorded are not checked
        fix = (
            "convert the episodes again with overwrite=True (pipelines.replay convert --overwrite)"
        )
        check_storage_sizes(buffer_dir / "storage", manifest["storage_files"], fix)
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
    finish_swap(buffer_dir)
    if not (buffer_dir / MANIFEST).exists():
        convert_to_buffer(path, buffer_dir, progress=progress)
    else:
        _check_same_sources(path, buffer_dir)
    return load_replay_buffer(buffer_dir, sampler=sampler, batch_size=batch_size, **kwargs)


def _check_same_sources(path: str | Path, buffer_dir: Path) -> None:
    """Refuses to reuse a conversion of other episode files than those under ``path``; the
    same files moved (other paths, the same names and contents) are those."""
    manifest = _read_manifest(buffer_dir)
    # Conversions before "sources" was written list only the episodes with steps.
    sources = manifest.get("sources", [episode["file"] for episode in manifest["episodes"]])
    converted = {Path(file).resolve() for file in sources}
    partial = manifest.get("include_partial", False)
    files = list_episode_files(path, include_partial=partial)
    listed = {file.resolve() for file in files}
    again = (
        f"pass the episodes it was converted from, convert them into another folder, or "
        f"convert them again over this one (python -m pipelines.replay convert {path} --out "
        f"{buffer_dir} --overwrite)."
    )
    moved = [] if converted == listed else moved_sources(manifest.get("source_files", []), files)
    if moved:  # the same files, moved (a run folder renamed): recorded where they are now
        _record_moved(buffer_dir, manifest, moved)
        return
    if converted != listed:
        raise ValueError(
            f"{buffer_dir} holds a conversion of other episode files than those under {path} "
            f"({len(converted - listed)} converted files are not there, {len(listed - converted)}"
            f" there were not converted): {again}"
        )
    changed = changed_sources(manifest.get("source_files", []))
    if changed:
        raise ValueError(
            f"{buffer_dir} holds a conversion of episode files that have changed since (same "
            f"names, other contents: {len(changed)} of them, e.g. {changed[0]}; a run "
            f"collected again under the same name?): {again}"
        )


def _record_moved(buffer_dir: Path, manifest: dict[str, Any], moved: list[dict[str, Any]]) -> None:
    """Rewrites the manifest with the moved files where they are now: each recorded file is
    paired with a moved one of its name and contents (two such are the same file), and its
    episodes' and skipped files' paths follow it."""
    now: dict[tuple[str, str], list[str]] = {}
    for source in moved:
        now.setdefault((Path(source["file"]).name, source["sha256"]), []).append(source["file"])
    new_path = {
        old["file"]: now[(Path(old["file"]).name, old["sha256"])].pop(0)
        for old in manifest["source_files"]
    }
    manifest["sources"] = [source["file"] for source in moved]
    manifest["source_files"] = moved
    for entry in [*manifest["episodes"], *manifest.get("skipped", [])]:
        entry["file"] = new_path.get(entry["file"], entry["file"])
    write_atomic(buffer_dir / MANIFEST, json.dumps(manifest, indent=1))


def converted_episodes(buffer_dir: str | Path) -> list[dict[str, Any]]:
    """The episodes of a converted folder, from its manifest: each one's ``file``, first
    ``row`` in the storage and ``steps`` (and the run and episode ids its log records)."""
    return list(_read_manifest(Path(buffer_dir))["episodes"])


def _read_manifest(buffer_dir: Path) -> dict[str, Any]:
    """The manifest of a converted folder; an :class:`EpisodeFormatError` naming it when it
    cannot be parsed (a manifest written before they were written atomically)."""
    path = buffer_dir / MANIFEST
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise EpisodeFormatError(path, f"unreadable manifest ({error})") from None
