"""A linear, validating pass over an MCAP file that survives a missing footer.

The official readers either need the summary section (the seeking reader) or lose the
position of a damaged record; this pass reads the data section record by record, knows the
byte offset of each, checks every chunk's CRC (and the data-section CRC) and stops cleanly
at the first incomplete record of a file whose writer crashed.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Literal

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Metadata, Schema

from gradcem_torchrl.logging.errors import CorruptLogError, NotAnMcapFileError

__all__ = ["MAGIC", "Message", "ScanResult", "scan_file"]

MAGIC = b"\x89MCAP0\r\n"
_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")
_CHUNK = struct.Struct("<QQQI")
_FOOTER_RECORD = 9 + 20
_PARSE_ERRORS = (McapError, struct.error, UnicodeDecodeError, ValueError)

Message = tuple[int, int, int, bytes]  # sequence, log_time, publish_time, data


@dataclass
class ScanResult:
    """Everything read from the data section of one file."""

    path: Path
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: dict[int, list[Message]] = field(default_factory=dict)
    """Per channel id, in file order."""
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    complete: bool = False
    """The data section ended with its DataEnd record and the file with its footer."""
    chunks: int = 0
    """Complete, valid chunks read."""
    stopped_at: int | None = None
    """Offset of the first incomplete (or, tolerantly scanned, damaged) record."""
    ignored_bytes: int = 0
    """Bytes from ``stopped_at`` to the end of the file."""
    damage: CorruptLogError | None = None
    """The first damaged record, when scanned with ``on_corrupt="stop"``."""
    dropped_attachments: list[CorruptLogError] = field(default_factory=list)
    """Damaged attachments passed over (``skip_damaged_attachments``)."""

    def metadata_record(self, name: str) -> dict[str, str] | None:
        """The last metadata record called ``name``, or ``None``."""
        found = [m.metadata for m in self.metadata if m.name == name]
        return found[-1] if found else None


def _has_footer(data: bytes) -> bool:
    start = len(data) - len(MAGIC) - _FOOTER_RECORD
    if start < len(MAGIC) or data[-len(MAGIC) :] != MAGIC:
        return False
    opcode, length = _RECORD.unpack_from(data, start)
    return opcode == Opcode.FOOTER and length == 20


def scan_file(
    path: str | Path,
    *,
    validate_crcs: bool = True,
    on_corrupt: Literal["raise", "stop"] = "raise",
    skip_damaged_attachments: bool = False,
) -> ScanResult:
    """Reads every record of the data section.

    Args:
        path (str or Path): an MCAP file.
        validate_crcs (bool): check chunk, attachment and data-section CRCs.
        on_corrupt (str): ``"raise"`` a :class:`CorruptLogError` at the first damaged record,
            or ``"stop"`` there and keep what came before (in ``result.damage``).
        skip_damaged_attachments (bool): pass over an attachment whose CRC or fields are
            damaged (in ``result.dropped_attachments``) and read on: an attachment is one
            record of known length, and the steps come after it.

    Raises:
        NotAnMcapFileError: empty, too short, or not starting with the MCAP magic.
        CorruptLogError: a damaged record (with ``on_corrupt="raise"``).

    Examples:
        >>> import tempfile
        >>> with tempfile.NamedTemporaryFile(suffix=".mcap") as f:
        ...     scan_file(f.name)
        Traceback (most recent call last):
        ...
        gradcem_torchrl.logging.errors.NotAnMcapFileError: ...: the file is empty
    """
    path = Path(path)
    data = path.read_bytes()
    if not data:
        raise NotAnMcapFileError(path, "the file is empty")
    if data[: len(MAGIC)] != MAGIC:
        raise NotAnMcapFileError(path, "not an MCAP file (it does not start with the MCAP magic)")
    result = ScanResult(path)
    try:
        _scan(
            data,
            result,
            validate_crcs=validate_crcs,
            footer=_has_footer(data),
            skip_attachments=skip_damaged_attachments,
        )
    except CorruptLogError as err:
        if on_corrupt == "raise":
            raise
        result.damage = err
        result.stopped_at = err.offset
        result.ignored_bytes = len(data) - err.offset
    return result


def _scan(
    data: bytes, result: ScanResult, *, validate_crcs: bool, footer: bool, skip_attachments: bool
) -> None:
    path, view, end, pos = result.path, memoryview(data), len(data), len(MAGIC)
    while True:
        if pos + _RECORD.size > end:
            break
        opcode, length = _RECORD.unpack_from(data, pos)
        body_end = pos + _RECORD.size + length
        if opcode == 0 or 0x10 <= opcode < 0x80:
            raise CorruptLogError(path, f"invalid record opcode {opcode:#04x}", offset=pos)
        if body_end > end:
            if footer:
                raise CorruptLogError(path, f"record length {length} runs past the end", offset=pos)
            break
        body = view[pos + _RECORD.size : body_end]
        if opcode == Opcode.DATA_END:
            _check_data_crc(data, pos, body, result, validate_crcs)
            if footer:
                _check_summary(data, body_end, result)
            else:  # cut inside its summary section: the data is whole, the summary lost
                result.stopped_at, result.ignored_bytes = body_end, end - body_end
            result.complete = footer
            return
        if opcode == Opcode.FOOTER or (opcode == Opcode.HEADER and pos != len(MAGIC)):
            raise CorruptLogError(path, _misplaced(opcode, body_end, end), offset=pos)
        try:
            _record(opcode, body, pos, result, validate_crcs)
        except CorruptLogError as err:
            if not (skip_attachments and opcode == Opcode.ATTACHMENT):
                raise
            result.dropped_attachments.append(err)
        pos = body_end
    if footer:
        raise CorruptLogError(path, "the data section has no DataEnd record", offset=pos)
    result.stopped_at, result.ignored_bytes = pos, end - pos


def _misplaced(opcode: int, body_end: int, end: int) -> str:
    name = Opcode(opcode).name.lower()
    return (
        f"a {name} record inside the data section ({end - body_end} bytes before the end of "
        "the file): a damaged record opcode, or several files joined into one"
    )


def _check_summary(data: bytes, pos: int, result: ScanResult) -> None:
    """The records after DataEnd must lead to the footer, and the footer end the file."""
    end = len(data)
    while pos + _RECORD.size <= end:
        opcode, length = _RECORD.unpack_from(data, pos)
        body_end = pos + _RECORD.size + length
        if opcode == 0 or 0x10 <= opcode < 0x80 or opcode == Opcode.HEADER or body_end > end:
            raise CorruptLogError(
                result.path, f"unreadable summary record (opcode {opcode:#04x})", offset=pos
            )
        if opcode == Opcode.FOOTER:
            if body_end + len(MAGIC) != end or data[body_end:] != MAGIC:
                raise CorruptLogError(
                    result.path,
                    f"the footer is followed by {end - body_end - len(MAGIC)} more bytes than "
                    "the closing magic: several files joined into one, or trailing garbage",
                    offset=pos,
                )
            return
        pos = body_end
    raise CorruptLogError(result.path, "the summary section has no footer", offset=pos)


def _check_data_crc(
    data: bytes, pos: int, body: memoryview, result: ScanResult, validate: bool
) -> None:
    (expected,) = struct.unpack_from("<I", body, 0)
    if validate and expected != 0:
        actual = zlib.crc32(memoryview(data)[:pos])
        if actual != expected:
            raise CorruptLogError(
                result.path,
                f"data section CRC mismatch (expected {expected:#010x}, computed {actual:#010x})",
                offset=pos,
            )


def _record(opcode: int, body: memoryview, pos: int, result: ScanResult, validate: bool) -> None:
    try:
        if opcode == Opcode.CHUNK:
            _chunk(body, pos, result, validate)
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            _inner(opcode, body, result)
        elif opcode == Opcode.METADATA:
            result.metadata.append(Metadata.read(_stream(body)))
        elif opcode == Opcode.ATTACHMENT:
            if validate:
                (expected,) = struct.unpack_from("<I", body, len(body) - 4)
                if expected and zlib.crc32(body[:-4]) != expected:
                    raise CorruptLogError(result.path, "attachment CRC mismatch", offset=pos)
            result.attachments.append(Attachment.read(_stream(body)))
    except _PARSE_ERRORS as err:
        raise CorruptLogError(
            result.path, f"unreadable {Opcode(opcode).name} record: {err}", offset=pos
        ) from err


def _stream(body: memoryview) -> ReadDataStream:
    return ReadDataStream(BytesIO(body))


def _chunk(body: memoryview, pos: int, result: ScanResult, validate: bool) -> None:
    try:
        staged = _chunk_records(body, pos, result, validate)
    except _PARSE_ERRORS as err:
        raise CorruptLogError(
            result.path, f"unreadable chunk: {err}", offset=pos, chunk=result.chunks
        ) from err
    result.schemas.update(staged.schemas)
    result.channels.update(staged.channels)
    for channel, messages in staged.messages.items():
        result.messages.setdefault(channel, []).extend(messages)
    result.chunks += 1


def _chunk_records(body: memoryview, pos: int, result: ScanResult, validate: bool) -> ScanResult:
    """The records of a chunk, parsed apart so that a damaged chunk adds nothing."""
    path, index = result.path, result.chunks
    _, _, size, crc = _CHUNK.unpack_from(body, 0)
    (name_length,) = struct.unpack_from("<I", body, _CHUNK.size)
    offset = _CHUNK.size + 4 + name_length
    compression = bytes(body[_CHUNK.size + 4 : offset]).decode()
    (records_length,) = struct.unpack_from("<Q", body, offset)
    records = body[offset + 8 : offset + 8 + records_length]
    if len(records) != records_length:
        raise CorruptLogError(path, "chunk records run past the chunk", offset=pos, chunk=index)
    try:
        if compression == "zstd":
            raw = zstandard.ZstdDecompressor().decompress(records, max_output_size=size)
        elif compression == "lz4":
            raw = lz4.frame.decompress(records)
        elif compression == "":
            raw = bytes(records)
        else:
            raise CorruptLogError(
                path, f"unknown compression {compression!r}", offset=pos, chunk=index
            )
    except (zstandard.ZstdError, RuntimeError) as err:
        raise CorruptLogError(
            path, f"chunk does not decompress: {err}", offset=pos, chunk=index
        ) from err
    if len(raw) != size:
        raise CorruptLogError(
            path, f"chunk decompressed to {len(raw)} bytes, not {size}", offset=pos, chunk=index
        )
    if validate and crc != 0 and zlib.crc32(raw) != crc:
        raise CorruptLogError(
            path,
            f"chunk CRC mismatch (expected {crc:#010x}, computed {zlib.crc32(raw):#010x})",
            offset=pos,
            chunk=index,
        )
    staged = ScanResult(path)
    inner, end = 0, len(raw)
    while inner < end:
        opcode, length = _RECORD.unpack_from(raw, inner)
        stop = inner + _RECORD.size + length
        if stop > end:
            raise CorruptLogError(path, "a record runs past its chunk", offset=pos, chunk=index)
        _inner(opcode, memoryview(raw)[inner + _RECORD.size : stop], staged)
        inner = stop
    return staged


def _inner(opcode: int, body: memoryview, result: ScanResult) -> None:
    if opcode == Opcode.MESSAGE:
        channel, sequence, log_time, publish_time = _MESSAGE.unpack_from(body, 0)
        message = (sequence, log_time, publish_time, bytes(body[_MESSAGE.size :]))
        result.messages.setdefault(channel, []).append(message)
    elif opcode == Opcode.SCHEMA:
        schema = Schema.read(_stream(body))
        result.schemas[schema.id] = schema
    elif opcode == Opcode.CHANNEL:
        channel = Channel.read(_stream(body))
        result.channels[channel.id] = channel
