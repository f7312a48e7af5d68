"""Episode logs into a TorchRL replay buffer with memory-mapped storage (convert once).

Reading MCAP per sample would be far too slow for training: :func:`convert_to_buffer` decodes
every episode once into a ``LazyMemmapStorage`` folder, and
:func:`~gradcem_torchrl.logging.buffer_load.load_replay_buffer` maps it back in milliseconds.

A buffer holds one set of entries: those common to every converted episode. A run's folder
mixes random seed episodes (no planner diagnostics) with planned ones (with them): the
diagnostics are then left out, with a :class:`LeftOutEntriesWarning` naming them and the
manifest recording them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import warnings
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from tqdm import tqdm

from gradcem_torchrl.files import sync_folder, write_atomic
from gradcem_torchrl.logging.buffer_files import source_fingerprint, storage_sizes, sync_tree
from gradcem_torchrl.logging.errors import (
    EpisodeFormatError,
    LeftOutEntriesWarning,
    SkippedEpisodesWarning,
)
from gradcem_torchrl.logging.folder import list_episode_files
from gradcem_torchrl.logging.layout import as_tuple
from gradcem_torchrl.logging.reader import Entry, EpisodeLog, Key, data_entries, read_episode_log
from gradcem_torchrl.logging.summary import EpisodeSummary, summarize
from gradcem_torchrl.logging.writer import PART_SUFFIX

__all__ = ["CONVERTING", "MANIFEST", "convert_to_buffer"]

MANIFEST = "episodes.json"
"""A converted folder's manifest: its episodes, entries and sources; written last."""
CONVERTING = ".converting"
"""The marker of a conversion under way that earlier versions wrote: a folder holding it and
no manifest is an interrupted conversion, which the next one may clear."""
STAGING = ".staging"
"""Where a conversion is written inside ``out`` before it replaces the earlier one there:
killed or refused while writing, it leaves that one as it was."""
_FORMAT = "gradcem_torchrl.buffer/1"


