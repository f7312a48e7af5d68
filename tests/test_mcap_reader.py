"""The MCAP reader against files built to hit each of its branches.

Each test writes a valid episode with :class:`EpisodeWriter`, then rewrites it with the
official ``mcap`` writer changing one thing (a schema, a channel's metadata, one message,
the end record, the compression), and checks what the reader makes of it: the data, or an
error that names the file and the problem. Written for the survivors of
``tools/mutation.py run mcap`` (see ``docs/results/mutation.md``).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from mcap.reader import SeekingReader
from mcap.writer import Writer
from tensordict import TensorDict

from gradcem_torchrl.logging import (
    CorruptLogError,
    EpisodeFormatError,
    EpisodeWriter,
    RecorderConfig,
    RunInfo,
    TruncatedEpisodeWarning,
    TruncatedLogError,
    read_episode,
    read_episode_log,
    read_episodes,
)
from gradcem_torchrl.logging.folder import iter_episode_logs, list_episode_files
from gradcem_torchrl.logging.reader import TopicInfo
from gradcem_torchrl.logging.schemas import TENSOR, RawImage, Tensor

RUN = RunInfo("run-r", env="drift", planner="cem")


def steps(n: int, *, seed: int = 0, planner: bool = True, pixels: bool = False) -> TensorDict:
    """``n`` steps in TorchRL layout: a 2-D observation, 1-D float64 action, reward, flags."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n + 1, 2, generator=gen)
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    data = {
        "observation": obs[:-1],
        "action": torch.rand(n, 1, generator=gen, dtype=torch.float64),
        "next": {
            "observation": obs[1:],
            "reward": torch.randn(n, 1, generator=gen),
            "terminated": terminated,
            "truncated": terminated.clone(),
            "done": terminated.clone(),
        },
    }
    if planner:
        data["planner"] = {"return": torch.randn(n, generator=gen)}
    if pixels:
        frames = torch.randint(0, 256, (n + 1, 4, 4, 3), generator=gen, dtype=torch.uint8)
        data["pixels"], data["next"]["pixels"] = frames[:-1], frames[1:]
    return TensorDict(data, [n])


def write(path: Path, data: TensorDict, **config) -> Path:
    keys = {"observation_keys": ("observation",)}
    if "pixels" in data:
        keys["pixels_key"] = "pixels"
    with EpisodeWriter(path, run=RUN, config=RecorderConfig(**{**keys, **config})) as writer:
        writer.write(data)
    return writer.path


def rewrite(
    source: Path,
    target: Path,
    *,
    schema: Callable[[str, str], tuple[str, str]] = lambda name, encoding: (name, encoding),
    channel: Callable[[str, dict], dict] = lambda topic, meta: meta,
    message: Callable[[str, int, bytes], bytes | None] = lambda topic, seq, data: data,
    metadata: Callable[[str, dict], dict] = lambda name, meta: meta,
    foreign_first: bool = False,
    attach: bytes | None = None,
    **writer_options,
) -> Path:
    """``source`` written again by the official writer, each part passed through a function
    (``message`` returning ``None`` drops the message); ``foreign_first`` adds a channel of
    another program before the episode's own, ``attach`` an attachment; the other keywords
    go to the writer."""
    with open(source, "rb") as stream:
        reader = SeekingReader(stream)
        summary = reader.get_summary()
        records = list(reader.iter_messages(log_time_order=False))
        metadata_records = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        attachments = list(reader.iter_attachments())
        profile = reader.get_header().profile
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target, "wb") as stream:
        out = Writer(stream, **writer_options)
        out.start(profile=profile)
        if foreign_first:
            other = out.register_schema("other.Thing", "jsonschema", b"{}")
            out.register_channel("/their/topic", "json", other, {"note": "not ours"})
        schemas = {}
        for sid, s in sorted(summary.schemas.items()):
            name, encoding = schema(s.name, s.encoding)
            schemas[sid] = out.register_schema(name, encoding, s.data)
        channels = {}
        for cid, c in sorted(summary.channels.items()):
            meta = channel(c.topic, dict(c.metadata))
            channels[cid] = out.register_channel(
                c.topic, c.message_encoding, schemas[c.schema_id], meta
            )
        for _, c, m in records:
            data = message(c.topic, m.sequence, m.data)
            if data is not None:
                out.add_message(channels[c.id], m.log_time, data, m.publish_time, m.sequence)
        for name, meta in metadata_records:
            out.add_metadata(name, metadata(name, meta))
        for a in attachments:
            out.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        if attach is not None:
            out.add_attachment(0, 0, "notes.txt", "text/plain", attach)
        out.finish()
    return target


