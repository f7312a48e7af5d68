"""Runs a grid's cells: finished ones skipped, the others in one-thread processes.

The child processes are this module run as a script (``python -m
gradcem_torchrl.study.runner GRID CELL RESULTS RUNS``), with ``OMP_NUM_THREADS=1``; each
writes its output to ``RUN_DIR.log`` beside its run folder.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from gradcem_torchrl.study.cells import CellPaths, cell_status, finished_curve, run_cell
from gradcem_torchrl.study.curves import Curve
from gradcem_torchrl.study.grid import GRIDS, Cell

__all__ = ["CellFailed", "result_line", "run_cells"]

OnResult = Callable[[Cell, Curve | None, str], None]
"""``on_result(cell, curve, how)``: ``how`` is ``done before``, ``done`` or ``failed: ...``
(then ``curve`` is ``None``)."""


PARENT = "GRADCEM_STUDY_PARENT"
"""The environment variable that gives a cell's child process the study's pid."""


class CellFailed(RuntimeError):
    """Cells that failed (the others finished): names each, with the tail of its output."""


def result_line(cell: Cell, curve: Curve, how: str) -> str:
    """One line on a finished cell: final eval return, env steps, wall time, cross-evaluation.

    Examples:
        >>> from gradcem_torchrl.study.curves import CurvePoint
        >>> point = CurvePoint(80, 4, 11.54, 12.6, 5.02, 10.5)
        >>> cell = GRIDS["debug"].cells()[0]
        >>> result_line(cell, Curve({}, {}, 4.0, (point,)), "done")
        'cartpole-swingup/cem/seed-0: eval return 11.5 at 80 env steps (4 episodes), 5.0 s (done)'
    """
    last = curve.points[-1]
    return (
        f"{cell.name}: eval return {last.eval_return:.1f} at {last.env_steps} env steps "
        f"({last.episodes} episodes), {last.wall_s:.1f} s ({how})"
    )


def run_cells(
    cells: Sequence[Cell],
    results: Path,
    runs: Path,
    *,
    jobs: int = 2,
    on_result: OnResult | None = None,
) -> dict[str, Curve]:
    """Finishes every cell: ``jobs`` child processes at once (1: in this process).

    Every cell's status is read first, so a corrupt result file stops the study before
    anything trains (:class:`~gradcem_torchrl.study.curves.ResultFileError`).

    Returns:
        ``cell name -> curve`` of the finished cells.

    Raises:
        CellFailed: some cells failed; the others ran to the end.
    """
    paths = [CellPaths(cell, results, runs) for cell in cells]
    statuses = [cell_status(path) for path in paths]
    curves: dict[str, Curve] = {}
    failures: list[str] = []

    def report(path: CellPaths, curve: Curve | None, how: str) -> None:
        if curve is not None:
            curves[path.cell.name] = curve
        else:
            failures.append(f"{path.cell.name}: {how}")
        if on_result is not None:
            on_result(path.cell, curve, how)

    pending = []
    for path, status in zip(paths, statuses, strict=True):
        if status == "finished":
            report(path, finished_curve(path), "done before")
        else:
            pending.append(path)
    if jobs == 1:
        for path in pending:
            try:
                curve = run_cell(path)[0]
            except Exception as error:  # the other cells still run; KeyboardInterrupt stops
                report(path, None, f"failed: {type(error).__name__}: {error}")
            else:
                report(path, curve, "done")
    elif pending:
        _run_children(pending, jobs, report)
    if failures:
        raise CellFailed("Cells failed:\n" + "\n".join(failures))
    return curves


def _run_children(pending: list[CellPaths], jobs: int, report) -> None:
    """Runs the cells in ``jobs`` child processes at once. An interrupt (Ctrl-C) or an
    error here starts no further cell and stops the running ones before it is raised."""
    grid = pending[0].cell.grid
    if GRIDS.get(grid.name) != grid:
        raise ValueError(
            f"jobs > 1 runs cells in child processes, which look the grid up by name in "
            f"GRIDS: {grid.name!r} is not the registered grid of that name. Register it, or "
            "run with jobs=1."
        )
    children = _Children()
    pool = ThreadPoolExecutor(max_workers=jobs)
    with _stopping_on(signal.SIGTERM, signal.SIGHUP):
        try:
            futures = {pool.submit(_run_child, path, children): path for path in pending}
            for future in as_completed(futures):
                error = future.result()
                path = futures[future]
                if error is None:
                    report(path, finished_curve(path), "done")
                else:
                    report(path, None, f"failed: {error}")
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            children.stop()
            raise
        finally:
            pool.shutdown(wait=True)


class _Children:
    """The cells' running processes. Once :meth:`stop` is called, those running are
    terminated and any a thread was about to start is not started (a stop while a thread is
    inside ``Popen`` would otherwise leave that cell training, and the study waiting)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running: set[subprocess.Popen] = set()
        self._stopped = False

    def start(self, command: list[str], **kwargs: Any) -> subprocess.Popen | None:
        """The started process, or ``None`` once stopped."""
        with self._lock:
            if self._stopped:
                return None
            child = subprocess.Popen(command, **kwargs)
            self._running.add(child)
            return child

    def finished(self, child: subprocess.Popen) -> None:
        with self._lock:
            self._running.discard(child)

    def stop(self) -> None:
        with self._lock:
            self._stopped = True
            for child in self._running:
                child.terminate()