def convert_to_buffer(
    path: str | Path,
    out: str | Path,
    *,
    traj_key: NestedKey = ("collector", "traj_ids"),
    include_partial: bool = False,
    overwrite: bool = False,
    progress: bool = False,
    skip_damaged: bool = False,
) -> Path:
    """Decodes every episode of ``path`` into a memory-mapped storage folder ``out``.

    Each episode's steps get its number (0, 1, ... in file order) under ``traj_key``, so a
    ``SliceSampler(traj_key=traj_key, strict_length=True)`` never crosses episodes.
    The buffer holds the entries every episode (with steps) holds; the others are left out
    with a :class:`LeftOutEntriesWarning`. ``out/episodes.json`` lists the episodes (file,
    first row, steps, return), the entries kept (``"entries"``) and those left out
    (``"left_out"``: each with the number of episodes that hold it), every source file
    (``"sources"``, absolute paths) and those skipped (``"skipped"``); it is written last,
    so a folder without it is an interrupted conversion. Every file is read and CRC-checked before
    anything is written: damaged or invalid files are all named in one error, or, with
    ``skip_damaged``, left out with a :class:`SkippedEpisodesWarning`.

    Args:
        path (str or Path): an episode file or folder.
        out (str or Path): the buffer folder (created).
        traj_key (NestedKey): where the episode numbers go.
        include_partial (bool): also convert ``.mcap.part`` files.
        overwrite (bool): replace an existing conversion in ``out``.
        progress (bool): show a progress bar.
        skip_damaged (bool): convert the readable episodes of a folder that also holds
            damaged or invalid files (else an error names them all).

    Returns:
        ``out``.

    Raises:
        EpisodeFormatError: an entry every episode holds has another shape or dtype in one
            of them (named, with the entry); or files that cannot be read (all named), without
            ``skip_damaged``.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from gradcem_torchrl.logging import EpisodeWriter, RunInfo, load_replay_buffer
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
    _refuse_out(out, overwrite)
    files = list_episode_files(path, include_partial=include_partial)
    if not files:
        raise FileNotFoundError(f"{path}: no episode files")
    summaries, skipped = _readable(path, files, include_partial, skip_damaged, progress)
    total = sum(s.steps for s in summaries)
    if not total:  # before the clear: an earlier conversion is not dropped for nothing
        raise _no_complete_step(path, files)
    stored, left_out = _common_entries(summaries)  # before anything is written, as above
    staging = out / STAGING
    if staging.exists():  # a killed conversion's
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    try:
        episodes, fingerprints = _write_storage(staging, summaries, stored, traj_key, progress)
        if not episodes:
            raise _no_complete_step(path, files)
        if left_out:
            note = _left_out_note(path, left_out, len(episodes))
            warnings.warn(note, LeftOutEntriesWarning, 2)
        manifest = {
            "format": _FORMAT,
            "steps": sum(e["steps"] for e in episodes),
            "traj_key": list(as_tuple(traj_key)),
            **_entries_manifest(stored, left_out),
            "episodes": episodes,
            "sources": [str(file.resolve()) for file in files],  # whatever the working folder
            "source_files": [fingerprints.get(f) or _fingerprint(f) for f in files],  # --resume
            "storage_files": storage_sizes(staging / "storage"),  # a damaged copy is refused
            "include_partial": include_partial,
            "skipped": [
                {"file": str(f.resolve()), "status": st, "error": e} for f, st, e in skipped
            ],
        }
        write_atomic(staging / MANIFEST, json.dumps(manifest, indent=1))
        sync_folder(staging)  # the staged storage's and manifest's entries too
    except BaseException:  # refused or interrupted: the earlier conversion stays as it was
        shutil.rmtree(staging, ignore_errors=True)
        raise
    _swap_in(out)
    return out


def _write_storage(
    staging: Path,
    summaries: list[EpisodeSummary],
    stored: dict[Key, Entry],
    traj_key: NestedKey,
    progress: bool,
) -> tuple[list[dict[str, Any]], dict[Path, dict[str, Any]]]:
    """The summarised episodes written into ``staging/storage``; returns the manifest's
    episode entries and each read file's fingerprint, taken as it was read."""
    total = sum(s.steps for s in summaries)
    storage = LazyMemmapStorage(max(total, 1), scratch_dir=staging / "storage")
    buffer = TensorDictReplayBuffer(storage=storage)
    fingerprints: dict[Path, dict[str, Any]] = {}
    logs = _read_logs(summaries, progress, fingerprints)
    episodes = _extend(buffer, logs, stored, traj_key=traj_key, total=total)
    if episodes:
        storage.dumps(staging / "storage")
        sync_tree(staging / "storage")  # on the disk before the manifest that vouches for it
    return episodes, fingerprints


def _swap_in(out: Path) -> None:
    """Replaces the conversion in ``out`` with the one written in its staging folder. Only
    now does an earlier one go; ``out`` holds a conversion again once the new manifest, moved
    in last and whole, is there. A swap killed midway is finished by calling this again
    (:func:`finish_swap`): the staged manifest is written only once its storage is."""
    staging = out / STAGING
    (out / MANIFEST).unlink(missing_ok=True)
    if (staging / "storage").exists():  # not moved in yet
        _clear(out)
        (out / CONVERTING).unlink(missing_ok=True)  # an earlier version's marker
        (staging / "storage").rename(out / "storage")
        sync_folder(out)  # the storage in place on the disk before the manifest is
    os.replace(staging / MANIFEST, out / MANIFEST)
    staging.rmdir()
    sync_folder(out)


def finish_swap(out: Path) -> bool:
    """Finishes the swap of a conversion killed while it replaced the earlier one (``out``
    holds no manifest, its staging folder a whole conversion); returns whether it did."""
    if (out / MANIFEST).exists() or not (out / STAGING / MANIFEST).exists():
        return False
    _swap_in(out)
    return True