@pytest.fixture
def episode(tmp_path) -> tuple[Path, TensorDict]:
    data = steps(6)
    return write(tmp_path / "src" / "episode_000000.mcap", data), data


def test_a_faithful_rewrite_reads_back_unchanged(episode, tmp_path):
    path, data = episode
    copy = rewrite(path, tmp_path / "copy.mcap")
    for key in data.keys(True, True):
        assert torch.equal(read_episode(copy)[key], data[key]), key


def test_topics_report_schema_message_count_role_and_keys(episode):
    path, _ = episode
    topics = read_episode_log(path).topics
    assert topics["/action"] == TopicInfo(TENSOR, 6, "step", [("action",)])
    observation = topics["/observation/observation"]
    assert (observation.messages, observation.role) == (7, "observation")  # steps + 1
    assert observation.keys == [("observation",)]


def test_a_channel_of_another_program_is_ignored(episode, tmp_path):
    path, data = episode
    mixed = rewrite(path, tmp_path / "mixed.mcap", foreign_first=True)
    assert torch.equal(read_episode(mixed)["action"], data["action"])
    # Ours without "keys", or "keys" without our role: another program's, ignored too.
    for drop in ("keys", "role"):
        stripped = rewrite(
            path,
            tmp_path / f"no-{drop}.mcap",
            channel=lambda topic, meta, drop=drop: (
                {k: v for k, v in meta.items() if k != drop} if topic == "/reward" else meta
            ),
        )
        log = read_episode_log(stripped)
        assert "/reward" not in log.topics and torch.equal(log.data["action"], data["action"])


@pytest.mark.parametrize(
    "change",
    [lambda n, e: ("other.Name", e), lambda n, e: (n, "flatbuffer")],
    ids=["unknown name", "not protobuf"],
)
def test_a_channel_with_an_unknown_schema_is_named(episode, tmp_path, change):
    path, _ = episode
    bad = rewrite(path, tmp_path / "bad.mcap", schema=change)
    with pytest.raises(EpisodeFormatError, match="has no known schema") as error:
        read_episode_log(bad)
    assert error.value.path == bad and "topic /" in str(error.value)


@pytest.mark.parametrize(
    "field, value",
    [("shapes", "[["), ("names", '["a", "b"]'), ("dtypes", "[]")],
    ids=["not JSON", "two names for one key", "no dtypes"],
)
def test_bad_channel_metadata_is_named(episode, tmp_path, field, value):
    path, _ = episode
    bad = rewrite(
        path,
        tmp_path / "bad.mcap",
        channel=lambda topic, meta: {**meta, field: value} if topic == "/action" else meta,
    )
    with pytest.raises(EpisodeFormatError, match="bad metadata of /action") as error:
        read_episode_log(bad)
    assert error.value.path == bad


def test_a_message_that_does_not_match_its_channel_is_named(episode, tmp_path):
    path, _ = episode

    def wider(topic, sequence, data):
        if topic != "/action" or sequence != 3:
            return data
        tensor = Tensor.FromString(data)
        tensor.shape[:] = [2]
        tensor.data = tensor.data * 2
        return tensor.SerializeToString()

    bad = rewrite(path, tmp_path / "bad.mcap", message=wider)
    with pytest.raises(EpisodeFormatError, match=r"message 3 of \[\('action',\)\]") as error:
        read_episode_log(bad)
    assert error.value.path == bad and "does not match its channel" in str(error.value)


def test_an_image_of_an_unknown_encoding_does_not_match_its_channel(tmp_path):
    path = write(tmp_path / "pixels.mcap", steps(3, pixels=True))
    assert read_episode(path)["pixels"].shape == (3, 4, 4, 3)

    def recoded(topic, sequence, data):
        if topic != "/observation/pixels":
            return data
        image = RawImage.FromString(data)
        image.encoding = "yuv422"
        image.step = image.width  # what a 1-channel guess would accept
        image.data = image.data[: image.height * image.width]
        return image.SerializeToString()

    bad = rewrite(path, tmp_path / "bad.mcap", message=recoded)
    with pytest.raises(EpisodeFormatError, match="does not match its channel"):
        read_episode_log(bad)


