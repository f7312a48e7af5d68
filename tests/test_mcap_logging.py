"""MCAP episode logs: round trip, splitting, crash recovery, damage, CLI, buffer, benchmark."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import SeekingReader, make_reader
from tensordict import TensorDict
from torchrl.data.replay_buffers.samplers import SliceSampler

from gradcem_torchrl.logging import (
    CollectorRecorder,
    CorruptLogError,
    EpisodeFormatError,
    EpisodeWriter,
    NotAnMcapFileError,
    RecorderConfig,
    RunInfo,
    TruncatedEpisodeWarning,
    TruncatedLogError,
    convert_to_buffer,
    list_episode_files,
    load_replay_buffer,
    read_episode,
    read_episode_log,
    read_episodes,
    recover_episode,
    save_frames,
    summarize,
)
from gradcem_torchrl.logging.schemas import decode_image

TESTS = Path(__file__).parent
START = 1_700_000_000_000_000_000  # ns: the episodes' start time
INFO = {"run_id": "run-a", "env": "drift", "task": "reach", "planner": "gradcem", "seed": 7}
RUN = RunInfo(**INFO, planner_settings={"horizon": 12}, config={"lr": 0.001, "preset": "debug"})
OBSERVATIONS = ("pixels", "position", "step_count")
TOPICS = {f"/observation/{k}" for k in OBSERVATIONS} | {"/action", "/reward", "/done", "/planner"}
DIAGNOSTICS = ["action_sequence", "iteration_best_return", "iteration_mean_return", "return"]


def make_steps(steps: int, seed: int = 0, *, episode: float = 0.0, done: bool = True) -> TensorDict:
    """An episode ``[steps]`` in TorchRL layout (next obs at t = root obs at t + 1), with
    awkward values (NaN, -0.0, inf, subnormals) that only a bit-exact log preserves."""
    gen = torch.Generator().manual_seed(seed)
    position = torch.randn(steps + 1, 3, generator=gen)
    position[:, 0] = episode  # which episode a row came from, for the buffer tests
    special = torch.tensor([float("nan"), -0.0, 1e-42, float("-inf")])
    position[:, 1] = special[torch.arange(steps + 1) % 4]
    pixels = torch.randint(0, 256, (steps + 1, 8, 8, 3), generator=gen, dtype=torch.uint8)
    count = torch.arange(steps + 1, dtype=torch.int64).unsqueeze(-1)
    flags = torch.zeros(steps, 1, dtype=torch.bool)
    flags[-1] = done
    reward = torch.randn(steps, 1, generator=gen)
    reward[0] = float("inf")
    shapes = {"action_sequence": (12, 2), "return": (), "iteration_best_return": (4,)}
    planner = {k: torch.randn(steps, *v, generator=gen) for k, v in shapes.items()}
    planner["iteration_mean_return"] = torch.randn(steps, 4, generator=gen)
    obs = {"pixels": pixels, "position": position, "step_count": count}
    return TensorDict(
        {k: v[:-1] for k, v in obs.items()}
        | {"action": torch.rand(steps, 2, generator=gen, dtype=torch.float64), "planner": planner}
        | {"next": {k: v[1:] for k, v in obs.items()} | {"reward": reward, "done": flags}}
        | {("next", "terminated"): flags.clone(), ("next", "truncated"): torch.zeros_like(flags)},
        batch_size=[steps],
    )


def assert_bit_equal(actual: TensorDict, expected: TensorDict) -> None:
    for key in expected.keys(include_nested=True, leaves_only=True):
        a, b = actual.get(key), expected.get(key)
        assert a.dtype == b.dtype and a.shape == b.shape, key
        assert a.numpy().tobytes() == b.contiguous().numpy().tobytes(), key


@contextlib.contextmanager
def no_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def write_episode(path: Path, steps: TensorDict, **kwargs) -> Path:
    with EpisodeWriter(path, run=RUN, **kwargs) as writer:
        for step in steps.unbind(0):
            writer.write(step)
    return writer.path


@pytest.fixture
def episode_file(tmp_path: Path) -> tuple[Path, TensorDict]:
    steps = make_steps(23)
    path = tmp_path / "run-a" / "episode_000000.mcap"
    config = RecorderConfig(flush_every=5)
    return write_episode(path, steps, config=config, start_time=START), steps


def generic_decode(path: Path) -> dict[str, list]:
    """Decodes every message with the official reader and only the schemas in the file."""
    decoded: dict[str, list] = {}
    classes = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        for schema, channel, message in reader.iter_messages():
            if schema.id not in classes:
                assert schema.encoding == "protobuf"
                pool = descriptor_pool.DescriptorPool()
                for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(file)
                descriptor = pool.FindMessageTypeByName(schema.name)
                classes[schema.id] = message_factory.GetMessageClass(descriptor)
            decoded.setdefault(channel.topic, []).append(
                classes[schema.id].FromString(message.data)
            )
    return decoded


def test_round_trip_is_bit_exact_with_topics_schemas_metadata_and_config(episode_file):
    path, steps = episode_file
    log = read_episode_log(path)
    assert log.complete and log.steps == 23 and set(log.topics) == TOPICS
    assert_bit_equal(log.data, steps)
    special = log.data["position"][:2, 1].tolist()
    assert np.isnan(special[0]) and str(special[1]) == "-0.0"
    with open(path, "rb") as stream:
        reader = SeekingReader(stream, validate_crcs=True)
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = list(reader.iter_attachments())
    names = {s.name for s in summary.schemas.values()}
    assert names == {"foxglove.RawImage"} | {
        f"gradcem_torchrl.logging.{n}" for n in ("Tensor", "TensorMap")
    }
    assert {c.topic for c in summary.channels.values()} == TOPICS
    assert summary.chunk_indexes and summary.statistics.message_count == 3 * 24 + 4 * 23
    start = {k: json.loads(v) for k, v in metadata["episode_start"].items()}
    end = {k: json.loads(v) for k, v in metadata["episode_end"].items()}
    assert start.items() >= INFO.items() and start["planner_settings"] == {"horizon": 12}
    assert start["versions"]["mcap"].startswith("1.") and start["start_time_ns"] == START
    assert end["length"] == 23 and end["clean_close"] is True and end["done"] is True
    assert end["return"] == "inf"  # reward[0] is +inf: strict JSON keeps it as a string
    assert [(a.name, a.media_type) for a in attachments] == [("config.json", "application/json")]
    assert json.loads(attachments[0].data) == {"lr": 0.001, "preset": "debug"}


def test_messages_decode_with_only_the_file_and_the_official_reader(episode_file):
    path, steps = episode_file
    decoded = generic_decode(path)
    assert set(decoded) == TOPICS
    assert len(decoded["/observation/pixels"]) == 24 and len(decoded["/action"]) == 23
    image = decoded["/observation/pixels"][5]
    assert (image.encoding, image.width, image.height, image.step) == ("rgb8", 8, 8, 24)
    assert image.data == steps["pixels"][5].numpy().tobytes()
    assert image.timestamp.seconds * 10**9 + image.timestamp.nanos == START + 5 * 50_000_000
    planner = decoded["/planner"][3]
    assert [t.name for t in planner.tensors] == DIAGNOSTICS
    sequence = planner.tensors[0]
    assert list(sequence.shape) == [12, 2] and sequence.dtype == "float32"
    assert sequence.data == steps["planner", "action_sequence"][3].numpy().tobytes()
    with open(path, "rb") as stream:
        actions = list(make_reader(stream).iter_messages(topics=["/action"]))
    assert [m.sequence for _, _, m in actions] == list(range(23))
    assert [m.log_time for _, _, m in actions] == [START + t * 50_000_000 for t in range(23)]


def test_part_file_is_renamed_only_on_clean_close(tmp_path):
    steps = make_steps(5)
    path = tmp_path / "e.mcap"
    writer = EpisodeWriter(path, run=RUN)
    crashed = tmp_path / "crashed.mcap.part"  # what a kill before the first step leaves
    crashed.write_bytes(writer.part_path.read_bytes())
    with pytest.warns(TruncatedEpisodeWarning, match="recovered 0 complete steps"):
        assert read_episode_log(crashed).steps == 0
    writer.write(steps[:3])
    assert writer.part_path.exists() and not path.exists()
    writer.write(steps[3:])
    assert writer.close() == path and path.exists() and not writer.part_path.exists()
    with pytest.raises(FileExistsError):
        EpisodeWriter(path, run=RUN)
    with (
        pytest.raises(RuntimeError, match="boom"),
        EpisodeWriter(tmp_path / "f.mcap", run=RUN) as w,
    ):
        w.write(steps[:2])
        raise RuntimeError("boom")
    assert not (tmp_path / "f.mcap").exists()
    log = read_episode_log(tmp_path / "f.mcap.part")  # aborted: valid and indexed, no warning
    assert log.complete and log.steps == 2 and log.end["clean_close"] is False
    assert "boom" in log.end["reason"]


def _collector_batches() -> tuple[list[TensorDict], dict[int, TensorDict]]:
    """Two environments × 18 steps in three batches ``[2, 6]``; episodes by trajectory id:
    env 0: 0 (4 steps), 2 (9, spans batches 1-3), 4 (5, unfinished);
    env 1: 1 (6), 3 (3), 5 (8), 6 (1, unfinished)."""
    plan = [[(0, 4, 1), (2, 9, 1), (4, 5, 0)], [(1, 6, 1), (3, 3, 1), (5, 8, 1), (6, 1, 0)]]
    episodes, rows = {}, []
    for env in plan:
        parts = []
        for traj, length, done in env:
            steps = make_steps(length, seed=traj, episode=float(traj), done=bool(done))
            steps.set(("collector", "traj_ids"), torch.full((length,), traj))
            episodes[traj] = steps
            parts.append(steps)
        rows.append(torch.cat(parts))
    data = torch.stack(rows)
    return [data[:, i : i + 6] for i in (0, 6, 12)], episodes


def test_collector_batches_are_split_into_episodes_without_changing_them(tmp_path):
    batches, episodes = _collector_batches()
    recorder = CollectorRecorder(RecorderConfig(folder=str(tmp_path), flush_every=4), RUN)

    def traj_ids(paths: list[Path]) -> list[int]:
        return [read_episode_log(p).start["traj_id"] for p in paths]

    closed = []
    for batch in batches:
        before = batch.clone()
        closed.append(traj_ids(recorder.record(batch)))
        assert_bit_equal(batch, before)
    assert closed == [[0, 1], [3], [2, 5]]  # episodes 2 and 5 span batches
    assert sorted(recorder.open_episodes) == [4, 6]
    assert traj_ids(recorder.close()) == [4, 6]
    files = sorted((tmp_path / "run-a").iterdir())
    assert len(files) == 7 and all(f.suffix == ".mcap" for f in files)
    for file in files:
        log = read_episode_log(file)
        traj = log.start["traj_id"]
        assert log.end["done"] is (traj not in (4, 6))
        assert_bit_equal(log.data, episodes[traj].exclude("collector"))
    resumed = CollectorRecorder(RecorderConfig(folder=str(tmp_path)), RUN)
    assert resumed._next_index == 7  # a restarted run appends after the existing episodes


def test_split_trajs_padding_is_not_recorded(tmp_path):
    steps = make_steps(5, seed=1)
    padded = torch.stack([steps, steps.clone().zero_()])  # [2, 5]: row 1 is padding only
    padded.set(("collector", "traj_ids"), torch.tensor([[3] * 5, [4] * 5]))
    mask = torch.tensor([[True] * 5, [False] * 5])
    padded.set(("collector", "mask"), mask)
    with CollectorRecorder(RecorderConfig(folder=str(tmp_path)), RUN) as recorder:
        assert [read_episode_log(p).start["traj_id"] for p in recorder.record(padded)] == [3]
    assert len(list((tmp_path / "run-a").iterdir())) == 1


def test_records_a_torchrl_collector(tmp_path):
    from conftest import DriftEnv
    from torchrl.collectors import Collector
    from torchrl.envs import StepCounter, TransformedEnv

    torch.manual_seed(0)
    env = TransformedEnv(DriftEnv(2), StepCounter(max_steps=7))
    collector = Collector(env, None, frames_per_batch=5, total_frames=20)
    batches = []
    config = RecorderConfig(folder=str(tmp_path), pixels_key=None, diagnostics_key=None)
    with CollectorRecorder(config, RUN) as recorder:
        for batch in collector:
            batches.append(batch.clone())
            recorder.record(batch)
    collector.shutdown()
    data = torch.cat(batches)
    logged = read_episodes(tmp_path)
    assert logged["collector", "traj_ids"].tolist() == [0] * 7 + [1] * 7 + [2] * 6
    nexts = [("next", k) for k in ("position", "reward", "done", "truncated", "terminated")]
    for key in ["position", "step_count", "action", *nexts]:
        assert torch.equal(logged[key], data[key]), key


CHILD = """
import sys, time
sys.path.insert(0, {tests!r})
from test_mcap_logging import RUN, make_steps
from gradcem_torchrl.logging import EpisodeWriter, RecorderConfig
writer = EpisodeWriter({path!r}, run=RUN, config=RecorderConfig(flush_every=10))
for step in make_steps(35, seed=3).unbind(0):
    writer.write(step)  # flushed after steps 10, 20 and 30; steps 31-35 only in memory
