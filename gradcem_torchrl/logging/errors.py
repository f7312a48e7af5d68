"""Exceptions and warnings of the episode logs; every message names the file."""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "CorruptLogError",
    "EpisodeFormatError",
    "EpisodeLogError",
    "LeftOutEntriesWarning",
    "NotAnMcapFileError",
    "TruncatedEpisodeWarning",
    "TruncatedLogError",
]


class EpisodeLogError(Exception):
    """Base class of the errors raised on episode logs.

    Args:
        path (str or Path): the file concerned.
        message (str): what went wrong.

    Examples:
        >>> str(EpisodeLogError("runs/a/episode_000000.mcap", "boom"))
        'runs/a/episode_000000.mcap: boom'
    """

    def __init__(self, path: str | Path, message: str) -> None:
        self.path = Path(path)
        super().__init__(f"{path}: {message}")


class NotAnMcapFileError(EpisodeLogError, ValueError):
    """The file is empty, too short, or does not start with the MCAP magic bytes."""


class CorruptLogError(EpisodeLogError):
    """A record failed its CRC check, did not decompress, or broke the record framing.

    Args:
        path (str or Path): the file concerned.
        message (str): what went wrong.
        offset (int): the byte offset of the damaged record.
        chunk (int, optional): the index of the damaged chunk in the file, if it is a chunk.

    Examples:
        >>> err = CorruptLogError("e.mcap", "CRC mismatch", offset=1234, chunk=2)
        >>> err.offset, err.chunk
        (1234, 2)
    """

    def __init__(
        self, path: str | Path, message: str, *, offset: int, chunk: int | None = None
    ) -> None:
        self.offset = offset
        self.chunk = chunk
        where = (
            f"chunk {chunk} at byte offset {offset}" if chunk is not None else f"offset {offset}"
        )
        super().__init__(path, f"{where}: {message}")


class TruncatedLogError(EpisodeLogError):
    """The file has no footer (its writer crashed) and the reader was asked to be strict."""


class EpisodeInUseError(EpisodeLogError):
    """The file is still being written (its writer holds it open): recovering it now would
    take it from under a live run."""


class EpisodeFormatError(EpisodeLogError):
    """The file is valid MCAP but not an episode log of this package (or an inconsistent one)."""


class TruncatedEpisodeWarning(UserWarning):
    """Warned when a file without footer is read: only its complete chunks are recovered."""


class LeftOutEntriesWarning(UserWarning):
    """Warned when converting episodes into a replay buffer leaves out the entries that only
    some of them hold (e.g. the planner diagnostics, which the random seed episodes lack)."""


class SkippedEpisodesWarning(UserWarning):
    """Warned when a conversion skips episode files it cannot read (``skip_damaged``)."""