def test_an_end_record_that_disagrees_with_the_steps_is_damage(episode, tmp_path):
    path, _ = episode

    def longer(name, meta):
        if name != "episode_end":
            return meta
        return {**meta, "length": json.dumps(json.loads(meta["length"]) + 1)}

    bad = rewrite(path, tmp_path / "bad.mcap", metadata=longer)
    with pytest.raises(CorruptLogError, match="says 7 steps, but 6 were decoded") as error:
        read_episode_log(bad)
    assert error.value.path == bad


def test_a_step_without_its_next_observation_is_left_out_with_a_warning(episode, tmp_path):
    path, data = episode
    last = rewrite(
        path,
        tmp_path / "cut.mcap",
        message=lambda topic, seq, d: None if topic.startswith("/observation") and seq == 6 else d,
        metadata=lambda name, meta: {k: v for k, v in meta.items() if k != "length"},
    )
    with pytest.warns(TruncatedEpisodeWarning) as caught:
        log = read_episode_log(last)
    assert log.steps == 5 and torch.equal(log.data["action"], data["action"][:5])
    message = str(caught[0].message)
    assert "5 complete steps" in message and "incomplete last step" in message
    assert "aborted mid-step" in message and _attributed_to_the_caller(caught[0])


def _attributed_to_the_caller(warning: warnings.WarningMessage) -> bool:
    """The warning points at the code that called the reader (this file), not at the reader.
    Under mutation testing, mutmut's trampoline is one frame between the two."""
    return Path(warning.filename).name in (Path(__file__).name, "trampoline.py")


def test_a_crashed_file_warns_where_the_caller_is_and_how_to_recover(tmp_path):
    path = write(tmp_path / "e.mcap", steps(12), flush_every=2)  # a chunk every 2 steps
    crashed = tmp_path / "crashed.mcap.part"
    crashed.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # no footer
    with pytest.raises(TruncatedLogError, match="no footer: the writer crashed"):
        read_episode_log(crashed, strict=True)
    with pytest.warns(TruncatedEpisodeWarning) as caught:
        read_episode_log(crashed)
    message = str(caught[0].message)
    assert "recovered" in message and "python -m pipelines.replay recover" in message
    assert _attributed_to_the_caller(caught[0])


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_lz4_and_uncompressed_chunks_read_back(tmp_path, compression):
    data = steps(5)
    path = write(tmp_path / f"{compression}.mcap", data, compression=compression)
    for key in data.keys(True, True):
        assert torch.equal(read_episode(path)[key], data[key]), key


def test_an_unknown_chunk_compression_is_named_with_its_offset(tmp_path):
    path = write(tmp_path / "lz4.mcap", steps(5), compression="lz4")
    raw = path.read_bytes()
    at = raw.index(b"\x03\x00\x00\x00lz4")  # the first chunk's compression string
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(raw[:at] + b"\x03\x00\x00\x00lz5" + raw[at + 7 :])
    with pytest.raises(CorruptLogError, match="unknown compression 'lz5'") as error:
        read_episode_log(bad)
    assert error.value.path == bad and error.value.chunk == 0 and error.value.offset < at


def test_a_chunk_that_does_not_decompress_is_named_with_its_index(tmp_path):
    path = write(tmp_path / "e.mcap", steps(5))
    raw = bytearray(path.read_bytes())
    at = raw.index(b"\x04\x00\x00\x00zstd") + 8 + 8 + 4  # into the compressed records
    raw[at : at + 4] = b"\xff\xff\xff\xff"
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(CorruptLogError, match="chunk does not decompress") as error:
        read_episode_log(bad, validate_crcs=False)
    assert error.value.path == bad and error.value.chunk == 0


