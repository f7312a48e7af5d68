"""Files written whole or not at all: the one atomic write the package's writers share."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["write_atomic"]


def write_atomic(path: Path, data: str | bytes) -> Path:
    """Writes ``data`` to a temporary file next to ``path`` and renames it into place, so
    that a reader (or a process killed mid-write) never sees part of it; makes the folder.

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
    if isinstance(data, bytes):
        temporary.write_bytes(data)
    else:
        temporary.write_text(data)
    os.replace(temporary, path)
    return path
