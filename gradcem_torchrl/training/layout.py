"""The layout of a run folder, in one place: every path a run writes or reads."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from torchrl.checkpoint import Checkpoint

from gradcem_torchrl.training.checksums import has_checksums
from gradcem_torchrl.training.rotation import CHECKPOINT_PREFIX, checkpoint_step

try:
    import fcntl
except ImportError:  # not POSIX: run folders are not locked
    fcntl = None

__all__ = ["RunFolder", "RunFolderBusyError", "RunLock", "scalar_rows"]


@dataclass(frozen=True)
class RunFolder:
    """Where a run keeps what it writes.

    Examples:
        >>> run = RunFolder(Path("runs/cpu"))
        >>> run.checkpoints.as_posix(), run.logs.as_posix(), run.config_file.name
        ('runs/cpu/checkpoints', 'runs/cpu/logs', 'config.json')
    """

    root: Path

    LOGS = "logs"
    """The CSV scalar logs' folder name (TorchRL's ``CSVLogger`` experiment name)."""
    TENSORBOARD = "tensorboard"
    """The TensorBoard event files' folder name (TorchRL's ``TensorboardLogger``'s)."""

    @property
    def checkpoints(self) -> Path:
        """The checkpoint rotation."""
        return self.root / "checkpoints"

    @property
    def logs(self) -> Path:
        """CSV scalars (``logs/scalars/...``)."""
        return self.root / self.LOGS

    @property
    def scalar_logs(self) -> Path:
        """The CSV files, one per scalar: ``train/loss`` in ``train/loss.csv``."""
        return self.logs / "scalars"

    @property
    def tensorboard(self) -> Path:
        """TensorBoard event files (``log.tensorboard``)."""
        return self.root / self.TENSORBOARD

    @property
    def buffers(self) -> Path:
        """Replay-buffer storage, one folder per session."""
        return self.root / "buffer"

    @property
    def config_file(self) -> Path:
        """The run's configuration as JSON."""
        return self.root / "config.json"

    @property
    def state_file(self) -> Path:
        """The counters at the end of the last session."""
        return self.root / "state.json"

    def scalars(self, name: str) -> list[tuple[int, float]]:
        """``(env step, value)`` rows of the CSV log ``name`` (e.g. ``eval/return_mean``),
        empty when the run never logged it."""
        path = self.scalar_logs / f"{name}.csv"
        return scalar_rows(path) if path.exists() else []

    def has_checkpoint(self) -> bool:
        """The checkpoint rotation holds something (a complete checkpoint or not), besides
        the hidden folder a kill during a save leaves (TorchRL stages a checkpoint in a
        dot-folder before renaming it into place)."""
        if not self.checkpoints.is_dir():
            return False
        return any(not path.name.startswith(".") for path in self.checkpoints.iterdir())

    def has_complete_checkpoint(self) -> bool:
        """The rotation holds a checkpoint with its checksums: one to resume from (a kill
        while the first one was being hashed leaves none)."""
        if not self.checkpoints.is_dir():
            return False
        return any(
            not path.name.startswith(".") and has_checksums(path)
            for path in self.checkpoints.iterdir()
        )

    def checkpoints_without_checksums(self) -> list[Path]:
        """The rotation's checkpoint folders that have no checksums (a kill while one was
        hashed, or checkpoints written before checksums)."""
        if not self.checkpoints.is_dir():
            return []
        return sorted(
            path
            for path in self.checkpoints.iterdir()
            if not path.name.startswith(".") and path.is_dir() and not has_checksums(path)
        )

    @property
    def lock_file(self) -> Path:
        """Locked by the session training in the folder (:meth:`lock`)."""
        return self.root / ".lock"

    def lock(self) -> RunLock:
        """The folder's session lock (held from :meth:`RunLock.acquire` to the end of a
        ``with`` block): a second session in the same folder is refused."""
        return RunLock(self)

    def holds_a_run(self) -> bool:
        """Checkpoints or logs of a run are here (a fresh run would mix with them). A folder
        whose run died before writing either does not count: training there is safe."""
        return self.has_checkpoint() or (self.logs.is_dir() and any(self.logs.rglob("*.csv")))

    def is_checkpoint_rotation(self) -> bool:
        """The folder holds rotation entries (``checkpoint-NNN`` checkpoints) and no run's
        ``config.json``: a run's ``checkpoints`` folder, not a run folder. A run folder may
        hold an exported checkpoint under another name."""
        if not self.root.is_dir() or self.config_file.exists():
            return False
        return any(
            checkpoint_step(path, CHECKPOINT_PREFIX) >= 0 and Checkpoint.is_checkpoint(path)
            for path in self.root.iterdir()
        )

    def refuse_unless_free(self, resume: bool) -> None:
        """Raises :class:`FileExistsError` when a run cannot go here: the folder is a
        checkpoint or a rotation of them (a run's ``checkpoints`` folder), or (a fresh run, no
        ``resume``) it holds a run already; :class:`FileNotFoundError` for a ``resume`` of a
        folder without a run (no checkpoint, no ``config.json``); and
        :class:`NotADirectoryError` when it is a file. It reads names and manifests, nothing
        a session writes, so it is called before the folder's lock is taken."""
        if self.root.exists() and not self.root.is_dir():
            raise NotADirectoryError(
                f"{self.root} is a file, not a run folder: give a folder (it is created)."
            )
        if Checkpoint.is_checkpoint(self.root):
            raise FileExistsError(
                f"{self.root} is a checkpoint, not a run folder: train in another folder (to "
                "evaluate the checkpoint, pass it to pipelines.evaluate)."
            )
        if self.is_checkpoint_rotation():
            raise FileExistsError(
                f"{self.root} holds checkpoints (a run's checkpoints folder, say), so it is not "
                "a run folder: train in another folder, or in the run folder above it."
            )
        if resume and not (self.has_checkpoint() or self.config_file.exists()):
            where = "holds no run" if self.root.exists() else "does not exist"
            raise FileNotFoundError(
                f"No checkpoint to resume from: {self.root} {where} (a typo? without "
                "--resume / resume=True a fresh run starts there)."
            )
        if not resume and self.holds_a_run():
            raise FileExistsError(
                f"{self.root} already holds a training run (checkpoints or logs): pass "
                "resume=True (--resume) to continue it, or choose another run folder (or "
                "delete this one)."
            )


