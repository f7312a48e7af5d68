"""Files written whole or not at all: the atomic write of the package's writers of small files
(an episode log's recovery streams its rewrite, with the same steps, in ``logging.recover``),
and the hashing and syncing that checkpoints and converted buffers share."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["free_name", "sha256", "sync_folder", "write_atomic"]


def write_atomic(path: Path, data: str | bytes) -> Path:
    """Writes ``data`` (text as UTF-8) to a temporary file next to ``path``, syncs it and
    renames it into place, so that a reader (or a process killed mid-write) never sees part
    of it; makes the folder.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> write_atomic(folder / "a" / "notes.txt", "done").read_text()
        'done'
        >>> sorted(p.name for p in (folder / "a").iterdir())  # no temporary file left
        ['notes.txt']
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(temporary, "wb") as stream:
            stream.write(data if isinstance(data, bytes) else data.encode())
            stream.flush()
            os.fsync(stream.fileno())  # on disk before the rename makes it the file
        os.replace(temporary, path)
    finally:  # a failed write (a full disk) leaves no temporary file behind
        temporary.unlink(missing_ok=True)
    return path


def free_name(path: Path, suffix: str) -> Path:
    """``path`` with ``suffix`` appended, and ``-2``, ``-3``... when that name is taken: where
    to move a file aside without replacing one moved there before.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> _ = (folder / "a.mcap.old").write_text("")
        >>> free_name(folder / "a.mcap", ".old").name
        'a.mcap.old-2'
    """
    candidate, number = path.with_name(path.name + suffix), 1
    while candidate.exists():
        number += 1
        candidate = path.with_name(f"{path.name}{suffix}-{number}")
    return candidate


def sha256(path: Path, *, sync: bool = False) -> str:
    """The file's SHA-256; with ``sync``, its data flushed to the disk too (``fsync``)."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
        if sync:
            os.fsync(stream.fileno())
    return digest.hexdigest()


def sync_folder(folder: Path) -> None:
    """Makes the entries of ``folder`` (names, renames) durable, where the OS allows it: a
    folder that cannot be opened as a file (Windows) or synced (some network and FUSE
    mounts) is left to the file system."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)
