"""Damaged episode logs: never a wrong value, never a traceback, never a silent loss.

A small fuzz test (random truncations and bit flips of a file whose content is known) and
the regressions it found: a flipped chunk opcode that reads as a footer, and two files
joined into one.
"""

from __future__ import annotations

import random
import struct
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from gradcem_torchrl.logging import (
    CorruptLogError,
    EpisodeLogError,
    EpisodeWriter,
    RecorderConfig,
    RunInfo,
    read_episode_log,
    summarize,
)

STEPS = 20


def known_episode() -> TensorDict:
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(STEPS + 1, 3, generator=gen)
    return TensorDict(
        {
            "observation": obs[:-1],
            "action": torch.randn(STEPS, 2, generator=gen),
            "next": {
                "observation": obs[1:],
                "reward": torch.randn(STEPS, 1, generator=gen),
                "done": torch.zeros(STEPS, 1, dtype=torch.bool),
            },
        },
        batch_size=[STEPS],
    )


@pytest.fixture(scope="module")
def episode_file(tmp_path_factory) -> tuple[Path, TensorDict]:
    path = tmp_path_factory.mktemp("fuzz") / "episode_000000.mcap"
    steps = known_episode()
    config = RecorderConfig(flush_every=5, observation_keys=("observation",))
    with EpisodeWriter(path, run=RunInfo("fuzz"), config=config) as writer:
        writer.write(steps)
    return path, steps


def first_record(data: bytes, opcode: int) -> int:
    """The offset of the first record with ``opcode``, walking the record framing."""
    pos = 8  # after the magic
    while data[pos] != opcode:
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    return pos


