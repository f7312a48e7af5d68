"""Putting a run folder back where its checkpoint left it, before a resume writes on.

A run killed some time after its last checkpoint has written episode files, evaluation
files and log rows that the resumed run will write again. Nothing is deleted: episode
files are renamed ``<name>.after-checkpoint`` (no longer listed as episodes) and the cut
tail of each log file is appended to ``<name>.after-checkpoint``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

__all__ = ["AFTER_CHECKPOINT", "Rewound", "rewind_episode_files", "rewind_logs"]

AFTER_CHECKPOINT = ".after-checkpoint"


@dataclass(frozen=True)
class Rewound:
    """What a rewind moved aside."""

    files: tuple[Path, ...]
    """The episode files renamed, or the log files cut."""


def rewind_episode_files(folder: Path, prefix: str, keep: int) -> Rewound:
    """Renames ``{prefix}_{index}.mcap[.part]`` with ``index >= keep`` aside.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     for i in range(3):
        ...         _ = (Path(tmp) / f"episode_{i:06d}.mcap").write_bytes(b"")
        ...     moved = rewind_episode_files(Path(tmp), "episode", keep=2)
        ...     sorted(p.name for p in Path(tmp).iterdir())
        ['episode_000000.mcap', 'episode_000001.mcap', 'episode_000002.mcap.after-checkpoint']
    """
    if not folder.is_dir():
        return Rewound(())
    pattern = re.compile(rf"{re.escape(prefix)}_(\d+)\.mcap(\.part)?$")
    moved = []
    for path in sorted(folder.iterdir()):
        match = pattern.match(path.name)
        if match and int(match.group(1)) >= keep:
            target = path.with_name(path.name + AFTER_CHECKPOINT)
            os.replace(path, target)
            moved.append(target)
    return Rewound(tuple(moved))


def rewind_logs(folder: Path, sizes: dict[str, int]) -> Rewound:
    """Cuts every ``.csv`` under ``folder`` back to its size in ``sizes`` (0 if absent).

    The cut bytes are appended to ``<file>.after-checkpoint`` first.
    """
    if not folder.is_dir():
        return Rewound(())
    cut = []
    for path in sorted(folder.rglob("*.csv")):
        size = sizes.get(str(path.relative_to(folder)), 0)
        if path.stat().st_size <= size:
            continue
        with open(path, "rb+") as stream:
            stream.seek(size)
            tail = stream.read()
            with open(path.with_name(path.name + AFTER_CHECKPOINT), "ab") as aside:
                aside.write(tail)
                aside.flush()
                os.fsync(aside.fileno())
            stream.truncate(size)
        cut.append(path)
    return Rewound(tuple(cut))
