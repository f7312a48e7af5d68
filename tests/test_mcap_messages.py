"""What the MCAP reader says about each kind of damage: the file, the place, the problem.

Each test damages one thing of a real episode file (a record's opcode or length, a chunk's
size or CRC field, a channel's metadata) and checks the exception: its type, a message that
names the file, where the damage is and what it is, and the exact ``offset`` and ``chunk``,
found here by walking the file's record framing independently of the reader. The last tests
check the reader's behaviour where the file is not damaged but unusual (an image channel
of an older writer, a topic without messages, a done flag that disagrees with the others)
and that the folder readers pass their options on. Written for the survivors of
``tools/mutation.py run mcap`` (see ``docs/results/mutation.md``).
"""

from __future__ import annotations

import json
import re
import struct
import warnings
import zlib
from pathlib import Path

import pytest
import torch
from test_mcap_reader import rewrite, steps, write

from gradcem_torchrl.logging import (
    CorruptLogError,
    EpisodeFormatError,
    TruncatedEpisodeWarning,
    TruncatedLogError,
    read_episode,
    read_episode_log,
    read_episodes,
)
from gradcem_torchrl.logging.folder import iter_episode_logs
from gradcem_torchrl.logging.scan import MAGIC, scan_file

CHUNK, DATA_END, FOOTER, ATTACHMENT, CHANNEL = 0x06, 0x0F, 0x02, 0x09, 0x04
Record = tuple[int, int, int]  # offset, opcode, body length


def records(data: bytes) -> list[Record]:
    """Every record of a whole file, data and summary sections, from its framing alone."""
    out, pos = [], len(MAGIC)
    while pos < len(data) - len(MAGIC):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, opcode, length))
        pos += 9 + length
    assert pos == len(data) - len(MAGIC), "the framing does not end at the closing magic"
    return out


def offsets(data: bytes, opcode: int) -> list[int]:
    return [pos for pos, op, _ in records(data) if op == opcode]


def chunk_fields(data: bytes, pos: int) -> dict[str, int]:
    """Offsets (in the file) of the fields of the chunk record at ``pos``."""
    body = pos + 9
    name_length = int.from_bytes(data[body + 28 : body + 32], "little")
    records_length = body + 32 + name_length
    return {
        "size": body + 16,
        "crc": body + 24,
        "records_length": records_length,
        "records": records_length + 8,
    }


def put(data: bytes, at: int, value: bytes) -> bytes:
    """``data`` with ``value`` written over it at ``at``."""
    return data[:at] + value + data[at + len(value) :]


def u64(value: int) -> bytes:
    return value.to_bytes(8, "little")


def damaged(tmp_path: Path, data: bytes, name: str = "damaged.mcap") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def check_corrupt(
    error: CorruptLogError, path: Path, what: str, *, offset: int, chunk: int | None = None
) -> None:
    """The error names the file, the damaged record (offset, and chunk index when it is a
    chunk) and what is wrong: ``what`` is a regular expression over the rest of the message."""
    assert (error.path, error.offset, error.chunk) == (path, offset, chunk)
    where = f"offset {offset}" if chunk is None else f"chunk {chunk} at byte offset {offset}"
    prefix = re.escape(f"{path}: {where}: ")
    assert re.fullmatch(prefix + what, str(error)), str(error)


@pytest.fixture(scope="module")
def chunked(tmp_path_factory) -> Path:
    """20 steps in four uncompressed chunks (their records can be edited in place)."""
    folder = tmp_path_factory.mktemp("messages")
    return write(folder / "episode_000000.mcap", steps(20), flush_every=5, compression="none")


# --- damage in the data section ---


def test_a_chunk_length_that_swallows_the_data_end_record_is_named(chunked, tmp_path):
    raw = chunked.read_bytes()
    first = offsets(raw, CHUNK)[0]
    bad = damaged(tmp_path, put(raw, first + 1, u64(len(raw) - first - 9)))  # up to the end
    with pytest.raises(CorruptLogError) as error:
        read_episode_log(bad)
    check_corrupt(error.value, bad, "the data section has no DataEnd record", offset=len(raw))