def check_read(path: Path, expected: TensorDict) -> str:
    """Reads a damaged copy: an error of ours, or a bit-exact prefix of the known steps."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            log = read_episode_log(path)
        except EpisodeLogError:
            return "error"
    assert log.steps <= STEPS
    if log.steps:  # every entry of the known steps, not a few
        keys = sorted(expected.keys(True, True), key=str)
        assert sorted(log.data.keys(True, True), key=str) == keys
        for key in keys:
            assert torch.equal(log.data[key], expected[key][: log.steps]), key
    if log.complete:
        assert log.steps == STEPS, "a complete file must hold every step"
    return "complete" if log.complete else "partial"


def test_truncations_and_bit_flips_never_decode_wrong_values(episode_file, tmp_path):
    path, expected = episode_file
    data = path.read_bytes()
    rng = random.Random(0)
    damaged = tmp_path / "episode_000001.mcap"
    outcomes = []
    for trial in range(150):
        if trial % 2:
            blob = data[: rng.randrange(len(data))]
        else:
            blob = bytearray(data)
            offset = rng.randrange(len(blob))
            blob[offset] ^= 1 << rng.randrange(8)
        damaged.write_bytes(bytes(blob))
        outcomes.append(check_read(damaged, expected))
        # The summaries (fast and checked) never raise on it either.
        for check in (False, True):
            assert len(summarize(damaged, check=check)) == 1
    assert {"error", "partial"} <= set(outcomes)


def test_a_chunk_opcode_flipped_to_footer_is_damage_not_a_complete_empty_episode(
    episode_file, tmp_path
):
    path, _ = episode_file
    data = bytearray(path.read_bytes())
    data[first_record(data, 0x06)] = 0x02  # the first chunk's opcode becomes the footer's
    damaged = tmp_path / "episode_000002.mcap"
    damaged.write_bytes(bytes(data))
    with pytest.raises(CorruptLogError, match="footer record inside the data section"):
        read_episode_log(damaged)
    [summary] = summarize(damaged, check=True)
    assert summary.status == "damaged"


def test_two_joined_files_are_damage_not_the_first_one(episode_file, tmp_path):
    path, _ = episode_file
    joined = tmp_path / "episode_000003.mcap"
    joined.write_bytes(path.read_bytes() * 2)
    with pytest.raises(CorruptLogError, match="several files joined into one"):
        read_episode_log(joined)


def test_converting_episodes_without_steps_is_a_clear_error(tmp_path):
    from gradcem_torchrl.logging import EpisodeFormatError, convert_to_buffer

    for index in range(2):
        path = tmp_path / "logs" / f"episode_{index:06d}.mcap"
        with EpisodeWriter(path, run=RunInfo("empty"), episode=index):
            pass  # an episode closed before its first step
    with pytest.raises(EpisodeFormatError, match="none of its 2 episode files holds a complete"):
        convert_to_buffer(tmp_path / "logs", tmp_path / "buffer")


def _one_episode(path: Path, steps: int) -> Path:
    """An episode file of ``steps`` zero actions and unit rewards."""
    with EpisodeWriter(path, run=RunInfo("run"), episode=0) as writer:
        writer.write(
            TensorDict(
                {"action": torch.zeros(steps, 1), ("next", "reward"): torch.ones(steps, 1)},
                [steps],
            )
        )
    return path


def test_an_overwrite_with_nothing_to_convert_keeps_the_earlier_buffer(tmp_path):
    from gradcem_torchrl.logging import EpisodeFormatError, convert_to_buffer, load_replay_buffer

    good = _one_episode(tmp_path / "good" / "episode_000000.mcap", 3)
    out = convert_to_buffer(good.parent, tmp_path / "buffer")
    with EpisodeWriter(tmp_path / "empty" / "episode_000000.mcap", run=RunInfo("run"), episode=0):
        pass
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    with pytest.raises(EpisodeFormatError, match="holds a complete step"):
        convert_to_buffer(tmp_path / "empty", out, overwrite=True)
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert len(load_replay_buffer(out)) == 3


def test_loading_an_unfinished_or_damaged_conversion_says_so(tmp_path):
    from gradcem_torchrl.logging import EpisodeFormatError, convert_to_buffer, load_replay_buffer
    from gradcem_torchrl.logging.buffer import CONVERTING, MANIFEST, STAGING

    path = _one_episode(tmp_path / "logs" / "episode_000000.mcap", 2)
    out = convert_to_buffer(path.parent, tmp_path / "buffer")
    manifest = (out / MANIFEST).read_text()
    (out / MANIFEST).write_text(manifest[: len(manifest) // 2])  # cut short
    with pytest.raises(EpisodeFormatError, match=r"episodes\.json.*unreadable manifest"):
        load_replay_buffer(out)
    # A conversion killed before its manifest landed: the manifest goes first (an earlier
    # version marked the folder with CONVERTING, this one leaves its staging folder).
    for marker in (out / CONVERTING, out / STAGING):
        (out / MANIFEST).unlink()
        marker.mkdir() if marker.name == STAGING else marker.touch()
        with pytest.raises(FileNotFoundError, match="did not finish"):
            load_replay_buffer(out)
        assert len(load_replay_buffer(convert_to_buffer(path.parent, out, overwrite=True))) == 2
        assert not marker.exists()
    # With its manifest, a folder holds a conversion, whatever else is there: the manifest
    # is written last, and whole.
    (out / STAGING).mkdir()  # an overwrite under way, or killed, beside it
    assert len(load_replay_buffer(out)) == 2


def test_converting_into_a_folder_of_other_files_touches_none_of_them(tmp_path):
    from gradcem_torchrl.logging import convert_to_buffer, load_replay_buffer

    path = _one_episode(tmp_path / "logs" / "episode_000000.mcap", 3)
    mine = tmp_path / "mine"
    (mine / "storage").mkdir(parents=True)  # a folder of the user's, named as ours would be
    (mine / "storage" / "notes.txt").write_text("keep")
    for overwrite in (False, True):
        with pytest.raises(FileExistsError, match="holds other files than a converted buffer"):
            convert_to_buffer(path.parent, mine, overwrite=overwrite)
    assert (mine / "storage" / "notes.txt").read_text() == "keep"
    out = convert_to_buffer(path.parent, tmp_path / "buffer")
    assert len(load_replay_buffer(out)) == 3
    assert len(load_replay_buffer(convert_to_buffer(path.parent, out, overwrite=True))) == 3


def test_the_default_writer_flushes_a_chunk_every_50_steps(tmp_path):
    from gradcem_torchrl.logging.scan import scan_file

    assert RecorderConfig().flush_every == 50
    steps = TensorDict(
        {
            "observation": torch.zeros(60, 3),
            "action": torch.zeros(60, 2),
            "next": {"observation": torch.zeros(60, 3), "reward": torch.zeros(60, 1)},
        },
        [60],
    )
    config = RecorderConfig(observation_keys=("observation",))
    writer = EpisodeWriter(tmp_path / "episode_000000.mcap", run=RunInfo("flush"), config=config)
    writer.write(steps[:49])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert scan_file(writer.part_path).chunks == 0  # nothing on disk to read yet
        writer.write(steps[49:50])
        assert scan_file(writer.part_path).chunks == 1  # the 50th step flushed a chunk
    writer.close()
