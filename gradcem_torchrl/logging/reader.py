"""Episode logs back into TensorDicts of shape ``[T]`` in TorchRL layout, bit-exact."""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from google.protobuf.message import DecodeError
from mcap.records import Channel, Schema
from tensordict import TensorDict

from gradcem_torchrl.logging.config import RecorderConfig, from_json, to_json
from gradcem_torchrl.logging.dtypes import DTYPES
from gradcem_torchrl.logging.errors import (
    CorruptLogError,
    EpisodeFormatError,
    TruncatedEpisodeWarning,
    TruncatedLogError,
)
from gradcem_torchrl.logging.layout import OBSERVATION, STEP, as_tuple
from gradcem_torchrl.logging.scan import Message, ScanResult, scan_file
from gradcem_torchrl.logging.schemas import (
    IMAGE_CHANNELS,
    RAW_IMAGE,
    TENSOR,
    TENSOR_MAP,
)
from gradcem_torchrl.logging.schemas import RawImage as RawImageMessage
from gradcem_torchrl.logging.schemas import Tensor as TensorMessage
from gradcem_torchrl.logging.schemas import TensorMap as TensorMapMessage
from gradcem_torchrl.logging.writer import FORMAT

_SCHEMAS = (RAW_IMAGE, TENSOR, TENSOR_MAP)
_NAMES = {dtype: name for name, dtype in DTYPES.items()}

Key = tuple[str, ...]
Entry = tuple[tuple[int, ...], str]
"""An entry's shape (without the step dimension) and dtype name."""

__all__ = [
    "EpisodeLog",
    "TopicInfo",
    "channel_entries",
    "data_entries",
    "log_from_scan",
    "read_episode",
    "read_episode_log",
]


@dataclass(frozen=True)
class TopicInfo:
    """One topic of an episode file."""

    schema: str
    messages: int
    role: str
    keys: list[tuple[str, ...]]


@dataclass
class EpisodeLog:
    """An episode file, decoded."""

    path: Path
    data: TensorDict
    """``[T]``: observations at the root and under ``"next"``, action, reward, done flags, and
    the planner diagnostics."""
    start: dict[str, Any]
    """The ``episode_start`` metadata (values JSON-decoded)."""
    end: dict[str, Any] | None
    """The ``episode_end`` metadata; ``None`` when the writer crashed."""
    attachments: dict[str, bytes] = field(default_factory=dict)
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    complete: bool = True
    """The file has its footer (closed or aborted, not crashed)."""

    @property
    def steps(self) -> int:
        return self.data.batch_size[0]


@dataclass(frozen=True)
class _Entries:
    """What a channel's metadata says it holds."""

    role: str
    schema: str
    keys: list[tuple[str, ...]]
    names: list[str]
    shapes: list[tuple[int, ...]]
    dtypes: list[str]
    channels_first: bool = False


_CUT_SHORT = (
    "cut short before its first record (a truncated copy, or a writer killed as it began), or "
)
"""What a file of no episode topics and no footer may also be: one of ours, cut short."""


def _stream_info(scan: ScanResult) -> list[tuple[int, _Entries]]:
    streams = _channel_entries(scan.path, scan.channels, scan.schemas)
    start = scan.metadata_record("episode_start") or {}
    if not streams and start.get("format") != to_json(FORMAT):
        cut = "" if scan.complete else _CUT_SHORT
        raise EpisodeFormatError(
            scan.path, f"no episode topics: {cut}not an episode log of this package"
        )
    return streams  # empty for an episode that ended (or crashed) before its first step


