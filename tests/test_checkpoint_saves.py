"""Checkpoint saves that a kill can interrupt at any point without losing the last good one."""

from __future__ import annotations

import dataclasses
import re
import warnings

import pytest
import torch

from gradcem_torchrl.training import (
    PRESETS,
    RunCheckpointer,
    TrainState,
    build_agent,
    checkpointing,
    rotation,
    train,
)
from gradcem_torchrl.training.checksums import verify_checksums
from gradcem_torchrl.training.layout import RunFolder

DEBUG = PRESETS["debug"]


def _killed(path):
    raise KeyboardInterrupt("killed while hashing")


def test_a_kill_while_hashing_a_new_checkpoint_leaves_the_previous_one(tmp_path, monkeypatch):
    agent = build_agent(DEBUG)
    optimizer = torch.optim.Adam(agent.model.parameters())
    checkpointer = RunCheckpointer(tmp_path / "ckpt", DEBUG.to_dict(), keep_last=1)
    first = checkpointer.save(TrainState(frames=1), agent.model, optimizer, None)

    monkeypatch.setattr(checkpointing, "write_checksums", _killed)
    with pytest.raises(KeyboardInterrupt):
        checkpointer.save(TrainState(frames=2), agent.model, optimizer, None)
    assert first.is_dir() and (first / "checksums.json").is_file()  # not pruned yet
    monkeypatch.undo()
    # A resume now starts from the previous one, naming the one it passes over once: it
    # reads the counters, then loads the same checkpoint without checking it again.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert checkpointer.read_latest().state.frames == 1
        assert checkpointer.load_latest(agent.model, optimizer, None).frames == 1
    messages = [str(w.message) for w in caught if "checksums.json yet" in str(w.message)]
    assert len(messages) == 1 and re.search(
        r"000000000002: no checksums\.json yet .* using", messages[0]
    )
    checkpointer.save(TrainState(frames=3), agent.model, optimizer, None)
    names = sorted(p.name for p in (tmp_path / "ckpt").iterdir())
    assert names == ["checkpoint-000000000003"]  # keep_last=1 once the checksums are in


def test_a_kill_while_hashing_the_first_checkpoint_says_the_run_must_start_afresh(
    tmp_path, monkeypatch
):
    agent = build_agent(DEBUG)
    optimizer = torch.optim.Adam(agent.model.parameters())
    checkpointer = RunCheckpointer(tmp_path / "ckpt", DEBUG.to_dict())
    monkeypatch.setattr(checkpointing, "write_checksums", _killed)
    with pytest.raises(KeyboardInterrupt):
        checkpointer.save(TrainState(frames=2), agent.model, optimizer, None)
    monkeypatch.undo()
    with pytest.raises(checkpointing.CheckpointCorruptError, match="its first checkpoint"):
        checkpointer.read_latest()


def test_a_folder_left_by_a_kill_during_the_first_save_is_not_a_checkpoint(tmp_path):
    folder = RunFolder(tmp_path / "run")
    (folder.checkpoints / ".checkpoint-000000000020.stage-1234").mkdir(parents=True)
    assert not folder.has_checkpoint()
    (folder.checkpoints / "checkpoint-000000000020").mkdir()
    assert folder.has_checkpoint()


def test_a_kill_while_the_final_save_replaces_its_steps_checkpoint_keeps_that_one(
    tmp_path, monkeypatch
):
    # The end-of-run save comes at the step of the last batch's checkpoint (taken before that
    # batch's updates): it must not leave that step without a checkpoint to resume from.
    agent = build_agent(DEBUG)
    optimizer = torch.optim.Adam(agent.model.parameters())
    checkpointer = RunCheckpointer(tmp_path / "ckpt", DEBUG.to_dict(), keep_last=1)
    saved = checkpointer.save(TrainState(frames=80), agent.model, optimizer, None)
    before = {k: v.clone() for k, v in agent.model.state_dict().items()}
    with torch.no_grad():
        for param in agent.model.parameters():
            param.add_(1.0)
    monkeypatch.setattr(rotation, "write_checksums", _killed)  # the replacement's hashing
    with pytest.raises(KeyboardInterrupt):
        checkpointer.save(TrainState(frames=80, updates=9), agent.model, optimizer, None)
    monkeypatch.undo()
    verify_checksums(saved)  # whole: the replacement was written beside it
    assert checkpointer.latest() == saved
    assert checkpointer.load_latest(agent.model, optimizer, None).updates == 0
    assert all(torch.equal(v, before[k]) for k, v in agent.model.state_dict().items())
    # Saved again, the replacement is swapped in and the killed attempt's folder cleared.
    with torch.no_grad():
        for param in agent.model.parameters():
            param.add_(1.0)
    assert (
        checkpointer.save(TrainState(frames=80, updates=9), agent.model, optimizer, None) == saved
    )
    verify_checksums(saved)
    assert [p.name for p in (tmp_path / "ckpt").iterdir()] == [saved.name]
    after = {k: v.clone() for k, v in agent.model.state_dict().items()}
    assert checkpointer.load_latest(agent.model, optimizer, None).updates == 9
    assert all(torch.equal(v, after[k]) for k, v in agent.model.state_dict().items())
    assert not all(torch.equal(v, before[k]) for k, v in after.items())