def _refuse_out(out: Path, overwrite: bool) -> None:
    """A :class:`FileExistsError` when ``out`` holds a conversion (unless ``overwrite``) or
    files that are not a conversion's (whatever ``overwrite`` says)."""
    if (out / MANIFEST).exists() and not overwrite:
        raise FileExistsError(f"{out} holds a converted buffer (pass overwrite=True)")
    ours = any((out / name).exists() for name in (MANIFEST, CONVERTING, STAGING))
    if out.is_dir() and any(out.iterdir()) and not ours:
        raise FileExistsError(
            f"{out} holds other files than a converted buffer: convert into a new or empty "
            "folder (nothing there is touched)."
        )


def _no_complete_step(path: str | Path, files: list[Path]) -> EpisodeFormatError:
    return EpisodeFormatError(
        Path(path), f"none of its {len(files)} episode files holds a complete step"
    )


UNREADABLE = ("damaged", "invalid")
"""The summary statuses of files a conversion cannot read (:class:`EpisodeSummary`)."""


Skipped = list[tuple[Path, str, str]]
"""Files a conversion could not read: (file, summary status, error)."""


def _readable(
    path: str | Path, files: list[Path], include_partial: bool, skip_damaged: bool, progress: bool
) -> tuple[list[EpisodeSummary], Skipped]:
    """The summaries of the files a conversion can read, from a full, CRC-checked read of
    every file (the summary section alone would not show a changed byte of the data), and
    those it cannot: refused in one error naming them all, unless ``skip_damaged`` leaves
    something to convert (then a :class:`SkippedEpisodesWarning`)."""
    summaries = summarize(path, include_partial=include_partial, check=True, progress=progress)
    skipped = [(s.path, s.status, s.error) for s in summaries if s.status in UNREADABLE]
    if skipped:
        skipping = skip_damaged and len(skipped) < len(files)
        note = _unreadable_note(skipped, len(files), skipping=skipping)
        if not skipping:
            raise EpisodeFormatError(Path(path), note)
        warnings.warn(note, SkippedEpisodesWarning, 3)
    return [s for s in summaries if s.status not in UNREADABLE], skipped


def _unreadable_note(bad: Skipped, files: int, *, skipping: bool) -> str:
    named = "; ".join(f"{error} ({status})" for _, status, error in bad)
    if skipping:
        return f"left out {len(bad)} of its {files} episode files, which cannot be read: {named}"
    return (
        f"{len(bad)} of its {files} episode files cannot be read: {named}. Repair them "
        "(python -m pipelines.replay recover FILE), move them away, or convert without them "
        "(convert_to_buffer(..., skip_damaged=True); python -m pipelines.replay convert PATH "
        "--out BUFFER --skip-damaged, where offline training finds BUFFER = RUN/buffer)"
    )


def _read_logs(
    summaries: list[EpisodeSummary], progress: bool, fingerprints: dict[Path, dict[str, Any]]
) -> Iterator[EpisodeLog]:
    """The summarised files, decoded, each one's fingerprint put in ``fingerprints`` as it is
    read; a ``.part`` file a live run went on writing since its summary is cut to the steps
    the summary counted (which the storage was sized for)."""
    for summary in tqdm(summaries, desc="episodes", unit="file", disable=not progress):
        try:
            log = read_episode_log(summary.path)
        except FileNotFoundError:
            raise _gone(summary.path) from None
        fingerprints[summary.path] = _fingerprint(summary.path)
        if summary.path.name.endswith(PART_SUFFIX) and log.steps > summary.steps:
            log = dataclasses.replace(log, data=log.data[: summary.steps])
        yield log


def _fingerprint(file: Path) -> dict[str, Any]:
    try:
        return source_fingerprint(file)
    except FileNotFoundError:
        raise _gone(file) from None


def _gone(file: Path) -> EpisodeFormatError:
    return EpisodeFormatError(
        file,
        "was moved or deleted while it was being converted (a live run's episode that "
        "finished, renamed from .part to .mcap?): convert again",
    )


