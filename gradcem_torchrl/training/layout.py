"""The layout of a run folder, in one place: every path a run writes or reads."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchrl.checkpoint import Checkpoint

__all__ = ["RunFolder", "scalar_rows"]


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

    def holds_a_run(self) -> bool:
        """Checkpoints or logs of a run are here (a fresh run would mix with them). A folder
        whose run died before writing either does not count: training there is safe."""
        return self.has_checkpoint() or (self.logs.is_dir() and any(self.logs.rglob("*.csv")))

    def refuse_unless_free(self, resume: bool) -> None:
        """Raises :class:`FileExistsError` when a run cannot go here: the folder is a
        checkpoint, or (a fresh run, no ``resume``) it holds a run already, and
        :class:`NotADirectoryError` when it is a file."""
        if self.root.exists() and not self.root.is_dir():
            raise NotADirectoryError(
                f"{self.root} is a file, not a run folder: give a folder (it is created)."
            )
        if Checkpoint.is_checkpoint(self.root):
            raise FileExistsError(
                f"{self.root} is a checkpoint, not a run folder: train in another folder (to "
                "evaluate the checkpoint, pass it to pipelines.evaluate)."
            )
        if not resume and self.holds_a_run():
            raise FileExistsError(
                f"{self.root} already holds a training run (checkpoints or logs): pass "
                "resume=True (--resume) to continue it, or choose another run folder (or "
                "delete this one)."
            )


def scalar_rows(path: Path) -> list[tuple[int, float]]:
    """The ``(step, value)`` rows of one of TorchRL's ``CSVLogger`` files."""
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            step, value = line.split(",")
            rows.append((int(float(step)), float(value)))
    return rows
