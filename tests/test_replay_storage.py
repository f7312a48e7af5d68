"""Replay-storage checkpoints: the steps written are saved and restored, not the capacity."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from gradcem_torchrl.training import PRESETS, train
from gradcem_torchrl.training.replay_storage import WrittenStepsCheckpointer

CAPACITY = 50


def _steps(first: int, count: int) -> TensorDict:
    index = torch.arange(first, first + count)
    return TensorDict(
        {
            "action": index.float().unsqueeze(-1) / 100,
            "traj": index // 10,
            "next": {
                "pixels": (index % 256).to(torch.uint8).reshape(-1, 1, 1, 1).expand(-1, 3, 4, 4),
                "reward": index.float().unsqueeze(-1),
            },
        },
        [count],
    )


def _storage(kind: str, tmp_path, name: str):
    if kind == "memmap":
        storage = LazyMemmapStorage(CAPACITY, scratch_dir=tmp_path / name)
    else:
        storage = LazyTensorStorage(CAPACITY)
    return storage


def _buffer(kind, tmp_path, name):
    return TensorDictReplayBuffer(
        storage=_storage(kind, tmp_path, name),
        batch_size=4,
        checkpointer=WrittenStepsCheckpointer(),
    )


@pytest.mark.parametrize("kind", ["ram", "memmap"])
@pytest.mark.parametrize("written", [0, 23, CAPACITY, CAPACITY + 17], ids=str)
def test_a_buffer_saves_its_written_steps_and_goes_on_where_it_stopped(tmp_path, kind, written):
    buffer = _buffer(kind, tmp_path, "a")
    if written:
        buffer.extend(_steps(0, written))
    buffer.dumps(tmp_path / "saved")
    storage = tmp_path / "saved" / "storage"
    assert json.loads((storage / "storage_metadata.json").read_text())["len"] == min(
        written, CAPACITY
    )
    if written:
        # The rows written (all of them once the storage is full and wraps round), no more.
        assert TensorDict.load_memmap(storage).shape == (min(written, CAPACITY),)
    loaded = _buffer(kind, tmp_path, "b")
    loaded.loads(tmp_path / "saved")
    assert len(loaded) == len(buffer)
    if written:
        rows = torch.arange(len(buffer))
        torch.testing.assert_close(loaded.storage[rows], buffer.storage[rows], rtol=0, atol=0)
    # Both go on writing at the same cursor, and then hold the same steps.
    for each in (buffer, loaded):
        each.extend(_steps(written, 7))
    rows = torch.arange(len(buffer))
    assert len(loaded) == len(buffer) == min(written + 7, CAPACITY)
    torch.testing.assert_close(loaded.storage[rows], buffer.storage[rows], rtol=0, atol=0)


def test_a_checkpoint_of_torchrls_default_checkpointer_loads_whole(tmp_path):
    # Checkpoints written before: TorchRL's checkpointer saved the whole capacity.
    old = TensorDictReplayBuffer(storage=LazyTensorStorage(CAPACITY), batch_size=4)
    old.extend(_steps(0, 23))
    old.dumps(tmp_path / "saved")
    assert TensorDict.load_memmap(tmp_path / "saved" / "storage").shape == (CAPACITY,)
    loaded = _buffer("ram", tmp_path, "b")
    loaded.loads(tmp_path / "saved")
    assert len(loaded) == 23
    rows = torch.arange(23)
    torch.testing.assert_close(loaded.storage[rows], old.storage[rows], rtol=0, atol=0)


def test_steps_beyond_the_capacity_are_refused_naming_both(tmp_path):
    buffer = _buffer("ram", tmp_path, "a")
    buffer.extend(_steps(0, 30))
    buffer.dumps(tmp_path / "saved")
    small = TensorDictReplayBuffer(
        storage=LazyTensorStorage(20), batch_size=4, checkpointer=WrittenStepsCheckpointer()
    )
    with pytest.raises(
        ValueError, match=r"holds 30 steps, more than this storage's capacity \(20\)"
    ):
        small.loads(tmp_path / "saved")


def test_a_runs_checkpoint_holds_the_steps_collected_not_the_buffers_capacity(tmp_path):
    debug = PRESETS["debug"]
    trainer = train(debug, tmp_path / "run")
    latest = sorted((tmp_path / "run" / "checkpoints").glob("checkpoint-*"))[-1]
    saved = TensorDict.load_memmap(latest / "components" / "0001-buffer" / "storage")
    assert debug.replay.capacity > len(trainer.buffer) > 0
    assert saved.shape == (len(trainer.buffer),)


def test_the_storages_own_scratch_folder_is_refused_as_a_checkpoint_folder(tmp_path):
    storage = LazyMemmapStorage(CAPACITY, scratch_dir=tmp_path / "same")
    buffer = TensorDictReplayBuffer(
        storage=storage, batch_size=4, checkpointer=WrittenStepsCheckpointer()
    )
    buffer.extend(_steps(0, 5))
    for call in (storage.dumps, storage.loads):
        with pytest.raises(ValueError, match="is the storage's own scratch_dir"):
            call(tmp_path / "same")
    assert len(buffer) == 5 and buffer.storage[torch.arange(5)]["traj"].tolist() == [0] * 5