def _channel_entries(
    path: Path, channels: Mapping[int, Channel], schemas: Mapping[int, Schema]
) -> list[tuple[int, _Entries]]:
    """What each channel this package wrote holds, by channel id (from the metadata)."""
    streams = []
    for channel_id, channel in sorted(channels.items()):
        meta = channel.metadata
        if meta.get("role") not in (OBSERVATION, STEP) or "keys" not in meta:
            continue  # a channel this package did not write: ignored
        schema = schemas.get(channel.schema_id)
        if schema is None or schema.name not in _SCHEMAS or schema.encoding != "protobuf":
            raise EpisodeFormatError(path, f"topic {channel.topic} has no known schema")
        try:
            entries = _Entries(
                meta["role"],
                schema.name,
                [tuple(k) for k in json.loads(meta["keys"])],
                json.loads(meta["names"]),
                [tuple(s) for s in json.loads(meta["shapes"])],
                json.loads(meta["dtypes"]),
                json.loads(meta.get("channels_first", "false")),
            )
        except (KeyError, TypeError, json.JSONDecodeError) as err:
            raise EpisodeFormatError(path, f"bad metadata of {channel.topic}: {err}") from err
        if any(d not in DTYPES for d in entries.dtypes):
            raise EpisodeFormatError(path, f"unknown dtype in {entries.dtypes}")
        sizes = {len(entries.keys), len(entries.names), len(entries.shapes), len(entries.dtypes)}
        if len(sizes) != 1:
            raise EpisodeFormatError(
                path,
                f"bad metadata of {channel.topic}: keys, names, shapes, dtypes differ in length",
            )
        streams.append((channel_id, entries))
    return streams


def channel_entries(
    path: str | Path, channels: Mapping[int, Channel], schemas: Mapping[int, Schema]
) -> dict[Key, Entry]:
    """The entries (shape, dtype name) of the ``[T]`` TensorDict the reader makes of a file
    with these channels, without reading a message: e.g. from its summary section.

    Raises:
        EpisodeFormatError: a channel of this package with bad metadata.
    """
    entries: dict[Key, Entry] = {}
    for _, stream in _channel_entries(Path(path), channels, schemas):
        for key, shape, dtype in zip(stream.keys, stream.shapes, stream.dtypes, strict=True):
            entries[key] = (tuple(shape), dtype)
            if stream.role == OBSERVATION:
                entries[("next", *key)] = (tuple(shape), dtype)
    flags = _done_flags(entries)
    if flags:
        entries[as_tuple(RecorderConfig().done_key)] = entries[flags[0]]
    return entries


def data_entries(data: TensorDict) -> dict[Key, Entry]:
    """The entries (shape without the step dimension, dtype name) of an episode's data.

    Examples:
        >>> data_entries(TensorDict({"a": torch.zeros(4, 2, dtype=torch.bfloat16)}, [4]))
        {('a',): ((2,), 'bfloat16')}
    """
    out = {}
    for key in data.keys(include_nested=True, leaves_only=True):
        value = data.get(key)
        out[as_tuple(key)] = (tuple(value.shape[1:]), _NAMES.get(value.dtype, str(value.dtype)))
    return out


def _contiguous(messages: list[Message]) -> int:
    for expected, message in enumerate(messages):
        if message[0] != expected:
            return expected
    return len(messages)


def _payloads(data: bytes, entries: _Entries) -> list[tuple[str, tuple, str, bytes]] | None:
    """``(name, shape, dtype, bytes)`` per entry of one message, or ``None`` if malformed
    (a payload that does not parse: unchecked CRCs let damaged bytes reach here)."""
    try:
        if entries.schema == RAW_IMAGE:
            image = RawImageMessage.FromString(data)
            shape = (image.height, image.width, IMAGE_CHANNELS.get(image.encoding, 0))
            if image.step != image.width * shape[2]:
                return None
            return [("", shape, "uint8", image.data)]
        if entries.schema == TENSOR:
            tensors = [TensorMessage.FromString(data)]
        else:
            tensors = TensorMapMessage.FromString(data).tensors
    except DecodeError:
        return None
    return [(t.name, tuple(t.shape), t.dtype, t.data) for t in tensors]