def test_an_unparsable_record_inside_a_chunk_is_named_with_the_chunk(tmp_path):
    path = write(tmp_path / "e.mcap", steps(5), compression="none")
    raw = path.read_bytes()
    name = TENSOR.encode()
    at = raw.index(len(name).to_bytes(4, "little") + name)  # a schema's name, in chunk 0
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(raw[:at] + (2**31).to_bytes(4, "little") + raw[at + 4 :])
    with pytest.raises(CorruptLogError, match="unreadable chunk") as error:
        read_episode_log(bad, validate_crcs=False)
    assert error.value.path == bad and error.value.chunk == 0 and error.value.offset < at


def test_done_is_made_from_terminated_or_truncated_when_not_logged(tmp_path):
    data = steps(4)
    data["next", "truncated"][2] = True  # truncated only: terminated stays False
    data["next", "terminated"][3] = True
    del data["next", "done"]
    path = write(tmp_path / "e.mcap", data, done_key=("next", "not_logged"))
    read = read_episode(path)
    assert read["next", "done"].squeeze(-1).tolist() == [False, False, True, True]


def test_an_entry_with_no_elements_keeps_its_shape_and_dtype(tmp_path):
    data = steps(3)
    data["planner", "empty"] = torch.zeros(3, 0, dtype=torch.int64)
    read = read_episode(write(tmp_path / "e.mcap", data))
    assert read["planner", "empty"].shape == (3, 0)
    assert read["planner", "empty"].dtype == torch.int64


def test_folders_leave_part_files_out_by_default_and_show_progress_when_asked(tmp_path, capsys):
    folder = tmp_path / "run"
    write(folder / "episode_000000.mcap", steps(3, seed=0))
    write(folder / "episode_000001.mcap", steps(2, seed=1))
    part = folder / "episode_000002.mcap.part"
    part.write_bytes((folder / "episode_000001.mcap").read_bytes())
    assert [p.name for p in list_episode_files(folder)] == [
        "episode_000000.mcap",
        "episode_000001.mcap",
    ]
    assert len(list_episode_files(folder, include_partial=True)) == 3
    data = read_episodes(folder)
    traj = data["collector", "traj_ids"]
    assert traj.dtype == torch.int64 and traj.tolist() == [0, 0, 0, 1, 1]
    assert len(read_episodes(folder, include_partial=True)) == 7
    capsys.readouterr()
    list(iter_episode_logs(folder))
    assert capsys.readouterr().err == ""  # no progress bar unless asked
    list(iter_episode_logs(folder, progress=True))
    err = capsys.readouterr().err
    assert "episodes" in err and "2/2" in err and "file" in err


def test_episodes_with_other_entries_and_empty_folders_are_named(tmp_path):
    folder = tmp_path / "run"
    write(folder / "episode_000000.mcap", steps(3))
    odd = write(folder / "episode_000001.mcap", steps(3, planner=False))
    with pytest.raises(
        EpisodeFormatError, match=r"differ from those of .*episode_000000\.mcap"
    ) as error:
        read_episodes(folder)
    assert error.value.path == odd
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty: no episode files"):
        read_episodes(tmp_path / "empty")


def test_episodes_are_read_past_one_without_steps(tmp_path):
    folder = tmp_path / "run"
    write(folder / "episode_000000.mcap", steps(3, seed=0))
    with EpisodeWriter(folder / "episode_000001.mcap", run=RUN):
        pass  # started, no step
    write(folder / "episode_000002.mcap", steps(2, seed=2))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = read_episodes(folder)
    assert data["collector", "traj_ids"].tolist() == [0, 0, 0, 2, 2]


def _after_header(raw: bytes) -> int:
    """The offset of the first record after the header (magic, then the header record)."""
    assert raw[8] == 0x01
    return 8 + 1 + 8 + int.from_bytes(raw[9:17], "little")


def _record(opcode: int, body: bytes) -> bytes:
    return bytes([opcode]) + len(body).to_bytes(8, "little") + body


def test_records_outside_chunks_read_back(episode, tmp_path):
    path, data = episode
    flat = rewrite(path, tmp_path / "flat.mcap", use_chunking=False)
    raw = flat.read_bytes()
    assert raw[_after_header(raw)] != 0x06 and b"zstd" not in raw  # no chunk at all
    for key in data.keys(True, True):
        assert torch.equal(read_episode(flat)[key], data[key]), key