@contextlib.contextmanager
def _stopping_on(*signals: signal.Signals) -> Iterator[None]:
    """``signals`` (a ``kill``, a closed terminal) raise :class:`SystemExit` in the main thread
    while the block runs, as Ctrl-C raises ``KeyboardInterrupt``, so that the cells' child
    processes are stopped before this one ends instead of training on as orphans. Only the
    first does: a second one would interrupt that stop. Nothing changes off the main thread,
    where Python cannot take signals."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    stopping = []

    def stop(signum: int, frame: Any) -> None:
        if stopping:  # a second signal: the first one's stop is under way, let it finish
            return
        stopping.append(signum)
        raise SystemExit(128 + signum)

    # A signal ignored (SIGHUP under nohup, so that a study outlives its terminal) stays so.
    caught = [each for each in signals if signal.getsignal(each) is not signal.SIG_IGN]
    previous = {each: signal.signal(each, stop) for each in caught}
    try:
        yield
    finally:
        for each, handler in previous.items():
            signal.signal(each, handler)


def _run_child(paths: CellPaths, children: _Children) -> str | None:
    """Runs one cell in a one-thread child process; ``None`` or the tail of its output."""
    log = paths.run_dir.with_name(paths.run_dir.name + ".log")
    log.parent.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "gradcem_torchrl.study.runner", paths.cell.grid.name]
    command += [paths.cell.name, str(paths.results), str(paths.runs)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", PARENT: str(os.getpid())}
    with open(log, "a") as out:  # appended: an earlier session's traceback is kept
        out.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} {paths.cell.name}\n")
        out.flush()
        child = children.start(command, stdout=out, stderr=subprocess.STDOUT, env=env)
        if child is None:
            return "not started: the study was stopping"
        try:
            returncode = child.wait()
        finally:
            children.finished(child)
    if returncode == 0:
        return None
    return f"exit status {returncode}, {log}:\n{log.read_text()[-2000:]}"


def _child(argv: Sequence[str]) -> None:
    grid, name, results, runs = argv
    import torch

    torch.set_num_threads(1)
    _exit_with_parent(int(os.environ.get(PARENT, os.getppid())))
    run_cell(CellPaths(GRIDS[grid].cell(name), Path(results), Path(runs)))


def _exit_with_parent(parent: int, period: float = 1.0) -> threading.Thread:
    """Ends this process, as a kill would (``SIGTERM``), within ``period`` seconds of the end
    of its parent (the pid ``parent``, as the parent passed it: one that died while this
    process started is seen too): a study killed with ``SIGKILL`` leaves no cell training on
    unseen (its checkpoints let the next session resume the cell)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period)
        os.kill(os.getpid(), signal.SIGTERM)

    watcher = threading.Thread(target=watch, name="exit-with-parent", daemon=True)
    watcher.start()
    return watcher


if __name__ == "__main__":
    _child(sys.argv[1:])