def _decode(messages: list[Message], entries: _Entries, path: Path) -> list[torch.Tensor]:
    """One ``[n, *shape]`` tensor per entry, bit-exact."""
    shapes = entries.shapes
    if entries.channels_first:  # the messages hold [H, W, C]
        shapes = [(s[1], s[2], s[0]) for s in shapes]
    expected = list(zip(entries.names, shapes, entries.dtypes, strict=True))
    # Each payload's bytes are checked on their own: a short and a long one could add up to
    # the right total and shift every later step.
    sizes = [math.prod(shape) * DTYPES[dtype].itemsize for _, shape, dtype in expected]
    parts: list[list[bytes]] = [[] for _ in expected]
    for sequence, _, _, data in messages:
        payloads = _payloads(data, entries)
        if payloads is None or [p[:3] for p in payloads] != expected:
            raise EpisodeFormatError(
                path, f"message {sequence} of {entries.keys} does not match its channel"
            )
        for part, payload, size in zip(parts, payloads, sizes, strict=True):
            if len(payload[3]) != size:
                raise EpisodeFormatError(
                    path,
                    f"message {sequence} of {entries.keys} holds {len(payload[3])} bytes of "
                    f"{payload[0] or 'data'}, its shape and dtype make {size}",
                )
            part.append(payload[3])
    out = []
    for part, shape, dtype in zip(parts, shapes, entries.dtypes, strict=True):
        buffer = bytearray().join(part)  # one copy, writable
        if buffer:
            value = torch.frombuffer(buffer, dtype=DTYPES[dtype]).reshape(len(messages), *shape)
        else:
            value = torch.zeros((len(messages), *shape), dtype=DTYPES[dtype])
        if entries.channels_first:
            value = value.permute(0, 3, 1, 2).contiguous()
        out.append(value)
    return out


def _metadata(scan: ScanResult, name: str) -> dict[str, Any] | None:
    record = scan.metadata_record(name)
    return None if record is None else from_json(record)


def read_episode_log(
    path: str | Path, *, validate_crcs: bool = True, strict: bool = False
) -> EpisodeLog:
    """Reads one episode file, with its metadata and attachments.

    A file without footer (its writer crashed) yields its complete steps with a
    :class:`TruncatedEpisodeWarning` saying how many were recovered.

    Args:
        path (str or Path): an episode ``.mcap`` (or ``.mcap.part``) file.
        validate_crcs (bool): check the CRCs (a damaged chunk raises; never decoded silently).
        strict (bool): raise :class:`TruncatedLogError` instead of warning on a missing footer.

    Raises:
        NotAnMcapFileError: empty or not MCAP.
        CorruptLogError: a chunk or record failed its CRC or did not parse.
        EpisodeFormatError: MCAP, but not an episode log of this package.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from gradcem_torchrl.logging import EpisodeWriter, RunInfo
        >>> obs = torch.randn(6, 2)  # TorchRL layout: next obs at t = root obs at t + 1
        >>> steps = TensorDict({"obs": obs[:-1], "action": torch.randn(5, 1),
        ...     "next": {"obs": obs[1:], "reward": torch.ones(5, 1)}}, [5])
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     with EpisodeWriter(f"{tmp}/e.mcap", run=RunInfo("demo", seed=1)) as writer:
        ...         writer.write(steps)
        ...     log = read_episode_log(f"{tmp}/e.mcap")
        >>> log.steps, log.start["seed"], log.end["return"], sorted(log.topics)
        (5, 1, 5.0, ['/action', '/observation/obs', '/reward'])
        >>> bool((log.data["next", "obs"] == steps["next", "obs"]).all())
        True
    """
    path = Path(path)
    scan = scan_file(path, validate_crcs=validate_crcs)
    if not scan.complete and strict:
        raise TruncatedLogError(path, "no footer: the writer crashed or is still writing")
    log, dropped = log_from_scan(scan)
    # A file cut short after its end record (written before the last chunk, by earlier
    # versions) lost steps: truncated, as any file without a footer, not damaged.
    expected = (log.end or {}).get("length") if scan.complete else None
    if expected is not None and expected != log.steps:
        raise CorruptLogError(
            path,
            f"its episode_end record says {expected} steps, but {log.steps} were decoded",
            offset=0,
        )
    _warn_partial(scan, log.steps, dropped)
    return log