def _entries_manifest(stored: dict[Key, Entry], left_out: dict[Key, int]) -> dict[str, list]:
    return {
        "entries": [list(k) for k in sorted(stored)],
        "left_out": [{"entry": list(k), "episodes": n} for k, n in sorted(left_out.items())],
    }


def _common_entries(
    summaries: Sequence[EpisodeSummary],
) -> tuple[dict[Key, Entry], dict[Key, int]]:
    """The entries every episode with steps holds, with their shape and dtype, and the
    others with the number of episodes that hold them.

    Raises:
        EpisodeFormatError: a common entry of another shape or dtype in some episode.
    """
    episodes = [s for s in summaries if s.steps]
    counts = Counter(key for s in episodes for key in s.entries)
    stored = {}
    for key in sorted(k for k, n in counts.items() if n == len(episodes)):
        first = episodes[0]
        for other in episodes[1:]:
            if other.entries[key] != first.entries[key]:
                raise EpisodeFormatError(
                    other.path,
                    f"entry {key} is {_describe(other.entries[key])}, but "
                    f"{_describe(first.entries[key])} in {first.path}: one buffer cannot hold "
                    "both (convert these episodes apart)",
                )
        stored[key] = first.entries[key]
    left_out = {k: n for k, n in counts.items() if n < len(episodes)}
    return stored, left_out


def _describe(entry: Entry) -> str:
    shape, dtype = entry
    return f"{dtype} of shape {list(shape)}"


def _left_out_note(path: str | Path, left_out: dict[Key, int], episodes: int) -> str:
    entries = ", ".join(f"{k} (in {n} of {episodes})" for k, n in sorted(left_out.items()))
    return (
        f"{path}: left out of the buffer the {len(left_out)} entries that not every episode "
        f"holds: {entries}; it keeps the entries common to all {episodes} episodes"
    )


def _clear(out: Path) -> None:
    """Drops an earlier conversion in ``out``: finished (overwritten) or interrupted."""
    (out / MANIFEST).unlink(missing_ok=True)
    if (out / "storage").exists():  # an earlier (overwritten or interrupted) conversion
        shutil.rmtree(out / "storage")


def _extend(
    buffer: TensorDictReplayBuffer,
    logs: Iterable[EpisodeLog],
    stored: dict[Key, Entry],
    *,
    traj_key: NestedKey,
    total: int,
) -> list[dict[str, Any]]:
    """Writes the ``stored`` entries of each non-empty episode into ``buffer``, numbered by
    its index under ``traj_key``.

    Returns the manifest's episode entries (file, first row, steps, ids).
    """
    episodes, row = [], 0
    for index, log in enumerate(logs):
        if log.steps == 0:
            continue
        data = _stored(log, stored)
        data.set(traj_key, torch.full((log.steps,), index, dtype=torch.int64))
        if row + log.steps > total:
            raise EpisodeFormatError(log.path, "holds more steps than its summary said")
        buffer.extend(data)
        episodes.append(
            {"file": str(log.path.resolve()), "row": row, "steps": log.steps, **_ids(log)}
        )
        row += log.steps
    return episodes


def _stored(log: EpisodeLog, stored: dict[Key, Entry]) -> TensorDictBase:
    """The ``stored`` entries of an episode, checked against its summary's."""
    entries = data_entries(log.data)
    for key, expected in stored.items():
        if entries.get(key) != expected:
            found = "missing" if key not in entries else _describe(entries[key])
            raise EpisodeFormatError(
                log.path, f"entry {key} is {found}, but its summary said {_describe(expected)}"
            )
    return log.data.select(*stored)


def _ids(log: EpisodeLog) -> dict[str, Any]:
    end = log.end or {}
    return {
        "run_id": log.start.get("run_id"),
        "episode": log.start.get("episode"),
        "return": end.get("return"),
    }