def scalar_rows(path: Path) -> list[tuple[int, float]]:
    """The ``(step, value)`` rows of one of TorchRL's ``CSVLogger`` files. A last line without
    its newline is a row still being written (a live or killed run) and is left out.

    Raises:
        ValueError: a line that is not ``step,value``, naming the file and the line.
    """
    text = path.read_text()
    lines = text.splitlines()
    if lines and not text.endswith("\n"):
        lines.pop()
    rows = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            step, value = line.split(",")
            rows.append((int(float(step)), float(value)))
        except ValueError:
            raise ValueError(f"{path}, line {number}: {line!r} is not a step,value row") from None
    return rows


class RunFolderBusyError(OSError):
    """Another session is training in the run folder."""


class RunLock:
    """An exclusive lock on a run folder for one training session (``fcntl.flock`` on its
    ``.lock`` file, released when the session ends or its process dies).

    Two sessions in one folder (a ``--resume`` started while the run still trains) would
    rewind each other's logs, move each other's episode files aside and delete each other's
    replay storage. :meth:`acquire` is called once the folder exists (a run that is refused
    before it creates the folder leaves none); entering the ``with`` block acquires it if the
    folder exists already.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     with RunFolder(Path(tmp)).lock():
        ...         try:
        ...             RunFolder(Path(tmp)).lock().acquire()
        ...         except RunFolderBusyError as error:
        ...             print("refused")
        refused
    """

    def __init__(self, folder: RunFolder) -> None:
        self.folder = folder
        self._file = None

    def acquire(self) -> None:
        """Takes the lock (again: nothing); raises :class:`RunFolderBusyError` naming the
        other session's process when it holds it."""
        if self._file is not None or fcntl is None:
            return
        file = open(self.folder.lock_file, "a+")  # noqa: SIM115 (held until release)
        try:
            fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            file.seek(0)
            holder = file.read().strip() or "unknown"
            file.close()
            raise RunFolderBusyError(
                f"{self.folder.root} is in use by another training session (process "
                f"{holder}): wait for it to end, or stop it, before training there again."
            ) from None
        file.seek(0)
        file.truncate()
        file.write(f"{os.getpid()}\n")
        file.flush()
        self._file = file

    def release(self) -> None:
        if self._file is not None:
            self._file.close()  # closing the file releases the lock
            self._file = None

    def __enter__(self) -> RunLock:
        if self.folder.root.is_dir():
            self.acquire()
        return self

    def __exit__(self, *raised: object) -> None:
        self.release()