def log_from_scan(scan: ScanResult) -> tuple[EpisodeLog, int]:
    """Decodes the complete steps of a scanned file.

    Returns:
        the episode and the number of messages left out (those of incomplete steps).
    """
    streams = _stream_info(scan)
    counts = {cid: _contiguous(scan.messages.get(cid, [])) for cid, _ in streams}
    step_counts = [counts[c] for c, e in streams if e.role == STEP]
    obs_counts = [counts[c] - 1 for c, e in streams if e.role == OBSERVATION]
    steps = max(0, min(step_counts + obs_counts, default=0))
    data = TensorDict({}, batch_size=[steps])
    topics, used = {}, 0
    for channel_id, entries in streams:
        messages = scan.messages.get(channel_id, [])
        n = steps + 1 if entries.role == OBSERVATION else steps
        used += n
        for key, values in zip(
            entries.keys, _decode(messages[:n], entries, scan.path), strict=True
        ):
            if entries.role == OBSERVATION:
                data.set(key, values[:steps])
                data.set(("next", *key), values[1:].clone())
            else:
                data.set(key, values)
        topic = scan.channels[channel_id].topic
        topics[topic] = TopicInfo(entries.schema, len(messages), entries.role, entries.keys)
    _add_done(data)
    log = EpisodeLog(
        path=scan.path,
        data=data,
        start=_metadata(scan, "episode_start") or {},
        end=_metadata(scan, "episode_end"),
        attachments={a.name: a.data for a in scan.attachments},
        topics=topics,
        complete=scan.complete,
    )
    ours = sum(len(scan.messages.get(cid, [])) for cid, _ in streams)
    return log, ours - used


def _done_flags(keys: Collection[Key]) -> list[Key]:
    """The flags whose "or" the reader gives as ``done`` when it was not logged (none when
    it was)."""
    config = RecorderConfig()
    if as_tuple(config.done_key) in keys:
        return []
    flags = [as_tuple(k) for k in (config.terminated_key, config.truncated_key)]
    return [k for k in flags if k in keys]


def _add_done(data: TensorDict) -> None:
    keys = {as_tuple(k) for k in data.keys(include_nested=True, leaves_only=True)}
    present = [data.get(k) for k in _done_flags(keys)]
    if present:
        value = present[0].clone()
        for other in present[1:]:
            value |= other
        data.set(RecorderConfig().done_key, value)


def _warn_partial(scan: ScanResult, steps: int, dropped: int) -> None:
    if not scan.complete:
        warnings.warn(
            f"{scan.path}: no MCAP footer (the writer crashed or is still writing): recovered "
            f"{steps} complete steps from {scan.chunks} complete chunks; ignored {dropped} "
            f"messages of incomplete steps and {scan.ignored_bytes} bytes of an incomplete "
            f"record at offset {scan.stopped_at}. `python -m pipelines.replay recover` "
            "rewrites it as a valid file.",
            TruncatedEpisodeWarning,
            stacklevel=3,
        )
    elif dropped:
        warnings.warn(
            f"{scan.path}: {steps} complete steps; ignored {dropped} messages of an incomplete "
            "last step (the episode was aborted mid-step)",
            TruncatedEpisodeWarning,
            stacklevel=3,
        )


def read_episode(path: str | Path, **kwargs: Any) -> TensorDict:
    """The ``[T]`` TensorDict of one episode file; see :func:`read_episode_log`.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from gradcem_torchrl.logging import EpisodeWriter, RunInfo
        >>> obs = torch.randn(5, 3)  # TorchRL layout: next obs at t = root obs at t + 1
        >>> steps = TensorDict({"obs": obs[:-1], "action": torch.randn(4, 1),
        ...     "next": {"obs": obs[1:], "reward": torch.randn(4, 1)}}, [4])
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     with EpisodeWriter(f"{tmp}/e.mcap", run=RunInfo("demo")) as writer:
        ...         writer.write(steps)
        ...     data = read_episode(f"{tmp}/e.mcap")
        >>> all(torch.equal(data[k], steps[k]) for k in steps.keys(True, True))
        True
    """
    return read_episode_log(path, **kwargs).data
