"""The checkpoint folders of a :class:`~torchrl.checkpoint.CheckpointRotation`: their steps,
what a killed save leaves in the rotation folder, and a save over an existing step."""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

from torchrl.checkpoint import Checkpoint, CheckpointError, CheckpointRotation

from gradcem_torchrl.training.checksums import (
    CheckpointCorruptError,
    has_checksums,
    write_checksums,
)

__all__ = [
    "CHECKPOINT_PREFIX",
    "checkpoint_step",
    "refuse_unreadable_newer",
    "remove_leftovers",
    "replace_checkpoint",
]

CHECKPOINT_PREFIX = "checkpoint-"
"""The names of a rotation's entries before their step (TorchRL's default prefix)."""


def checkpoint_step(path: Path, prefix: str) -> int:
    """The step in a rotation entry's name (``prefix`` ends with ``-``), or -1 for other
    names (hidden staging folders, other prefixes, ``checkpoint-latest``)."""
    name = path.name.removesuffix(".torchrl")
    text = name[len(prefix) :] if name.startswith(prefix) else ""
    return int(text) if text.isdigit() else -1


def refuse_unreadable_newer(rotation: CheckpointRotation, latest: Path | None, use: str) -> None:
    """Raises :class:`CheckpointCorruptError` for a checkpoint folder newer than ``latest``
    (the newest the rotation can read) whose manifest is gone or damaged: the rotation
    skips such folders silently, and a ``use`` (``resume``, ``evaluate``) would take the
    older checkpoint for the run's."""
    directory, prefix = rotation.directory, f"{rotation.prefix}-"
    if not directory.is_dir():
        return
    newest = checkpoint_step(latest, prefix) if latest is not None else -1
    for folder in directory.iterdir():
        step = checkpoint_step(folder, prefix)
        if step <= newest or not folder.is_dir():
            continue
        try:  # read now: a live run may have published it since the rotation was listed
            Checkpoint.manifest(folder)
        except FileNotFoundError:  # no manifest, or pruned meanwhile
            if not folder.exists():
                continue
            problem = "has no manifest"
        except (CheckpointError, OSError, TypeError, ValueError) as error:
            problem = f"has a manifest that cannot be read ({error})"
        else:
            continue
        raise CheckpointCorruptError(
            f"{folder} (step {step}) is newer than the last readable checkpoint ({latest}) "
            f"but {problem}. If it is damaged, delete it to {use} from the older one (one "
            "written by a newer version loads with that version)."
        )


def remove_leftovers(rotation: CheckpointRotation) -> None:
    """Removes what a killed session left in ``rotation``'s folder.

    - The checkpoints without checksums after the newest with them, which no resume loads
      (where none has them: only a lone one, a kill's first save, not several, which predate
      checksums). Kept, they would count among the ``keep_last`` of the rotation's prune
      and could prune the only checkpoint with checksums.
    - The ``.stage-`` and ``.delete-`` folders of saves and prunes that a kill interrupted,
      :func:`replace_checkpoint`'s included; not ``.backup-``, ``.replacement-`` or
      ``.replaced-`` ones, which may hold the only copy of a checkpoint.
    """
    prefix, directory = f"{rotation.prefix}-", rotation.directory
    found = rotation.checkpoints()
    hashed = [checkpoint_step(path, prefix) for path in found if has_checksums(path)]
    unhashed = [path for path in found if not has_checksums(path)]
    if hashed or len(unhashed) == 1:
        for path in unhashed:
            if checkpoint_step(path, prefix) > max(hashed, default=-1):
                _remove(path)
    for dots in (".", ".."):  # ``..NAME.replacement-*.stage-*``: replace_checkpoint's staging
        for kind in ("stage", "delete"):
            for leftover in directory.glob(f"{dots}{prefix}*.{kind}-*"):
                _remove(leftover)


def replace_checkpoint(existing: Path, checkpoint: Checkpoint) -> Path:
    """Saves ``checkpoint`` over the checkpoint folder ``existing``, which stays whole until
    its replacement has its checksums: written beside it under a hidden name (which no
    rotation lists), then swapped in by two renames. Only a kill between the two renames
    (microseconds, against the seconds a save and its hashing take) leaves the step's old
    checkpoint hidden, as ``.NAME.replaced-*``: rename it back to resume from it."""
    for leftover in existing.parent.glob(f".{existing.name}.replacement-*"):  # a kill's
        shutil.rmtree(leftover)
    tag = uuid.uuid4().hex[:8]
    staged = existing.with_name(f".{existing.name}.replacement-{tag}")
    checkpoint.save(staged)
    write_checksums(staged)
    replaced = existing.with_name(f".{existing.name}.replaced-{tag}")
    os.replace(existing, replaced)
    os.replace(staged, existing)
    shutil.rmtree(replaced)
    return existing


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()