def test_a_resume_loads_the_checkpoints_buffer_whatever_include_buffer_says_now(tmp_path):
    # The checkpoint section may change between sessions; the buffer used to be loaded only
    # when the session's include_buffer asked for it, so the run trained on new episodes only.
    run = tmp_path / "run"
    first = train(DEBUG, run)
    assert len(first.buffer) == first.state.frames > 0
    later = dataclasses.replace(
        DEBUG,
        collect=dataclasses.replace(DEBUG.collect, total_episodes=DEBUG.collect.total_episodes + 1),
        checkpoint=dataclasses.replace(DEBUG.checkpoint, include_buffer=False),
    )
    resumed = train(later, run, resume=True)
    assert resumed.state.episodes == DEBUG.collect.total_episodes + 1
    assert len(resumed.buffer) == resumed.state.frames  # every episode, not the new one only


def test_a_save_removes_a_killed_sessions_newer_checkpoint_and_staging_folders(
    tmp_path, monkeypatch
):
    # A resumed session that saves at a lower step (a shorter schedule) used to keep the
    # killed session's unhashed checkpoint as the newest of keep_last=1 and prune its own.
    agent = build_agent(DEBUG)
    optimizer = torch.optim.Adam(agent.model.parameters())
    checkpointer = RunCheckpointer(tmp_path / "ckpt", DEBUG.to_dict(), keep_last=1)
    checkpointer.save(TrainState(frames=40), agent.model, optimizer, None)
    monkeypatch.setattr(checkpointing, "write_checksums", _killed)
    with pytest.raises(KeyboardInterrupt):
        checkpointer.save(TrainState(frames=80), agent.model, optimizer, None)
    monkeypatch.undo()
    folder = tmp_path / "ckpt"
    stages = [
        folder / ".checkpoint-000000000100.stage-0123abcd",
        folder / "..checkpoint-000000000040.replacement-01234567.stage-89abcdef",  # _replace's
    ]
    kept = [  # may hold the only copy of a checkpoint
        folder / ".checkpoint-000000000040.backup-0123abcd",
        folder / ".checkpoint-000000000040.replacement-01234567",
    ]
    for path in stages + kept:
        path.mkdir()
    with pytest.warns(UserWarning, match="000000000080: no checksums"):
        assert checkpointer.read_latest().state.frames == 40
    # Killed again while hashing at 60: TorchRL's rotation prunes inside its save, and with
    # the unhashed 80 still there it pruned 40, leaving no checkpoint to resume from.
    monkeypatch.setattr(checkpointing, "write_checksums", _killed)
    with pytest.raises(KeyboardInterrupt):
        checkpointer.save(TrainState(frames=60), agent.model, optimizer, None)
    monkeypatch.undo()
    with pytest.warns(UserWarning, match="000000000060: no checksums"):
        assert checkpointer.read_latest().state.frames == 40
    saved = checkpointer.save(TrainState(frames=60), agent.model, optimizer, None)
    names = sorted(p.name for p in folder.iterdir())
    assert names == sorted([*(p.name for p in kept), saved.name])
    assert saved.name == "checkpoint-000000000060"
    verify_checksums(saved)
    assert checkpointer.read_latest().state.frames == 60


def test_checksums_are_written_once_every_file_and_folder_is_on_disk(tmp_path, monkeypatch):
    # The previous checkpoint is pruned once these are written: a power cut after that must
    # not find the new checkpoint's files still in the page cache only.
    import os

    from gradcem_torchrl.training.checksums import write_checksums

    folder = tmp_path / "checkpoint"
    (folder / "components").mkdir(parents=True)
    for name in ("manifest.json", "components/a.bin"):
        (folder / name).write_bytes(b"data")
    synced: list[str] = []
    real_fsync = os.fsync

    def fsync(descriptor):
        target = os.readlink(f"/proc/self/fd/{descriptor}")
        synced.append(target)
        if target.endswith("checksums.json") or "checksums.json.tmp" in target:
            assert {str(folder / "manifest.json"), str(folder / "components" / "a.bin")} <= set(
                synced
            ), "checksums written before the files were synced"
        return real_fsync(descriptor)

    monkeypatch.setattr(os, "fsync", fsync)
    write_checksums(folder)
    for path in (folder / "manifest.json", folder / "components" / "a.bin"):
        assert str(path) in synced
    for path in (folder, folder / "components", folder.parent):
        assert str(path) in synced


def test_a_resume_of_checkpoints_that_predate_checksums_is_refused_not_started_afresh(tmp_path):
    # It warned "no complete checkpoint yet", started afresh and its first save deleted
    # the checkpoints: the trained model, optimiser and buffer were lost.
    from gradcem_torchrl.training.checksums import CHECKSUMS, write_checksums

    run = tmp_path / "run"
    train(DEBUG, run)
    folder = RunFolder(run)
    checkpoints = sorted(p for p in folder.checkpoints.iterdir() if not p.name.startswith("."))
    assert len(checkpoints) == 2
    for checkpoint in checkpoints:
        (checkpoint / CHECKSUMS).unlink()
    before = sorted(str(p) for p in run.rglob("*") if ".lock" not in p.name)
    longer = dataclasses.replace(
        DEBUG,
        collect=dataclasses.replace(DEBUG.collect, total_episodes=DEBUG.collect.total_episodes + 1),
    )
    with pytest.raises(ValueError, match=r"2 checkpoints .* have no checksums\.json"):
        train(longer, run, resume=True)
    assert sorted(str(p) for p in run.rglob("*") if ".lock" not in p.name) == before
    write_checksums(checkpoints[-1])  # what the message says resumes from the newest
    resumed = train(longer, run, resume=True)
    assert resumed.state.episodes == DEBUG.collect.total_episodes + 1