def test_a_private_record_is_skipped_and_a_reserved_opcode_is_damage(episode, tmp_path):
    path, data = episode
    raw = path.read_bytes()
    at = _after_header(raw)
    private = tmp_path / "private.mcap"
    private.write_bytes(raw[:at] + _record(0x80, b"ours") + raw[at:])
    # (The data-section CRC no longer matches the inserted bytes: not checked here.)
    assert torch.equal(read_episode(private, validate_crcs=False)["action"], data["action"])
    for opcode in (0x00, 0x10, 0x7F):
        reserved = tmp_path / f"reserved-{opcode}.mcap"
        reserved.write_bytes(raw[:at] + _record(opcode, b"ours") + raw[at:])
        with pytest.raises(CorruptLogError, match=f"invalid record opcode {opcode:#04x}") as error:
            read_episode_log(reserved)
        assert error.value.offset == at


def test_a_record_longer_than_the_file_is_damage_when_the_footer_is_there(episode, tmp_path):
    path, _ = episode
    raw = path.read_bytes()
    at = _after_header(raw)
    long = tmp_path / "long.mcap"
    long.write_bytes(raw[: at + 1] + (2**40).to_bytes(8, "little") + raw[at + 9 :])
    with pytest.raises(CorruptLogError, match=f"record length {2**40} runs past the end") as error:
        read_episode_log(long)
    assert error.value.offset == at


def test_data_section_and_attachment_crcs_are_checked(episode, tmp_path):
    path, data = episode
    checked = rewrite(path, tmp_path / "crc.mcap", enable_data_crcs=True, use_chunking=False)
    assert torch.equal(read_episode(checked)["action"], data["action"])
    raw = checked.read_bytes()
    name = b"episode_start"
    at = raw.index(name) + len(name) + 8  # inside the start record's first value
    flipped = tmp_path / "flipped.mcap"
    flipped.write_bytes(raw[:at] + bytes([raw[at] ^ 0x01]) + raw[at + 1 :])
    with pytest.raises(CorruptLogError, match="data section CRC mismatch"):
        read_episode_log(flipped)
    read_episode_log(flipped, validate_crcs=False)  # the CRC is the only thing wrong
    payload = b"the run's notes, attached"
    attached = rewrite(path, tmp_path / "attached.mcap", attach=payload)
    assert read_episode_log(attached).attachments == {"notes.txt": payload}
    raw = attached.read_bytes()
    attachment = raw.index(payload)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(raw[:attachment] + bytes([raw[attachment] ^ 0x01]) + raw[attachment + 1 :])
    with pytest.raises(CorruptLogError, match="attachment CRC mismatch"):
        read_episode_log(damaged)


def test_payloads_of_the_wrong_size_are_named_even_when_their_total_is_right(episode, tmp_path):
    path, _ = episode

    def shifted(topic, sequence, data):
        if topic != "/action" or sequence not in (2, 3):
            return data
        tensor = Tensor.FromString(data)
        # a byte moved from message 2's payload to message 3's: the total still matches
        tensor.data = tensor.data[:-1] if sequence == 2 else tensor.data + b"\x00"
        return tensor.SerializeToString()

    bad = rewrite(path, tmp_path / "bad.mcap", message=shifted)
    with pytest.raises(EpisodeFormatError, match=r"message 2 of \[\('action',\)\] holds \d+ byt"):
        read_episode_log(bad)


@pytest.mark.parametrize(
    ("end", "verdict"),
    [
        # a damaged digit: no longer JSON, a length that disagrees with the steps
        (lambda m: {**m, "length": "1x"}, ("damaged", 0)),
        # no length, or a return that is no number: the steps are counted, the return summed
        (lambda m: {**m, "length": "null"}, ("ok", 5)),
        (lambda m: {**m, "return": '"a"'}, ("ok", 5)),
        (lambda m: {k: v for k, v in m.items() if k != "length"}, ("ok", 5)),
    ],
    ids=["string", "null", "return", "missing"],
)
def test_a_summary_reads_an_end_record_with_unreadable_values_the_validating_way(
    tmp_path, end, verdict
):
    # The summary's fast path used to crash on them (one bad file stopped the folder's
    # summary, and offline training, with a bare ValueError), or say "ok" with 0 steps.
    from gradcem_torchrl.logging import summarize

    folder = tmp_path / "logs"
    write(folder / "episode_000000.mcap", steps(6))
    source = write(tmp_path / "src" / "episode_000000.mcap", steps(5))
    rewrite(
        source,
        folder / "episode_000001.mcap",
        metadata=lambda n, m: end(m) if n == "episode_end" else m,
    )
    good, bad = summarize(folder)
    assert (good.status, good.steps) == ("ok", 6)
    checked = summarize(folder, check=True)[1]  # the validating read of every file
    assert (bad.status, bad.steps, bad.error) == (checked.status, checked.steps, checked.error)
    assert (bad.status, bad.steps) == verdict
    if bad.status == "damaged":
        assert "its episode_end record says" in bad.error
    else:
        assert bad.episode_return == pytest.approx(float(steps(5)["next", "reward"].sum()))


