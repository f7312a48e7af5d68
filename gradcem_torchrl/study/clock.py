"""The wall-clock time of each evaluation of a training run, across its sessions.

:func:`~gradcem_torchrl.training.train` logs evaluations at env steps, not times; a
:class:`EvalClock` polls the run's evaluation log from a thread and stamps each new row
with the cell's seconds so far: the durations of its earlier sessions (killed ones
included: time redone after a resume is time the cell cost) plus this session's.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from types import TracebackType

from gradcem_torchrl.files import write_atomic
from gradcem_torchrl.training.layout import RunFolder

__all__ = ["EVAL_LOG", "EvalClock", "read_clock"]

EVAL_LOG = Path("scalars/eval/return_mean.csv")
"""The evaluation log a clock watches, relative to the run's log folder."""
CLOCK_FILE = "study-clock.json"


def read_clock(run_dir: Path) -> dict[int, float]:
    """``env step -> wall seconds`` of a run's evaluations (empty when never clocked)."""
    path = run_dir / CLOCK_FILE
    if not path.exists():
        return {}
    return {int(step): float(wall) for step, wall in json.loads(path.read_text())["rows"].items()}


class EvalClock:
    """Stamps each evaluation row of a run with the wall seconds its cell has run so far.

    A context manager around a training session. Rows already stamped are kept when they
    are before ``kept_below`` (the env steps of the checkpoint the session resumes from);
    rows the resume cuts and rewrites (see :func:`~gradcem_torchrl.training.rewind`) are
    stamped again when they reappear: the killed session's rows from ``kept_below`` on are
    not stamped while the log is as the session found it (a deterministic resume rewrites
    them with the same text, which a look between the cut and the rewrite may miss).

    Args:
        run_dir: the run folder (the clock file goes there).
        kept_below: earlier sessions' rows before this env step are kept (0: a fresh run).
        period: seconds between two looks at the log.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     log = RunFolder(Path(tmp)).logs / EVAL_LOG
        ...     log.parent.mkdir(parents=True)
        ...     with EvalClock(Path(tmp), kept_below=0, period=0.01):
        ...         _ = log.write_text("40,1.5\\n")
        ...     sorted(read_clock(Path(tmp)))
        [40]
    """

    def __init__(self, run_dir: Path, *, kept_below: int, period: float = 0.5) -> None:
        self.path = run_dir / CLOCK_FILE
        self.log = RunFolder(run_dir).logs / EVAL_LOG
        self.period = period
        self._kept_below = kept_below
        saved = json.loads(self.path.read_text()) if self.path.exists() else {}
        self.sessions: list[float] = list(saved.get("sessions", []))
        self.rows = {
            int(step): float(wall)
            for step, wall in saved.get("rows", {}).items()
            if int(step) < kept_below
        }
        self._offset = sum(self.sessions)
        self._mine: set[int] = set()
        self._stale: set[int] = set()
        self._found: tuple[int, int] | None = None
        self._lines = 0
        self._start = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="eval-clock", daemon=True)

    def __enter__(self) -> EvalClock:
        # The killed session's rows the resume will cut, and the log as it is before the cut.
        self._stale = {step for step in self._steps() if step >= self._kept_below}
        self._found = self._stamp_of_log()
        self._start = time.perf_counter()
        self.sessions.append(0.0)
        self._thread.start()
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        trace: TracebackType | None,
    ) -> None:
        self._stop.set()
        self._thread.join()
        self.poll()

    def _watch(self) -> None:
        while not self._stop.wait(self.period):
            self.poll()

    def poll(self) -> None:
        """Stamps the log's new rows and saves the clock (the session's time so far too)."""
        elapsed = time.perf_counter() - self._start
        lines = self._complete_lines()
        if len(lines) < self._lines:  # the resume cut rows of the killed session
            for step in self._mine:
                self.rows.pop(step, None)
            self._mine.clear()
        self._lines = len(lines)
        if self._stale and self._stamp_of_log() != self._found:
            self._stale = set()  # the log was written since: cut, and rewritten or not yet
        for line in lines:
            step = int(float(line.split(",", 1)[0]))
            if step not in self.rows and step not in self._stale:
                self.rows[step] = self._offset + elapsed
                self._mine.add(step)
        self.sessions[-1] = elapsed
        document = {"sessions": self.sessions, "rows": {str(k): v for k, v in self.rows.items()}}
        write_atomic(self.path, json.dumps(document))

    def _steps(self) -> list[int]:
        return [int(float(line.split(",", 1)[0])) for line in self._complete_lines()]

    def _stamp_of_log(self) -> tuple[int, int] | None:
        """The log's modification time and size (``None``: not written yet)."""
        if not self.log.exists():
            return None
        stat = self.log.stat()
        return stat.st_mtime_ns, stat.st_size

    def _complete_lines(self) -> list[str]:
        if not self.log.exists():
            return []
        text = self.log.read_text()
        return [line for line in text[: text.rfind("\n") + 1].splitlines() if line.strip()]