def test_a_footer_opcode_in_the_data_section_says_how_far_from_the_end_it_is(chunked, tmp_path):
    raw = chunked.read_bytes()
    pos, _, length = next(r for r in records(raw) if r[1] == CHUNK)  # the first chunk
    bad = damaged(tmp_path, put(raw, pos, bytes([FOOTER])))
    with pytest.raises(CorruptLogError) as error:
        read_episode_log(bad)
    before_end = len(raw) - (pos + 9 + length)
    check_corrupt(
        error.value,
        bad,
        rf"a footer record inside the data section \({before_end} bytes before the end of "
        r"the file\): a damaged record opcode, or several files joined into one",
        offset=pos,
    )


def test_an_unreadable_record_outside_chunks_is_named_with_its_offset(tmp_path):
    flat = rewrite(write(tmp_path / "e.mcap", steps(3)), tmp_path / "flat.mcap", use_chunking=False)
    raw = flat.read_bytes()
    channel = offsets(raw, CHANNEL)[0]
    topic_length = channel + 9 + 2 + 2  # after the channel and schema ids
    bad = damaged(tmp_path, put(raw, topic_length, (0xFFFFFF00).to_bytes(4, "little")))
    with pytest.raises(CorruptLogError) as error:
        read_episode_log(bad)
    check_corrupt(error.value, bad, r"unreadable CHANNEL record: .+", offset=channel)


def test_an_attachment_crc_mismatch_is_named_with_its_offset(tmp_path):
    payload = b"the run's notes, attached"
    attached = rewrite(write(tmp_path / "e.mcap", steps(3)), tmp_path / "a.mcap", attach=payload)
    raw = attached.read_bytes()
    at = raw.index(payload)
    [record] = [p for p, op, n in records(raw) if op == ATTACHMENT and p < at < p + 9 + n]
    bad = damaged(tmp_path, put(raw, at, bytes([raw[at] ^ 0x01])))
    with pytest.raises(CorruptLogError) as error:
        read_episode_log(bad)
    check_corrupt(error.value, bad, "attachment CRC mismatch", offset=record)


# --- damage inside a chunk (the second one: index 1) ---


def test_chunk_records_longer_than_the_chunk_are_named_with_the_chunk(chunked, tmp_path):
    raw = chunked.read_bytes()
    second = offsets(raw, CHUNK)[1]
    field = chunk_fields(raw, second)["records_length"]
    longer = int.from_bytes(raw[field : field + 8], "little") + 1
    bad = damaged(tmp_path, put(raw, field, u64(longer)))
    with pytest.raises(CorruptLogError) as error:
        read_episode_log(bad)
    check_corrupt(error.value, bad, "chunk records run past the chunk", offset=second, chunk=1)


def test_a_chunk_of_another_size_than_it_says_is_named_with_both_sizes(chunked, tmp_path):
    raw = chunked.read_bytes()
    second = offsets(raw, CHUNK)[1]
    fields = chunk_fields(raw, second)
    size = int.from_bytes(raw[fields["records_length"] : fields["records"]], "little")
    bad = damaged(tmp_path, put(raw, fields["size"], u64(size + 1)))
    with pytest.raises(CorruptLogError) as error:
        read_episode_log(bad)
    what = f"chunk decompressed to {size} bytes, not {size + 1}"
    check_corrupt(error.value, bad, what, offset=second, chunk=1)


def _record_past_its_chunk(raw: bytes) -> tuple[bytes, int]:
    """The file with the first record of its second chunk made longer than the chunk (and
    the chunk's CRC recomputed, so that only the framing is wrong); the chunk's offset."""
    second = offsets(raw, CHUNK)[1]
    fields = chunk_fields(raw, second)
    start = fields["records"]
    size = int.from_bytes(raw[fields["records_length"] : start], "little")
    bad = put(raw, start + 1, u64(2**40))
    crc = zlib.crc32(bad[start : start + size]).to_bytes(4, "little")
    return put(bad, fields["crc"], crc), second


def test_a_record_longer_than_its_chunk_is_named_with_the_chunk(chunked, tmp_path):
    data, second = _record_past_its_chunk(chunked.read_bytes())
    bad = damaged(tmp_path, data)
    with pytest.raises(CorruptLogError) as error:
        read_episode_log(bad)
    check_corrupt(error.value, bad, "a record runs past its chunk", offset=second, chunk=1)


