"""A summary of episode files: episodes, steps, returns, topics, and their state."""

from __future__ import annotations

import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from tqdm import tqdm

from gradcem_torchrl.logging.config import from_json
from gradcem_torchrl.logging.errors import CorruptLogError, EpisodeLogError, TruncatedEpisodeWarning
from gradcem_torchrl.logging.folder import list_episode_files
from gradcem_torchrl.logging.reader import channel_entries, data_entries, read_episode_log
from gradcem_torchrl.logging.writer import PART_SUFFIX

__all__ = ["EpisodeSummary", "format_summary", "summarize"]


@dataclass
class EpisodeSummary:
    """One file's summary."""

    path: Path
    status: str
    """``ok``; ``aborted`` (footer, but not a clean close); ``recovered`` (rewritten by
    ``recover_episode``); ``truncated`` (no footer: only complete chunks count); ``damaged``
    (CRC or parse error); ``invalid`` (not an episode)."""
    steps: int = 0
    episode_return: float | None = None
    run_id: str = ""
    episode: int | None = None
    env: str = ""
    """The ``episode_start`` metadata's env backend and task (empty where not recorded)."""
    task: str = ""
    topics: dict[str, tuple[str, int]] = field(default_factory=dict)
    """Topic → (schema name, message count)."""
    error: str = ""
    entries: dict[tuple[str, ...], tuple[tuple[int, ...], str]] = field(default_factory=dict)
    """Entry → (shape without the step dimension, dtype name) of the episode's TensorDict
    (from the channels' metadata); empty for a damaged or invalid file."""


def _fast(path: Path) -> EpisodeSummary | None:
    """From the summary section and metadata only (the official seeking reader)."""
    try:
        with open(path, "rb") as stream:
            reader = SeekingReader(stream)
            summary = reader.get_summary()
            metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    except (McapError, OSError, ValueError, struct.error, EOFError):
        return None  # no readable summary section: the full, validating read decides
    if summary is None or summary.statistics is None or "episode_end" not in metadata:
        return None
    try:
        entries = channel_entries(path, summary.channels, summary.schemas)
    except EpisodeLogError:
        return None  # bad channel metadata: the full read names it
    start = from_json(metadata.get("episode_start", {}))
    end = from_json(metadata["episode_end"])
    length, total = end.get("length"), _episode_return(end.get("return"))
    if not _is_count(length) or total is _UNREADABLE:
        return None  # an end record with unreadable values: the full read names the damage
    counts = summary.statistics.channel_message_counts
    topics = {
        channel.topic: (summary.schemas[channel.schema_id].name, counts.get(channel_id, 0))
        for channel_id, channel in summary.channels.items()
        if channel.schema_id in summary.schemas
    }
    return EpisodeSummary(
        path,
        _status(end, path),
        steps=length,
        episode_return=total,
        run_id=str(start.get("run_id", "")),
        episode=start.get("episode"),
        env=str(start.get("env") or ""),
        task=str(start.get("task") or ""),
        topics=topics,
        entries=entries,
    )


def _is_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


_UNREADABLE = object()
_NON_FINITE = ("nan", "inf", "-inf")  # how the writer stores them in strict JSON (json_float)


def _episode_return(value: object) -> float | object | None:
    """The end record's return as a float (``None`` when not recorded), or ``_UNREADABLE``."""
    if value is None:
        return None
    if isinstance(value, str) and value in _NON_FINITE:
        return float(value)
    if isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    return _UNREADABLE


def _status(end: dict, path: Path) -> str:
    if end.get("recovered"):
        return "recovered"
    clean = end.get("clean_close") and not path.name.endswith(PART_SUFFIX)
    return "ok" if clean else "aborted"


