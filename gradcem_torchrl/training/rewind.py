"""Putting a run folder back where its checkpoint left it, before a resume writes on.

A run killed some time after its last checkpoint has written episode files, evaluation
files and log rows that the resumed run will write again. Nothing is deleted: episode
files are renamed ``<name>.after-checkpoint`` (no longer listed as episodes), the cut
tail of each log file is appended to ``<name>.after-checkpoint``, and TensorBoard's event
files go to the folder ``tensorboard.after-checkpoint`` (named so that TensorBoard does not
list them as a run), replaced by one holding the rows the CSV logs kept.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from gradcem_torchrl.files import free_name
from gradcem_torchrl.logging.episode_files import EPISODE_SUFFIX
from gradcem_torchrl.training.layout import RunFolder, scalar_rows

__all__ = [
    "AFTER_CHECKPOINT",
    "Rewound",
    "rewind_episode_files",
    "rewind_logs",
    "rewind_run_episodes",
    "rewind_scalars",
    "rewind_tensorboard",
]

AFTER_CHECKPOINT = ".after-checkpoint"

_EVENTS_MARK, _EVENTS_ASIDE = "tfevents", "tf-events-after-checkpoint"
"""TensorBoard reads every file whose name holds ``tfevents`` as events of a run (its folder),
so a set-aside event file is renamed without it (rename it back to view it)."""


@dataclass(frozen=True)
class Rewound:
    """What a rewind moved aside."""

    files: tuple[Path, ...]
    """The episode files renamed, or the log files cut."""


def rewind_episode_files(folder: Path, prefix: str, keep: int) -> Rewound:
    """Renames ``{prefix}_{index}.mcap[.part]`` (and ``{prefix}_{index}.recovered.mcap``,
    which ``replay recover`` makes of a damaged file) with ``index >= keep`` aside.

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
    pattern = re.compile(rf"{re.escape(prefix)}_(\d+){EPISODE_SUFFIX}")
    moved = []
    for path in sorted(folder.iterdir()):
        match = pattern.match(path.name)
        if match and int(match.group(1)) >= keep:
            target = free_name(path, AFTER_CHECKPOINT)  # a second kill's: -2, never replaced
            os.replace(path, target)
            moved.append(target)
    return Rewound(tuple(moved))


def rewind_run_episodes(root: Path, keep: Mapping[str, int]) -> Rewound:
    """Every run subfolder of the episode folder ``root``: moves ``{prefix}_{index}.mcap[.part]``
    with ``index >= keep.get(prefix, 0)`` aside (:func:`rewind_episode_files`).

    All subfolders, not only the one named after the run: a run folder that was renamed
    or moved since its last session kept its files under the old name.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     for name in ("old/episode_000000.mcap", "old/episode_000001.mcap.part",
        ...                  "new/eval_000000.mcap"):
        ...         path = Path(tmp) / name
        ...         path.parent.mkdir(exist_ok=True)
        ...         _ = path.write_bytes(b"")
        ...     moved = rewind_run_episodes(Path(tmp), {"episode": 1})
        ...     sorted(p.name for p in moved.files)
        ['episode_000001.mcap.part.after-checkpoint', 'eval_000000.mcap.after-checkpoint']
    """
    if not root.is_dir():
        return Rewound(())
    prefixes = {
        match.group(1)
        for path in root.glob("*/*.mcap*")
        if (match := _EPISODE_FILE.match(path.name)) is not None
    }
    moved: list[Path] = []
    for folder in sorted(path for path in root.iterdir() if path.is_dir()):
        for prefix in sorted(prefixes):
            moved.extend(rewind_episode_files(folder, prefix, keep.get(prefix, 0)).files)
    return Rewound(tuple(moved))


_EPISODE_FILE = re.compile(rf"(.+)_\d+{EPISODE_SUFFIX}")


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


def rewind_tensorboard(folder: Path, scalars: Path, *, enabled: bool = True) -> Rewound:
    """Gives TensorBoard the rows of the CSV logs under ``scalars`` (cut by
    :func:`rewind_logs`) and nothing else.

    TensorBoard keeps every event an earlier session wrote, so after a resume the steps
    logged between the checkpoint and the kill would show twice. The event files in
    ``folder`` are moved to ``<folder>.after-checkpoint/``, ``tfevents`` in their names
    replaced by ``tf-events-after-checkpoint`` (else ``tensorboard --logdir`` over the run
    would show them as a run of their own), and one new event file is
    written with every CSV row, at its step (``train/loss.csv`` → ``train/loss``); the
    resumed session's logger adds its own file after it. Without event files the file is
    written only when TensorBoard is ``enabled`` (a run that logs to it from this session
    on still shows its earlier steps), and only if the CSVs hold rows.

    Returns:
        the event files moved aside.
    """
    events = sorted(folder.glob(f"*{_EVENTS_MARK}*")) if folder.is_dir() else []
    csvs = sorted(scalars.rglob("*.csv")) if scalars.is_dir() else []
    if not events and not (enabled and any(path.stat().st_size for path in csvs)):
        return Rewound(())
    aside = folder.with_name(folder.name + AFTER_CHECKPOINT)
    moved = []
    for path in events:
        aside.mkdir(exist_ok=True)
        target = aside / path.name.replace(_EVENTS_MARK, _EVENTS_ASIDE)
        os.replace(path, target)
        moved.append(target)
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(log_dir=str(folder))
    try:
        for path in csvs:
            name = path.relative_to(scalars).with_suffix("").as_posix()
            for step, value in scalar_rows(path):
                writer.add_scalar(name, value, step)
    finally:
        writer.close()
    return Rewound(tuple(moved))


def rewind_scalars(run: RunFolder, sizes: dict[str, int], *, tensorboard: bool) -> Rewound:
    """The run's CSV logs cut back to ``sizes`` (:func:`rewind_logs`) and its TensorBoard
    events rebuilt from what they kept (:func:`rewind_tensorboard`; ``tensorboard``: this
    session logs to TensorBoard); returns the cut files."""
    cut = rewind_logs(run.logs, sizes)
    rewind_tensorboard(run.tensorboard, run.scalar_logs, enabled=tensorboard)
    return cut