def test_a_tolerant_scan_stops_at_the_damaged_chunk_and_counts_what_it_left(chunked, tmp_path):
    data, second = _record_past_its_chunk(chunked.read_bytes())
    bad = damaged(tmp_path, data)
    scan = scan_file(bad, on_corrupt="stop")
    assert isinstance(scan.damage, CorruptLogError) and scan.damage.offset == second
    assert (scan.chunks, scan.complete) == (1, False)
    assert (scan.stopped_at, scan.ignored_bytes) == (second, len(data) - second)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedEpisodeWarning)
        before = scan_file(damaged(tmp_path, data[:second], "before.mcap"))
    assert scan.messages == before.messages and scan.channels == before.channels  # chunk 0


def test_chunks_written_without_a_crc_are_read_with_crc_checks_on(tmp_path):
    data = steps(6)
    source = write(tmp_path / "e.mcap", data, flush_every=2)
    plain = rewrite(source, tmp_path / "no-crc.mcap", enable_crcs=False, chunk_size=200)
    raw = plain.read_bytes()
    chunks = offsets(raw, CHUNK)
    assert len(chunks) > 1
    for pos in chunks:  # a CRC of 0 means "not computed"
        crc = chunk_fields(raw, pos)["crc"]
        assert raw[crc : crc + 4] == bytes(4)
    read = read_episode(plain, validate_crcs=True)
    for key in data.keys(True, True):
        assert torch.equal(read[key], data[key]), key


# --- the summary section ---


def _first_summary_record(raw: bytes) -> Record:
    framing = records(raw)
    [index] = [i for i, r in enumerate(framing) if r[1] == DATA_END]
    return framing[index + 1]


@pytest.mark.parametrize("opcode", [0x00, 0x01, 0x10, 0x7F], ids=["zero", "header", "0x10", "0x7f"])
def test_a_reserved_or_header_opcode_in_the_summary_is_named(chunked, tmp_path, opcode):
    raw = chunked.read_bytes()
    pos, _, _ = _first_summary_record(raw)
    bad = damaged(tmp_path, put(raw, pos, bytes([opcode])))
    with pytest.raises(CorruptLogError) as error:
        read_episode_log(bad)
    check_corrupt(
        error.value, bad, rf"unreadable summary record \(opcode {opcode:#04x}\)", offset=pos
    )


def test_a_summary_record_that_swallows_the_footer_is_named(chunked, tmp_path):
    raw = chunked.read_bytes()
    pos, _, _ = _first_summary_record(raw)
    magic = len(raw) - len(MAGIC)
    bad = damaged(tmp_path, put(raw, pos + 1, u64(magic - pos - 9)))  # up to the closing magic
    with pytest.raises(CorruptLogError) as error:
        read_episode_log(bad)
    check_corrupt(error.value, bad, "the summary section has no footer", offset=magic)


# --- files whose writer crashed ---


def _crashed(raw: bytes) -> tuple[bytes, int]:
    """The file cut in the middle of its third chunk, and that chunk's offset."""
    third = offsets(raw, CHUNK)[2]
    return raw[: third + 40], third


@pytest.mark.parametrize(
    "opcode, length", [(0x80, 20), (FOOTER, 21)], ids=["20 bytes", "footer opcode"]
)
def test_a_crashed_file_whose_last_bytes_look_like_a_footer_is_still_crashed(
    chunked, tmp_path, opcode, length
):
    cut, third = _crashed(chunked.read_bytes())
    # The cut chunk's bytes end, by chance, in something like a footer record and the magic.
    tail = bytes([opcode]) + u64(length) + bytes(20) + MAGIC
    plain, lookalike = damaged(tmp_path, cut, "cut.mcap"), damaged(tmp_path, cut + tail)
    for path in (plain, lookalike):
        scan = scan_file(path)
        assert (scan.complete, scan.chunks, scan.stopped_at) == (False, 2, third)
    with pytest.warns(TruncatedEpisodeWarning, match="no MCAP footer"):
        log = read_episode_log(lookalike)
    assert not log.complete and log.steps == 10


