"""Rewriting a damaged episode file (crashed writer, corrupted chunk) as a valid, indexed one."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import Writer

from gradcem_torchrl import __version__
from gradcem_torchrl.files import free_name
from gradcem_torchrl.logging.config import RecorderConfig, json_float, to_json
from gradcem_torchrl.logging.errors import EpisodeInUseError
from gradcem_torchrl.logging.layout import OBSERVATION, as_tuple
from gradcem_torchrl.logging.lock import is_being_written
from gradcem_torchrl.logging.reader import log_from_scan
from gradcem_torchrl.logging.scan import ScanResult, scan_file
from gradcem_torchrl.logging.writer import PART_SUFFIX

__all__ = ["RETIRED_SUFFIX", "RecoveryReport", "default_recovery_path", "recover_episode"]

RETIRED_SUFFIX = ".orig"
"""Appended to a recovered source's name: kept on disk, no longer listed as an episode."""


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover_episode` did."""

    source: Path
    path: Path
    """The rewritten file."""
    steps: int
    """Complete steps kept."""
    dropped_messages: int
    """Messages of incomplete steps, left out."""
    had_footer: bool
    """The source had its footer (so it was not a crashed file)."""
    damage: str
    """The source's damage ("" if none): damaged attachments, left out, and the first
    damaged record of the rest, after which everything is lost."""
    retired: Path | None = None
    """Where the source was moved (``<name>.orig``), or ``None`` if it was left in place."""


def default_recovery_path(source: str | Path) -> Path:
    """``X.mcap.part`` → ``X.mcap``; ``X.mcap`` → ``X.recovered.mcap``.

    Examples:
        >>> default_recovery_path("run/episode_000001.mcap.part").name
        'episode_000001.mcap'
        >>> default_recovery_path("run/episode_000001.mcap").name
        'episode_000001.recovered.mcap'
    """
    source = Path(source)
    if source.name.endswith(".mcap" + PART_SUFFIX):
        return source.with_name(source.name[: -len(PART_SUFFIX)])
    stem = source.name[: -len(".mcap")] if source.name.endswith(".mcap") else source.name
    return source.with_name(stem + ".recovered.mcap")


def recover_episode(
    source: str | Path,
    out: str | Path | None = None,
    *,
    overwrite: bool = False,
    retire_source: bool = True,
) -> RecoveryReport:
    """Keeps every complete step up to the first damage and writes them as a valid file.

    The messages are copied byte for byte; start metadata and attachments are kept; the
    ``episode_end`` metadata is rewritten with the kept length and return, ``clean_close``
    false and ``recovered`` true. The output is written to a temporary file and renamed when
    done. The source is then renamed to ``<name>.orig`` (``.orig-2``... when an earlier
    recovery's is there: nothing is deleted or replaced), so that a
    folder lists the episode once and a second recovery of the folder finds nothing to do.

    Args:
        source (str or Path): a crashed (no footer), aborted or corrupted episode file.
        out (str or Path, optional): the output; default :func:`default_recovery_path`.
        overwrite (bool): replace an existing output file.
        retire_source (bool): rename the source to ``<name>.orig`` once the recovered file
            is in place; ``False`` leaves it as it is.

    Raises:
        EpisodeInUseError: an :class:`~gradcem_torchrl.logging.EpisodeWriter` (of this or
            another process; see :mod:`~gradcem_torchrl.logging.lock` for the file systems
            where it cannot be seen) still has ``source`` open: a live run's episode.
        FileExistsError: ``out`` exists and ``overwrite`` is false.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from gradcem_torchrl.logging import EpisodeWriter, RunInfo, read_episode
        >>> obs = torch.randn(5, 2)
        >>> steps = TensorDict({"obs": obs[:-1], "action": torch.randn(4, 1),
        ...     "next": {"obs": obs[1:], "reward": torch.randn(4, 1)}}, [4])
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     writer = EpisodeWriter(f"{tmp}/e.mcap", run=RunInfo("demo"))
        ...     writer.write(steps)
        ...     part = writer.abort("interrupted")
        ...     report = recover_episode(part)
        ...     report.path.name, report.steps, read_episode(report.path).batch_size
        ('e.mcap', 4, torch.Size([4]))
        >>> report.retired.name
        'e.mcap.part.orig'
    """
    source = Path(source)
    out = default_recovery_path(source) if out is None else Path(out)
    if out.resolve() == source.resolve():
        raise ValueError(f"{source}: the recovered file must not replace its source")
    if source.exists() and is_being_written(source):
        raise EpisodeInUseError(
            source,
            "is being written (its writer, maybe a live run, holds it open): recover it "
            "once that run has stopped",
        )
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass overwrite=True to replace it)")
    # A damaged attachment (the run's config) is left out, not the steps after it.
    scan = scan_file(source, on_corrupt="stop", skip_damaged_attachments=True)
    log, dropped = log_from_scan(scan)
    end = _recovered_end(log, scan, dropped, source)
    # Not ``out + ".part"``: for ``X.mcap.part`` that is the source itself.
    temporary = out.with_name(f".{out.name}.{os.getpid()}.recovering")
    try:
        with open(temporary, "wb") as stream:
            _rewrite(scan, stream, log.steps, end)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, out)
    finally:
        temporary.unlink(missing_ok=True)
    retired = None
    if retire_source:
        retired = free_name(source, RETIRED_SUFFIX)  # an earlier recovery's is kept
        os.replace(source, retired)
    return RecoveryReport(source, out, log.steps, dropped, scan.complete, end["damage"], retired)


def _recovered_end(log, scan: ScanResult, dropped: int, source: Path) -> dict:
    """The ``episode_end`` metadata of the recovered file: kept length and return, provenance."""
    reward = as_tuple(RecorderConfig().reward_key)
    rewards = log.data.get(reward) if reward in log.data.keys(include_nested=True) else None
    return {
        **(log.end or {}),
        "length": log.steps,
        "return": json_float(float(rewards.double().sum())) if rewards is not None else None,
        "clean_close": bool((log.end or {}).get("clean_close")) and scan.complete and not dropped,
        "recovered": True,
        "recovered_from": source.name,
        "dropped_messages": dropped,
        "damage": "; ".join(
            [f"{error} (attachment left out)" for error in scan.dropped_attachments]
            + ([str(scan.damage)] if scan.damage else [])
        ),
    }


def _rewrite(scan: ScanResult, stream, steps: int, end: dict) -> None:
    writer = Writer(stream, enable_data_crcs=True)
    writer.start(library=f"gradcem_torchrl/{__version__} (recovered)")
    for record in scan.metadata:
        if record.name != "episode_end":
            writer.add_metadata(record.name, record.metadata)
    for attachment in scan.attachments:
        writer.add_attachment(
            attachment.create_time,
            attachment.log_time,
            attachment.name,
            attachment.media_type,
            attachment.data,
        )
    schema_ids = {
        old: writer.register_schema(s.name, s.encoding, s.data)
        for old, s in sorted(scan.schemas.items())
    }
    queue = []
    for old, channel in sorted(scan.channels.items()):
        new = writer.register_channel(
            channel.topic,
            channel.message_encoding,
            schema_ids.get(channel.schema_id, 0),
            channel.metadata,
        )
        role = channel.metadata.get("role")
        limit = steps + 1 if role == OBSERVATION else steps if role else None
        messages = scan.messages.get(old, [])
        kept = messages if limit is None else messages[:limit]
        queue.extend(
            (log_time, new, sequence, publish, data) for sequence, log_time, publish, data in kept
        )
    for log_time, channel_id, sequence, publish, data in sorted(queue, key=lambda m: m[:3]):
        writer.add_message(channel_id, log_time, data, publish, sequence)
    writer.add_metadata("episode_end", {k: to_json(v) for k, v in end.items()})
    writer.finish()