def _scanned(path: Path) -> EpisodeSummary:
    """From a full, validating read (files without footer, or ``check=True``)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TruncatedEpisodeWarning)
        try:
            log = read_episode_log(path)
        except EpisodeLogError as err:
            status = "damaged" if isinstance(err, CorruptLogError) else "invalid"
            return EpisodeSummary(path, status, error=str(err))
    rewards = log.data.get(("next", "reward"), None)
    return EpisodeSummary(
        path,
        _status(log.end or {}, path) if log.complete else "truncated",
        steps=log.steps,
        episode_return=float(rewards.double().sum()) if rewards is not None else None,
        run_id=str(log.start.get("run_id", "")),
        episode=log.start.get("episode"),
        env=str(log.start.get("env") or ""),
        task=str(log.start.get("task") or ""),
        topics={t: (i.schema, i.messages) for t, i in log.topics.items()},
        error=" ".join(str(w.message) for w in caught),
        entries=data_entries(log.data),
    )


def summarize(
    path: str | Path, *, check: bool = False, include_partial: bool = True, progress: bool = False
) -> list[EpisodeSummary]:
    """Summaries of the episode files of a file or folder, damaged ones included.

    Clean files are summarised from their footer and metadata (fast); files without footer,
    or all files with ``check=True``, are read fully with CRC validation.

    Args:
        path (str or Path): a file or folder.
        check (bool): read and validate every file.
        include_partial (bool): include ``.mcap.part`` files.
        progress (bool): show a progress bar.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from gradcem_torchrl.logging import EpisodeWriter, RunInfo
        >>> obs = torch.randn(5, 2)
        >>> steps = TensorDict({"obs": obs[:-1], "action": torch.randn(4, 1),
        ...     "next": {"obs": obs[1:], "reward": torch.ones(4, 1)}}, [4])
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     with EpisodeWriter(f"{tmp}/run/episode_000000.mcap", run=RunInfo("run")) as w:
        ...         w.write(steps)
        ...     [(s.status, s.steps, s.episode_return) for s in summarize(tmp)]
        [('ok', 4, 4.0)]
    """
    files = list_episode_files(path, include_partial=include_partial)
    out = []
    for file in tqdm(files, desc="summary", unit="file", disable=not progress):
        summary = None if check else _fast(file)
        out.append(summary if summary is not None else _scanned(file))
    return out


def format_summary(summaries: list[EpisodeSummary]) -> str:
    """A text table of the summaries, the topics of all files and the totals.

    Each topic is listed once with its schema, its messages summed over the files and, where
    some files lack it, the number of files that hold it.

    Examples:
        >>> print(format_summary([EpisodeSummary(Path("run/episode_000000.mcap"), "ok", 3, 1.5)]))
        file                                     status     steps     return
        run/episode_000000.mcap                  ok             3      1.500
        1 episodes, 3 steps, mean return 1.500
    """
    lines = [f"{'file':<40} {'status':<9} {'steps':>6} {'return':>10}"]
    for s in summaries:
        ret = "" if s.episode_return is None else f"{s.episode_return:.3f}"
        lines.append(f"{_short(s.path):<40} {s.status:<9} {s.steps:>6} {ret:>10}")
        if s.error:
            lines.append(f"    {s.error}")
    lines.extend(_topic_lines(summaries))
    returns = [s.episode_return for s in summaries if s.episode_return is not None]
    mean = f"{sum(returns) / len(returns):.3f}" if returns else "n/a"
    steps = sum(s.steps for s in summaries)
    lines.append(f"{len(summaries)} episodes, {steps} steps, mean return {mean}")
    return "\n".join(lines)


def _topic_lines(summaries: list[EpisodeSummary]) -> list[str]:
    """``topics:`` and a line per topic of any file: schemas, messages in all files, and
    ``(in k of n files)`` for a topic some files lack."""
    schemas: dict[str, set[str]] = {}
    messages: dict[str, int] = {}
    files: dict[str, int] = {}
    for summary in summaries:
        for topic, (schema, count) in summary.topics.items():
            schemas.setdefault(topic, set()).add(schema)
            messages[topic] = messages.get(topic, 0) + count
            files[topic] = files.get(topic, 0) + 1
    if not schemas:
        return []
    lines = ["topics:"]
    for topic in sorted(schemas):
        line = (
            f"  {topic:<36} {', '.join(sorted(schemas[topic])):<32} {messages[topic]:>6} messages"
        )
        if files[topic] < len(summaries):
            line += f" (in {files[topic]} of {len(summaries)} files)"
        lines.append(line)
    return lines


def _short(path: Path) -> str:
    return "/".join(path.parts[-2:])