def test_recovery_keeps_the_steps_after_a_damaged_config_attachment(tmp_path):
    # The attachment comes before the steps: its CRC stopped the scan, so recovery kept none.
    from gradcem_torchrl.logging import recover_episode

    path = tmp_path / "episode_000000.mcap"
    run = RunInfo("run-r", env="drift", planner="cem", config={"lr": 0.001})
    with EpisodeWriter(
        path, run=run, config=RecorderConfig(observation_keys=("observation",))
    ) as w:
        w.write(steps(6))
    data = bytearray(path.read_bytes())
    at = data.find(b'"lr"')
    data[at + 1] ^= 0x20  # "lr" -> "Lr": the attachment's CRC no longer matches
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptLogError, match="attachment CRC mismatch"):
        read_episode_log(path)
    report = recover_episode(path)
    assert report.steps == 6
    assert "attachment CRC mismatch (attachment left out)" in report.damage
    recovered = read_episode(report.path)
    assert recovered.batch_size == (6,)
    assert torch.equal(recovered["observation"], steps(6)["observation"])


def test_replay_recover_repairs_an_end_record_that_conversion_calls_damaged(tmp_path, capsys):
    # Conversion said "damaged: recover it", and recover answered "nothing to recover".
    from pipelines import replay

    folder = tmp_path / "logs"
    source = write(tmp_path / "src" / "episode_000000.mcap", steps(6))
    longer = lambda n, m: {**m, "length": json.dumps(7)} if n == "episode_end" else m  # noqa: E731
    path = rewrite(source, folder / "episode_000000.mcap", metadata=longer)
    with pytest.raises(CorruptLogError, match="7 steps, but 6 were decoded"):
        read_episode_log(path)
    assert replay.main(["recover", str(folder)]) == 0
    assert "6 complete steps kept" in capsys.readouterr().out
    assert read_episode(folder / "episode_000000.recovered.mcap").batch_size == (6,)
    assert replay.main(["recover", str(folder)]) == 0  # the recovered file is whole
    assert "nothing to recover" in capsys.readouterr().out


@pytest.mark.parametrize("reward", [float("nan"), float("inf")])
def test_a_clean_file_with_a_non_finite_return_is_summarised_from_its_footer(tmp_path, reward):
    # The writer stores a non-finite return as "nan" / "inf" (strict JSON): the fast path
    # must read those, not send every such file to the full, decoding read.
    from gradcem_torchrl.logging import summary

    data = steps(4)
    data["next", "reward"] = torch.full((4, 1), reward)
    path = write(tmp_path / "episode_000000.mcap", data)
    fast = summary._fast(path)
    assert fast is not None and (fast.status, fast.steps) == ("ok", 4)
    assert str(fast.episode_return) == str(reward)


def test_an_episode_cut_before_its_first_record_is_called_cut_short(tmp_path):
    # It used to be "not an episode log of this package", which sends one looking for
    # another program's file, not for an interrupted copy.
    steps = TensorDict({"action": torch.zeros(3, 1), "next": {"reward": torch.ones(3, 1)}}, [3])
    path = tmp_path / "episode_000000.mcap"
    with EpisodeWriter(path, run=RUN) as writer:
        for step in steps.unbind(0):
            writer.write(step)
    data = path.read_bytes()
    for size in (10, 100):
        cut = tmp_path / f"cut-{size}.mcap"
        cut.write_bytes(data[:size])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TruncatedEpisodeWarning)
            with pytest.raises(EpisodeFormatError, match="cut short before its first record"):
                read_episode_log(cut)
