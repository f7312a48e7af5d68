"""Files written whole or not at all: the atomic write of the package's writers of small files
(an episode log's recovery streams its rewrite, with the same steps, in ``logging.recover``)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["free_name", "write_atomic"]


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
