"""What a converted buffer's manifest records of its files, to tell a conversion that can be
reused from one that cannot: the storage files' sizes (a truncated copy is refused before it
is mapped) and each episode file's size, modification time and SHA-256 (a log collected
again under the same name is not taken for the one converted)."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import Any

from gradcem_torchrl.files import sha256, sync_folder
from gradcem_torchrl.logging.errors import EpisodeFormatError

__all__ = [
    "changed_sources",
    "check_storage_sizes",
    "moved_sources",
    "source_fingerprint",
    "storage_sizes",
    "sync_tree",
]


def storage_sizes(folder: Path) -> dict[str, int]:
    """``relative path -> bytes`` of every file under a converted buffer's ``storage``."""
    return {
        path.relative_to(folder).as_posix(): path.stat().st_size
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


def check_storage_sizes(folder: Path, recorded: dict[str, int], fix: str) -> None:
    """Raises :class:`EpisodeFormatError` naming the first storage file of ``folder`` that
    is missing or not the size the conversion wrote (``fix`` says what to run instead):
    mapped, a short file would be filled with zeros and read as steps."""
    for name, size in recorded.items():
        path = folder / name
        if not path.is_file():
            raise EpisodeFormatError(path, f"missing from the converted buffer; {fix}")
        found = path.stat().st_size
        if found != size:
            raise EpisodeFormatError(
                path,
                f"holds {found} bytes, the conversion wrote {size}: the buffer is damaged (an "
                f"interrupted copy?), and mapped it would read zeros as steps; {fix}",
            )


def sync_tree(folder: Path) -> None:
    """Syncs every file under ``folder``, and the folders, to the disk: a manifest written
    after this never sits, after a power cut, beside storage files the cut left unwritten
    (of the right size, but zeros, which the size check would not see)."""
    paths = sorted(folder.rglob("*"))
    for path in paths:
        if path.is_file():
            with open(path, "rb") as stream:
                os.fsync(stream.fileno())
    for directory in [folder, *(p for p in paths if p.is_dir())]:
        sync_folder(directory)


def source_fingerprint(path: Path) -> dict[str, Any]:
    """An episode file as a conversion records it: its resolved path, size, modification
    time (ns) and SHA-256."""
    stat = path.stat()
    return {
        "file": str(path.resolve()),
        "size": stat.st_size,
        "mtime_ns": stat.st_mtime_ns,
        "sha256": sha256(path),
    }


def changed_sources(recorded: list[dict[str, Any]]) -> list[str]:
    """The recorded episode files whose content is not what was converted: another size, or
    another modification time and another SHA-256 (a copy with a new time is the same
    file; the hash is only read when the time differs)."""
    changed = []
    for source in recorded:
        path = Path(source["file"])
        stat = path.stat()
        moved = stat.st_mtime_ns != source["mtime_ns"]
        if stat.st_size != source["size"] or (moved and sha256(path) != source["sha256"]):
            changed.append(source["file"])
    return changed


def moved_sources(recorded: list[dict[str, Any]], files: list[Path]) -> list[dict[str, Any]]:
    """The fingerprints of ``files`` when they are the recorded episode files moved elsewhere
    (the same names and contents: size and SHA-256, wherever they are now), else ``[]``.
    Sizes are compared first, so a folder of other files is told apart without reading it."""
    if not recorded or len(recorded) != len(files):
        return []
    ours = Counter((Path(r["file"]).name, r["size"]) for r in recorded)
    if ours != Counter((f.name, f.stat().st_size) for f in files):
        return []
    found = [source_fingerprint(file) for file in files]
    hashed = Counter((Path(r["file"]).name, r["sha256"]) for r in recorded)
    same = hashed == Counter((Path(f["file"]).name, f["sha256"]) for f in found)
    return found if same else []
