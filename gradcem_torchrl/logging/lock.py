"""An advisory lock on an episode file while its writer has it open.

:class:`~gradcem_torchrl.logging.EpisodeWriter` holds an exclusive ``flock`` on its
``.part`` file from open to close; :func:`is_being_written` asks for a shared one without
waiting, so that :func:`~gradcem_torchrl.logging.recover_episode` can refuse a file a live
run is still writing. The OS drops the lock when the writer's process dies (unless a
child it forked still holds the file open), so a crashed run's file is free at once. Where
``fcntl`` does not exist (Windows), or the file system has no ``flock``, nothing is locked
and every file reads as free; on NFS, where ``flock`` is emulated with POSIX locks, a file
this process writes reads as free to this process.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import BinaryIO

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None

__all__ = ["hold_write_lock", "is_being_written"]


def hold_write_lock(stream: BinaryIO) -> None:
    """Takes the exclusive lock on ``stream``'s file; closing ``stream`` releases it.

    It waits for a :func:`is_being_written` probe holding the shared lock (microseconds).
    A file system without ``flock`` (some NFS, FUSE or CIFS mounts) leaves the file
    unlocked: the lock is advisory, the episode is written all the same.
    """
    if fcntl is None:
        return
    with contextlib.suppress(OSError):  # ENOLCK, EOPNOTSUPP: recording comes first
        fcntl.flock(stream.fileno(), fcntl.LOCK_EX)


def is_being_written(path: str | Path) -> bool:
    """Whether a writer (of any process) holds ``path`` open.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = Path(tmp) / "episode_000000.mcap.part"
        ...     with open(path, "xb") as stream:
        ...         hold_write_lock(stream)
        ...         during = is_being_written(path)
        ...     during, is_being_written(path)
        (True, False)
    """
    if fcntl is None:
        return False
    with open(path, "rb") as stream:
        try:
            fcntl.flock(stream.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        except OSError:  # no flock on this file system: nothing can be known
            return False
        fcntl.flock(stream.fileno(), fcntl.LOCK_UN)
        return False
