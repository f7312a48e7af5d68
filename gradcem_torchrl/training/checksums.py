"""Checksums of checkpoint folders: written once a checkpoint is, verified before one loads."""

from __future__ import annotations

import hashlib
import json
import warnings
from collections.abc import Sequence
from pathlib import Path

from gradcem_torchrl.files import sha256, sync_folder, write_atomic

__all__ = [
    "CHECKSUMS",
    "CheckpointCorruptError",
    "checkpoint_digest",
    "has_checksums",
    "newest_complete",
    "verify_checksums",
    "write_checksums",
]

CHECKSUMS = "checksums.json"
"""The SHA-256 of every file of a checkpoint folder, written once the checkpoint is."""


class CheckpointCorruptError(ValueError):
    """A checkpoint's files are missing, truncated or changed since it was written."""


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.name != CHECKSUMS)


def checkpoint_digest(folder: Path) -> str:
    """A SHA-256 that tells checkpoints apart: that of ``folder/checksums.json`` (which holds
    every other file's, so another checkpoint, or the same run trained on, has another one);
    for a checkpoint written before checksums, of its files' own digests; for a checkpoint
    that is one file, of the file."""
    if folder.is_file():
        return sha256(folder)
    path = folder / CHECKSUMS
    if path.is_file():
        return sha256(path)
    digest = hashlib.sha256()
    for file in _files(folder):
        digest.update(f"{file.relative_to(folder)}:{sha256(file)}\n".encode())
    return digest.hexdigest()


def write_checksums(folder: Path) -> Path:
    """Writes ``folder/checksums.json`` (atomically) for every other file of ``folder``.

    Every file is synced to the disk as it is hashed, and so are the folders, before the
    checksums are written: the rotation prunes the previous checkpoint once they are, so
    a power cut after that must not find this one's files unwritten.
    """
    files = _files(folder)
    sums = {str(p.relative_to(folder)): sha256(p, sync=True) for p in files}
    for parent in sorted({p.parent for p in files} | {folder, folder.parent}):
        sync_folder(parent)
    path = write_atomic(folder / CHECKSUMS, json.dumps(sums, indent=1, sort_keys=True))
    sync_folder(folder)
    return path


def has_checksums(checkpoint: Path) -> bool:
    """Whether a checkpoint was written whole: its folder has its checksums (a file is an
    archive, written at once)."""
    return checkpoint.is_file() or (checkpoint / CHECKSUMS).is_file()


def newest_complete(checkpoints: Sequence[Path], *, stacklevel: int = 2) -> Path:
    """The newest of ``checkpoints`` (oldest first) that has its checksums, warning about
    the newer ones passed over; the newest of all if none has (they predate checksums, or
    the only one was interrupted: :func:`verify_checksums` says so)."""
    complete = [c for c in checkpoints if has_checksums(c)]
    if not complete:
        return checkpoints[-1]
    newer = checkpoints[checkpoints.index(complete[-1]) + 1 :]
    if newer:
        warnings.warn(
            f"{', '.join(map(str, newer))}: no {CHECKSUMS} yet (being written by a live run, "
            f"or interrupted): using {complete[-1]}",
            UserWarning,
            stacklevel=stacklevel + 1,
        )
    return complete[-1]


def verify_checksums(folder: Path) -> None:
    """Raises :class:`CheckpointCorruptError` naming every missing or changed file of the
    checkpoint ``folder``, or a missing ``checksums.json`` (files added since are not
    checked: nothing reads them)."""
    path = folder / CHECKSUMS
    if not path.exists():
        raise CheckpointCorruptError(
            f"{folder} has no {CHECKSUMS}: it was interrupted while being written (or "
            "predates checksums). Delete it to resume from the previous checkpoint."
        )
    try:
        expected = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointCorruptError(f"{path} is unreadable: {err}") from err
    actual = {str(p.relative_to(folder)) for p in _files(folder)}
    missing = sorted(set(expected) - actual)
    changed = sorted(n for n in set(expected) & actual if sha256(folder / n) != expected[n])
    if missing or changed:
        raise CheckpointCorruptError(
            f"{folder} is damaged: "
            + "; ".join(
                part
                for part in (
                    f"missing {', '.join(missing)}" if missing else "",
                    f"changed or truncated {', '.join(changed)}" if changed else "",
                )
                if part
            )
            + ". Delete it to resume from the previous checkpoint."
        )