print("ready", flush=True)
time.sleep(120)
"""


def _killed_file(tmp_path: Path) -> Path:
    """A file whose writer was SIGKILLed after its third flush."""
    import select

    path = tmp_path / "episode_000000.mcap"
    code = textwrap.dedent(CHILD.format(tests=str(TESTS), path=str(path)))
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        ready, _, _ = select.select([child.stdout], [], [], 120)
        assert ready and child.stdout.readline().strip() == "ready", child.stderr.read()
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
        child.stdout.close()
        child.stderr.close()
    assert child.returncode == -signal.SIGKILL and not path.exists()
    return path.with_name(path.name + ".part")


def test_killed_writer_keeps_every_flushed_step_and_recovers(tmp_path):
    part = _killed_file(tmp_path)
    expected = make_steps(35, seed=3)[:30]
    with pytest.warns(TruncatedEpisodeWarning, match="recovered 30 complete steps from 3 complete"):
        log = read_episode_log(part)
    assert not log.complete and log.end is None and log.start["run_id"] == "run-a"
    assert_bit_equal(log.data, expected)
    with pytest.raises(TruncatedLogError, match="no footer"):
        read_episode(part, strict=True)
    [summary] = summarize(tmp_path)
    assert (summary.status, summary.steps) == ("truncated", 30)

    source = part.read_bytes()
    report = recover_episode(part)
    retired = part.with_name(part.name + ".orig")
    assert not part.exists() and retired.read_bytes() == source  # kept as it was, renamed
    assert report.path == tmp_path / "episode_000000.mcap" and report.steps == 30
    assert not report.had_footer
    with no_warnings():
        recovered = read_episode_log(report.path)
    assert recovered.complete and recovered.end["recovered"] is True
    assert recovered.end["length"] == 30 and recovered.end["clean_close"] is False
    assert recovered.attachments["config.json"] == log.attachments["config.json"]
    assert_bit_equal(recovered.data, expected)
    with open(report.path, "rb") as stream:  # indexed: the official seeking reader works
        summary = SeekingReader(stream).get_summary()
    assert summary.chunk_indexes and summary.statistics.message_count == 3 * 31 + 4 * 30
    assert len(generic_decode(report.path)["/observation/pixels"]) == 31
    # The source is kept as .orig, no longer listed: the episode is counted once.
    assert sorted(s.status for s in summarize(tmp_path)) == ["recovered"]
    assert report.retired == retired


def test_flipped_byte_in_a_chunk_is_reported_not_decoded(episode_file, tmp_path):
    path, steps = episode_file
    with open(path, "rb") as stream:
        chunk = SeekingReader(stream).get_summary().chunk_indexes[1]
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0x10
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    where = rf"bad\.mcap: chunk 1 at byte offset {chunk.chunk_start_offset}: chunk"
    with pytest.raises(CorruptLogError, match=where) as error:
        read_episode(bad)
    assert error.value.offset == chunk.chunk_start_offset and error.value.chunk == 1
    [summary] = summarize(bad, check=True)
    assert summary.status == "damaged" and "chunk 1" in summary.error
    report = recover_episode(bad)  # keeps the steps before the damaged chunk (flush_every=5)
    assert report.path.name == "bad.recovered.mcap" and report.steps == 5
    assert "chunk 1" in report.damage
    with no_warnings():
        assert_bit_equal(read_episode(report.path), steps[:5])


def test_bad_inputs_give_clear_errors(tmp_path):
    from mcap.writer import Writer

    empty = tmp_path / "empty.mcap"
    empty.touch()
    with pytest.raises(NotAnMcapFileError, match=r"empty\.mcap: the file is empty"):
        read_episode(empty)
    text = tmp_path / "notes.mcap"
    text.write_text("certainly not an MCAP file")
    with pytest.raises(NotAnMcapFileError, match=r"notes\.mcap: not an MCAP file"):
        read_episode(text)
    foreign = tmp_path / "chatter.mcap"
    with open(foreign, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema("chatter", "jsonschema", b'{"type": "object"}')
        channel = writer.register_channel("/chatter", "json", schema)
        writer.add_message(channel, 1, b'{"text": "hi"}', 1)
        writer.finish()
    with pytest.raises(EpisodeFormatError, match=r"chatter\.mcap: no episode topics"):
        read_episode(foreign)
    assert [s.status for s in summarize(tmp_path)] == ["invalid", "invalid", "invalid"]
    steps = make_steps(4)
    with pytest.raises(KeyError, match="reward"):
        EpisodeWriter(tmp_path / "a.mcap", run=RUN).write(steps.exclude(("next", "reward")))
    shuffled = steps.clone()
    shuffled["next", "position"] = shuffled["next", "position"].flip(0)
    with pytest.raises(ValueError, match="TorchRL's layout"):
        EpisodeWriter(tmp_path / "b.mcap", run=RUN).write(shuffled)
    floats = steps.clone()
    floats["pixels"] = floats["pixels"].float()
    floats["next", "pixels"] = floats["next", "pixels"].float()
    with pytest.raises(ValueError, match="must be uint8"):
        EpisodeWriter(tmp_path / "c.mcap", run=RUN).write(floats)
    with pytest.raises(ValueError, match="flush_every"):
        RecorderConfig(flush_every=0)


def test_configurable_keys_and_disabled_recorder(tmp_path):
    steps = make_steps(6)
    config = RecorderConfig(folder=str(tmp_path), pixels_key=None, observation_keys=("position",))
    with CollectorRecorder(config, RUN) as recorder:
        recorder.record(steps)
    data = read_episodes(tmp_path)
    assert set(data.keys()) == {"position", "action", "planner", "next", "collector"}
    assert_bit_equal(data.select("position", "action"), steps.select("position", "action"))
    off = RecorderConfig(enabled=False, folder=str(tmp_path / "off"))
    assert CollectorRecorder(off, RUN).record(steps) == [] and not (tmp_path / "off").exists()


def test_replay_buffer_slices_never_cross_episodes(tmp_path):
    lengths = [7, 12, 9, 15, 6]
    for index, length in enumerate(lengths):
        steps = make_steps(length, seed=index, episode=float(index))
        write_episode(tmp_path / "logs" / "run-a" / f"episode_{index:06d}.mcap", steps)
    out = convert_to_buffer(tmp_path / "logs", tmp_path / "buffer")
    with pytest.raises(FileExistsError):
        convert_to_buffer(tmp_path / "logs", out)  # converted once
    sampler = SliceSampler(slice_len=5, traj_key=("collector", "traj_ids"), strict_length=True)
    buffer = load_replay_buffer(out, sampler=sampler, batch_size=40)
    assert len(buffer) == sum(lengths)
    torch.manual_seed(0)
    for _ in range(25):
        sample = buffer.sample().reshape(-1, 5)
        traj = sample["collector", "traj_ids"]
        assert (traj == traj[:, :1]).all()
        assert (sample["position"][..., 0] == traj.float()).all()  # rows of that episode
        assert (sample["step_count"][..., 0].diff(dim=1) == 1).all()  # consecutive steps
        assert torch.equal(sample["next", "step_count"], sample["step_count"] + 1)
    manifest = json.loads((out / "episodes.json").read_text())
    assert [e["steps"] for e in manifest["episodes"]] == lengths


def test_the_summary_lists_the_topics_of_every_file():
    from gradcem_torchrl.logging.summary import EpisodeSummary, format_summary

    def summary(name: str, topics: dict[str, tuple[str, int]]) -> EpisodeSummary:
        return EpisodeSummary(Path(name), "ok", 3, 1.0, topics=topics)

    frames = {"/camera": ("foxglove.RawImage", 4)}
    text = format_summary(
        [
            summary("a.mcap", {"/step": ("gradcem.Step", 3)}),  # a state-only episode
            summary("b.mcap", {"/step": ("gradcem.Step", 3), **frames}),
        ]
    )
    assert "/camera" in text.split("topics:")[1]  # the second file's topic is listed too
    [step] = [line for line in text.splitlines() if line.strip().startswith("/step")]
    [camera] = [line for line in text.splitlines() if line.strip().startswith("/camera")]
    assert "gradcem.Step" in step and step.endswith("6 messages")  # both files' messages
    assert camera.endswith("4 messages (in 1 of 2 files)")


def test_cli_subcommands(episode_file, tmp_path, capsys):
    from PIL import Image

    from pipelines import replay

    path, steps = episode_file
    assert replay.main(["summary", str(path.parent)]) == 0
    out = capsys.readouterr().out
    assert "1 episodes, 23 steps" in out and "foxglove.RawImage" in out and "ok" in out
    assert replay.main(["view", str(path), "--out", f"{tmp_path}/strip.png", "--count", "4"]) == 0
    assert Image.open(tmp_path / "strip.png").size == (2 * (4 * 9 - 1), 2 * 8)
    assert replay.main(["view", str(path.parent), "--out", str(tmp_path / "anim.gif")]) == 0
    assert Image.open(tmp_path / "anim.gif").n_frames == 24
    assert replay.main(["plot", str(path), "--out", str(tmp_path / "plot.png")]) == 0
    assert Image.open(tmp_path / "plot.png").size == (800, 500)
    assert replay.main(["convert", str(path.parent), "--out", str(tmp_path / "rb")]) == 0
    assert len(load_replay_buffer(tmp_path / "rb")) == 23
    part = tmp_path / "cut" / "episode_000001.mcap.part"
    part.parent.mkdir()
    part.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])  # a crash mid-file
    capsys.readouterr()
    assert replay.main(["recover", str(part.parent)]) == 0
    assert "complete steps kept" in capsys.readouterr().out
    with no_warnings():
        recovered = read_episode(tmp_path / "cut" / "episode_000001.mcap")
    assert 0 < recovered.batch_size[0] < 23
    assert_bit_equal(recovered, steps[: recovered.batch_size[0]])
    assert replay.main(["summary", str(tmp_path / "missing")]) == 1
    assert "no such file" in capsys.readouterr().err


def test_recover_a_folder_twice_and_past_a_bad_file(episode_file, tmp_path, capsys):
    from pipelines import replay

    path, _ = episode_file
    folder = tmp_path / "crashed"
    folder.mkdir()
    (folder / "episode_000000.mcap.part").write_bytes(b"")  # an empty file: not recoverable
    cut = folder / "episode_000001.mcap.part"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    assert replay.main(["recover", str(folder)]) == 1  # one file failed ...
    captured = capsys.readouterr()
    assert re.search(r"check: 100%.* 2/2", captured.err)  # the scan shows its progress
    assert "episode_000000.mcap.part: not recovered" in captured.err
    assert "1 of 2 files could not be recovered" in captured.err
    assert (folder / "episode_000001.mcap").exists()  # ... the other was recovered anyway
    assert (folder / "episode_000001.mcap.part.orig").exists()
    (folder / "episode_000000.mcap.part").unlink()
    assert replay.main(["recover", str(folder)]) == 0  # a second run: nothing left to do
    assert "nothing to recover" in capsys.readouterr().out
    [summary] = summarize(folder)
    assert summary.status == "recovered" and 0 < summary.steps < 23


def test_recover_turns_an_aborted_episode_into_one_conversion_reads(tmp_path, capsys):
    # A whole .part file (an exception inside the recorder's with block) is left out of
    # conversions until it is recovered.
    from pipelines import replay

    folder = tmp_path / "aborted"
    writer = EpisodeWriter(folder / "episode_000000.mcap", run=RUN)
    for step in make_steps(4).unbind(0):
        writer.write(step)
    part = writer.abort("interrupted")
    assert list_episode_files(folder) == []
    assert replay.main(["recover", str(folder)]) == 0
    assert (
        f"{part} -> {folder / 'episode_000000.mcap'}: 4 complete steps" in capsys.readouterr().out
    )
    assert list_episode_files(folder) == [folder / "episode_000000.mcap"]
    assert read_episode(folder / "episode_000000.mcap").batch_size == (4,)


def test_a_second_recovery_of_a_name_keeps_the_first_ones_source(tmp_path):
    # The episode collected again after a resume, damaged again: its source goes beside
    # the first one's, not over it.
    for steps in (3, 4):
        writer = EpisodeWriter(tmp_path / "episode_000000.mcap", run=RUN)
        for step in make_steps(steps).unbind(0):
            writer.write(step)
        recover_episode(writer.abort("interrupted"), tmp_path / f"recovered-{steps}.mcap")
    first, second = (tmp_path / f"episode_000000.mcap.part.orig{n}" for n in ("", "-2"))
    assert read_episode(first).batch_size == (3,) and read_episode(second).batch_size == (4,)


def test_recover_leaves_the_file_a_live_writer_has_open(episode_file, tmp_path, capsys):
    from gradcem_torchrl.logging import EpisodeInUseError
    from pipelines import replay

    path, _ = episode_file
    folder = tmp_path / "live"
    crashed = folder / "episode_000000.mcap.part"
    folder.mkdir()
    crashed.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    writer = EpisodeWriter(
        folder / "episode_000001.mcap", run=RUN, config=RecorderConfig(flush_every=5)
    )
    for step in make_steps(12).unbind(0):
        writer.write(step)  # two chunks flushed: a file a live run is writing
    live = writer.part_path
    before = live.read_bytes()
    with pytest.raises(EpisodeInUseError, match="is being written"):
        recover_episode(live)
    assert replay.main(["recover", str(folder)]) == 0
    err = capsys.readouterr().err
    assert f"{live}: skipped: " in err and "not recovered" not in err
    assert live.read_bytes() == before and not (folder / "episode_000001.mcap").exists()
    assert (folder / "episode_000000.mcap").exists()  # the crashed one was recovered
    assert writer.close() == folder / "episode_000001.mcap"  # the live run goes on
    assert read_episode(folder / "episode_000001.mcap").batch_size == (12,)
    # A healthy file given by name is left as it is, not renamed .orig.
    healthy = (folder / "episode_000001.mcap").read_bytes()
    assert replay.main(["recover", str(folder / "episode_000001.mcap")]) == 0
    assert "nothing to recover" in capsys.readouterr().out
    assert (folder / "episode_000001.mcap").read_bytes() == healthy
    assert sorted(p.name for p in folder.glob("episode_000001*")) == ["episode_000001.mcap"]
    # The library's argument, in the command line's words.
    (folder / "taken.mcap").write_bytes(b"")
    assert replay.main(["recover", f"{crashed}.orig", "--out", str(folder / "taken.mcap")]) == 1
    assert "(pass --overwrite to replace it)" in capsys.readouterr().err


def test_bench_script_runs_in_a_tiny_configuration(tmp_path, capsys):
    from pipelines import bench_mcap

    argv = ["--steps", "12", "--episodes", "1", "--overhead-steps", "6", "--repeats", "1"]
    results = bench_mcap.main([*argv, "--scenes", "static", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "write" in out and "read" in out and "MB/1000 steps" in out and "overhead" in out
    from gradcem_torchrl.benchmarks.timing import machine_info

    machine = machine_info("cpu")  # the CPU it measured on, named (README quotes its figures)
    assert results["machine"]["device_name"] == machine["device_name"]
    assert out.startswith(f"{machine['device_name']} ({machine['cpu_count']} cores)")
    assert results["static"]["bytes_per_step"] > 0 and results["static"]["read_steps_per_s"] > 0
    assert results["overhead"]["steps"] == 6
    assert "RecordSteps" in out and results["overhead"]["step_cpu_on"] > 0
    assert 0 < results["overhead"]["step_recording_share"] < 10  # the recorder's own time
    # Both recording paths wrote the same collected steps (two episodes of 3, each run).
    from gradcem_torchrl.logging import read_episode

    for path in ("batch", "step"):
        files = sorted((tmp_path / "overhead" / path).rglob("*.mcap"))
        assert [read_episode(f).shape[0] for f in files] == [3, 3], path
    step_files = sorted((tmp_path / "overhead" / "step").rglob("*.mcap"))
    batch_files = sorted((tmp_path / "overhead" / "batch").rglob("*.mcap"))
    for a, b in zip(step_files, batch_files, strict=True):
        assert torch.equal(read_episode(a)["action"], read_episode(b)["action"])


def test_bench_script_writes_with_the_compression_it_is_given(tmp_path, capsys):
    from pipelines import bench_mcap

    argv = ["--steps", "6", "--episodes", "1", "--overhead-steps", "4", "--repeats", "1"]
    bench_mcap.main([*argv, "--scenes", "static", "--compression", "lz4", "--out", str(tmp_path)])
    assert "[static, lz4]" in capsys.readouterr().out
    files = sorted(tmp_path.rglob("*.mcap"))
    assert len(files) >= 4  # the written episodes, one step at a time, both overhead paths
    for path in files:
        with open(path, "rb") as f:
            chunks = make_reader(f).get_summary().chunk_indexes
        assert chunks and {c.compression for c in chunks} == {"lz4"}, path


def test_channels_first_pixels_round_trip_and_show_as_images(tmp_path):
    steps = make_steps(9)
    chw = steps["pixels"].permute(0, 3, 1, 2).contiguous()
    steps["pixels"] = chw
    steps["next", "pixels"] = steps["next", "pixels"].permute(0, 3, 1, 2).contiguous()
    path = write_episode(tmp_path / "run-a" / "episode_000000.mcap", steps, start_time=START)
    back = read_episode(path)
    assert back["pixels"].shape == (9, 3, 8, 8)
    assert_bit_equal(back, steps)
    with path.open("rb") as stream:  # the message itself is the [H, W, C] RawImage
        reader = make_reader(stream)
        _, _, message = next(reader.iter_messages(topics=["/observation/pixels"]))
    assert decode_image(message.data).tobytes() == chw[0].permute(1, 2, 0).numpy().tobytes()
    assert save_frames(back, tmp_path / "strip.png", count=3).stat().st_size > 0


def test_cli_exit_statuses_and_output_paths(episode_file, tmp_path, capsys):
    from pipelines import replay

    path, _ = episode_file
    folder = tmp_path / "logs"
    folder.mkdir()
    (folder / "episode_000000.mcap").write_bytes(path.read_bytes())
    (folder / "episode_000001.mcap").write_bytes(b"not an mcap file")
    assert replay.main(["summary", str(folder)]) == 1  # an invalid file: a failing status
    assert "1 of 2 files are damaged or not episodes" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert replay.main(["summary", str(tmp_path / "empty")]) == 1
    assert "no episode files" in capsys.readouterr().err
    for out in ("plot", str(tmp_path)):  # no suffix (matplotlib would add one), a folder
        with pytest.raises(SystemExit):
            replay.main(["plot", str(path), "--out", out])
        assert "--out" in capsys.readouterr().err
    cut = tmp_path / "cut.mcap.part"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    out = tmp_path / "new" / "folder" / "recovered.mcap"  # its folders are made
    assert replay.main(["recover", str(cut), "--out", str(out)]) == 0 and out.exists()


def test_a_run_config_that_cannot_be_written_leaves_no_file_and_is_named(tmp_path):
    # The start records were encoded after the .part file was opened and locked: the error
    # left a locked, stray file behind, and a retry of the name failed with FileExistsError.
    import dataclasses
    import threading

    @dataclasses.dataclass
    class WithLock:
        lock: object = dataclasses.field(default_factory=threading.Lock)

    path = tmp_path / "episode_000000.mcap"
    with pytest.raises(TypeError, match=r"RunInfo\.config \(WithLock\) cannot be written"):
        EpisodeWriter(path, run=RunInfo("run", config=WithLock()))
    assert list(tmp_path.iterdir()) == []
    with EpisodeWriter(path, run=RUN) as writer:  # the name is free
        writer.write(make_steps(3))
    assert read_episode(path).batch_size == (3,)


@pytest.mark.parametrize("asked", [("pixels", "obs"), ("camera", "obs")])
def test_an_observation_asked_for_by_name_must_be_there_pixels_too(asked):
    # The pixels key was dropped without a word when steps had no pixels, though every
    # other observation asked for by name is an error when missing.
    from gradcem_torchrl.logging.layout import StepLayout

    obs = torch.randn(4, 2)
    data = TensorDict(
        {
            "obs": obs[:-1],
            "action": torch.randn(3, 1),
            "next": {"obs": obs[1:], "reward": torch.ones(3, 1)},
        },
        [3],
    )
    with pytest.raises(KeyError, match=rf"observation \('{asked[0]}',\) is missing"):
        StepLayout(RecorderConfig(observation_keys=asked), data, 1)
    layout = StepLayout(RecorderConfig(observation_keys=("obs",)), data, 1)  # pixels_key unmet
    assert [stream.topic for stream in layout.streams] == ["/observation/obs", "/action", "/reward"]