def test_a_record_ending_exactly_at_the_end_of_a_crashed_file_is_read(chunked, tmp_path):
    raw = chunked.read_bytes()
    third = offsets(raw, CHUNK)[2]
    private = damaged(tmp_path, raw[:third] + bytes([0x80]) + u64(0), "private.mcap")
    scan = scan_file(private)  # an empty private record: complete, and skipped
    assert (scan.stopped_at, scan.ignored_bytes, scan.chunks) == (third + 9, 0, 2)
    zeros = damaged(tmp_path, raw[:third] + bytes(9), "zeros.mcap")
    with pytest.raises(CorruptLogError) as error:
        scan_file(zeros)  # a complete record header: its opcode 0 is damage, not a cut
    check_corrupt(error.value, zeros, "invalid record opcode 0x00", offset=third)


def test_a_file_cut_inside_its_summary_keeps_every_step(chunked, tmp_path):
    """A crash while the summary was being written: the data section is whole."""
    raw = chunked.read_bytes()
    pos, _, _ = _first_summary_record(raw)
    for cut in (pos + 5, len(raw) - 20):  # in the first summary record, in the footer
        path = damaged(tmp_path, raw[:cut], f"cut-{cut}.mcap")
        scan = scan_file(path)
        assert (scan.complete, scan.chunks, scan.stopped_at) == (False, 4, pos)
        with pytest.warns(TruncatedEpisodeWarning, match="no MCAP footer"):
            log = read_episode_log(path)
        assert not log.complete and log.steps == 20


def test_the_strict_reader_names_the_crashed_file(chunked, tmp_path):
    cut, _ = _crashed(chunked.read_bytes())
    crashed = damaged(tmp_path, cut, "episode_000000.mcap.part")
    with pytest.raises(TruncatedLogError) as error:
        read_episode_log(crashed, strict=True)
    assert error.value.path == crashed
    expected = f"{crashed}: no footer: the writer crashed or is still writing"
    assert re.fullmatch(re.escape(expected), str(error.value))


# --- channel metadata and unusual but valid files ---


def test_an_unknown_dtype_is_named_with_the_file(tmp_path):
    source = write(tmp_path / "e.mcap", steps(3))
    bad = rewrite(
        source,
        tmp_path / "bad.mcap",
        channel=lambda topic, meta: (
            {**meta, "dtypes": '["float128"]'} if topic == "/action" else meta
        ),
    )
    with pytest.raises(EpisodeFormatError) as error:
        read_episode_log(bad)
    assert error.value.path == bad
    assert re.fullmatch(re.escape(f"{bad}: unknown dtype in ['float128']"), str(error.value))


def test_image_channels_of_a_writer_without_channels_first_read_as_channels_last(tmp_path):
    data = steps(3, pixels=True)
    source = write(tmp_path / "e.mcap", data)
    older = rewrite(
        source,
        tmp_path / "older.mcap",
        channel=lambda topic, meta: {k: v for k, v in meta.items() if k != "channels_first"},
    )
    read = read_episode(older)
    assert read["pixels"].shape == (3, 4, 4, 3)
    assert torch.equal(read["pixels"], data["pixels"])
    assert torch.equal(read["next", "pixels"], data["next", "pixels"])


def test_channels_first_frames_that_are_not_square_read_back(tmp_path):
    data = steps(3)
    gen = torch.Generator().manual_seed(1)
    frames = torch.randint(0, 256, (4, 3, 5, 7), generator=gen, dtype=torch.uint8)  # [C, H, W]
    data["pixels"], data["next", "pixels"] = frames[:-1], frames[1:]
    path = write(tmp_path / "e.mcap", data)
    log = read_episode_log(path)
    meta = scan_file(path).channels
    assert any(json.loads(c.metadata.get("channels_first", "false")) for c in meta.values())
    assert torch.equal(log.data["pixels"], data["pixels"])
    assert torch.equal(log.data["next", "pixels"], data["next", "pixels"])


