"""What the episode-log writers share without the MCAP library: where an episode file goes,
and the ``with`` protocol that closes a log cleanly or aborts it (recording is optional, so
a run with ``record.enabled=False`` never imports ``mcap``)."""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import Self

__all__ = ["EPISODE_SUFFIX", "CloseOrAbort", "episode_path"]

EPISODE_SUFFIX = r"(\.recovered)?\.mcap(\.part)?$"
"""The end of an episode file's name after its index, as a regular expression: as written
(``.mcap``), aborted or still open (``.mcap.part``), or rewritten by ``replay recover``
(``.recovered.mcap``); not the names of files set aside (``.orig``, ``.after-checkpoint``)."""


def episode_path(folder: str | Path, run_id: str, index: int, prefix: str = "episode") -> Path:
    """Where episode ``index`` of a run goes: names sort by run, then episode.

    Examples:
        >>> episode_path("runs", "seed0", 7).as_posix()
        'runs/seed0/episode_000007.mcap'
    """
    return Path(folder) / run_id / f"{prefix}_{index:06d}.mcap"


class CloseOrAbort:
    """The ``with`` protocol of the log writers: :meth:`close` on a clean exit, and
    :meth:`abort` (the file stays a ``.part``) when an exception leaves the block."""

    def close(self) -> object:
        raise NotImplementedError

    def abort(self, reason: str) -> object:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        if exc is None:
            self.close()
        else:
            self.abort(f"{type(exc).__name__}: {exc}")