def test_a_topic_without_any_message_gives_an_episode_without_steps(tmp_path):
    source = write(tmp_path / "e.mcap", steps(4))
    silent = rewrite(
        source,
        tmp_path / "silent.mcap",
        message=lambda topic, seq, data: None if topic == "/reward" else data,
        metadata=lambda name, meta: {k: v for k, v in meta.items() if k != "length"},
    )
    with pytest.warns(TruncatedEpisodeWarning, match="0 complete steps"):
        log = read_episode_log(silent)
    assert log.steps == 0 and log.topics["/reward"].messages == 0
    assert log.topics["/action"].messages == 4


def test_a_logged_done_flag_is_read_as_logged(tmp_path):
    data = steps(4)
    data["next", "done"][1] = True  # set by the env alone: neither terminated nor truncated
    data["next", "terminated"][3] = True
    read = read_episode(write(tmp_path / "e.mcap", data))
    assert read["next", "done"].squeeze(-1).tolist() == [False, True, False, False]
    assert torch.equal(read["next", "terminated"], data["next", "terminated"])


# --- folders ---


@pytest.fixture
def folder_with_a_crash(tmp_path) -> tuple[Path, Path]:
    """A run folder: two complete episodes and one whose writer crashed (a ``.part``)."""
    folder = tmp_path / "run"
    write(folder / "episode_000000.mcap", steps(3, seed=0))
    second = write(folder / "episode_000001.mcap", steps(12, seed=1), flush_every=2)
    raw = second.read_bytes()
    part = damaged(folder, raw[: offsets(raw, CHUNK)[2] + 40], "episode_000002.mcap.part")
    return folder, part


def test_the_folder_readers_pass_the_reading_options_on(folder_with_a_crash):
    folder, part = folder_with_a_crash
    for read in (
        lambda: list(iter_episode_logs(folder, include_partial=True, strict=True)),
        lambda: read_episodes(folder, include_partial=True, strict=True),
    ):
        with pytest.raises(TruncatedLogError) as error:
            read()
        assert error.value.path == part
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedEpisodeWarning)
        assert len(read_episodes(folder, include_partial=True)) == 3 + 12 + 4


def test_the_folder_readers_show_progress_only_when_asked(folder_with_a_crash, capsys):
    folder, _ = folder_with_a_crash
    bar = r"(^|\r)episodes: 100%\|[^|]*\| 2/2 \[[^\]]*(\dfile/s|s/file)\]"
    capsys.readouterr()
    read_episodes(folder)
    assert capsys.readouterr().err == ""
    data = read_episodes(folder, progress=True)
    assert re.search(bar, capsys.readouterr().err) and len(data) == 15
    list(iter_episode_logs(folder, progress=True))
    assert re.search(bar, capsys.readouterr().err)


def test_episodes_with_other_entries_are_named_with_the_file(tmp_path):
    folder = tmp_path / "run"
    write(folder / "episode_000000.mcap", steps(3))
    odd = write(folder / "episode_000001.mcap", steps(3, planner=False))
    with pytest.raises(EpisodeFormatError) as error:
        read_episodes(folder)
    assert error.value.path == odd
    first = folder / "episode_000000.mcap"
    assert str(error.value).startswith(
        f"{odd}: its entries differ from those of {first} (no ('planner', "
    )
    assert "convert_to_buffer keeps the entries every episode holds" in str(error.value)
    # The same entries in another shape: named, not a bare torch.cat error.
    wide = steps(3)
    wide["action"] = torch.zeros(3, 4)
    odd.unlink()
    write(folder / "episode_000001.mcap", wide)
    with pytest.raises(
        EpisodeFormatError, match=r"\('action',\) of shape \[4\], not \[1\]\)"
    ) as error:
        read_episodes(folder)
    assert "convert_to_buffer" not in str(error.value)  # it refuses other shapes too
    # Another dtype only: concatenated, promoted (float32 actions after float64 ones).
    narrow = steps(3)
    narrow["action"] = narrow["action"].float()
    (folder / "episode_000001.mcap").unlink()
    write(folder / "episode_000001.mcap", narrow)
    assert read_episodes(folder)["action"].dtype == torch.float64
    # Files, but no step in any: said so.
    for file in folder.iterdir():
        file.unlink()
    write(folder / "episode_000000.mcap", steps(0))
    with pytest.raises(FileNotFoundError, match="1 episode files, none with a complete step"):
        read_episodes(folder)
