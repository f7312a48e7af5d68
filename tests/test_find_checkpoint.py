"""Which checkpoint evaluation loads from a run folder, and what it says when it cannot
verify one."""

from __future__ import annotations

import shutil

import pytest

from gradcem_torchrl.training.checkpointing import CheckpointCorruptError
from gradcem_torchrl.training.inference import find_checkpoint, load_agent
from gradcem_torchrl.training.layout import RunFolder

SHIPPED = "checkpoints/cartpole-swingup"


def _rotation(run, *steps):
    """A run folder whose rotation holds a copy of the shipped checkpoint at each step."""
    folders = []
    for step in steps:
        folder = RunFolder(run).checkpoints / f"checkpoint-{step:012d}"
        shutil.copytree(SHIPPED, folder)
        folders.append(folder)
    return folders


def test_a_newer_checkpoint_without_checksums_is_passed_over_with_a_warning(tmp_path):
    old, new = _rotation(tmp_path / "run", 100, 200)
    (new / "checksums.json").unlink()  # a live run hashing it, or a kill meanwhile
    with pytest.warns(UserWarning, match=rf"{new.name}: no checksums\.json yet .* using {old}"):
        assert find_checkpoint(tmp_path / "run") == old
    (old / "checksums.json").unlink()  # every one predates checksums: the newest
    assert find_checkpoint(tmp_path / "run") == new
    assert find_checkpoint(RunFolder(tmp_path / "run").checkpoints) == new


def test_an_unverifiable_checkpoint_loads_with_a_warning_and_a_damaged_one_is_refused(
    tmp_path,
):
    (folder,) = _rotation(tmp_path / "run", 100)
    (folder / "checksums.json").unlink()
    with pytest.warns(UserWarning, match=r"has no checksums\.json: loading it unverified"):
        config, _ = load_agent(folder, device="cpu")
    assert config.env.task == "cartpole-swingup"
    damaged = tmp_path / "damaged"
    shutil.copytree(SHIPPED, damaged)
    (damaged / "manifest.json").write_text((damaged / "manifest.json").read_text() + " ")
    with pytest.raises(CheckpointCorruptError, match=r"changed or truncated manifest\.json"):
        load_agent(damaged, device="cpu")


def test_a_newer_checkpoint_with_a_damaged_manifest_is_refused_not_passed_over(tmp_path):
    # TorchRL's rotation skips it silently: evaluation took the older model for the run's.
    _, new = _rotation(tmp_path / "run", 100, 200)
    (new / "manifest.json").unlink()
    with pytest.raises(
        CheckpointCorruptError, match=rf"{new.name} \(step 200\) is newer .* evaluate"
    ):
        find_checkpoint(tmp_path / "run")


def test_a_checkpoint_a_live_run_publishes_while_evaluation_looks_is_taken_not_refused(
    tmp_path, monkeypatch
):
    # The rotation is listed, then a live run publishes a newer, whole checkpoint: it is
    # read again before it could be called damaged.
    from torchrl.checkpoint import CheckpointRotation

    (old,) = _rotation(tmp_path / "run", 100)
    listed = CheckpointRotation.checkpoints

    def publishing(self):
        found = listed(self)
        newer = RunFolder(tmp_path / "run").checkpoints / "checkpoint-000000000300"
        if not newer.exists():
            shutil.copytree(SHIPPED, newer)
        return found

    monkeypatch.setattr(CheckpointRotation, "checkpoints", publishing)
    assert find_checkpoint(tmp_path / "run") == old  # the listing's newest, not refused


def test_evaluate_names_a_damaged_configuration_in_one_line(tmp_path, capsys):
    from pipelines import evaluate

    copy = tmp_path / "copy"
    shutil.copytree(SHIPPED, copy)
    (config,) = copy.glob("components/*-config/value.json")
    config.write_text("{\n")  # its checksum no longer matches
    with pytest.raises(SystemExit, match=r"evaluate: error: .*damaged: changed or truncated"):
        evaluate.main([str(copy), "--episodes", "1"])
    (copy / "checksums.json").unlink()  # unverifiable: the configuration is named
    with pytest.raises(SystemExit, match=r"evaluate: error: The checkpoint .* no readable conf"):
        evaluate.main([str(copy), "--episodes", "1"])
    for value in ("null", "[1, 2]"):  # JSON, but no configuration: not the defaults
        config.write_text(value)
        with pytest.raises(SystemExit, match=r"no readable configuration \(not a mapping"):
            evaluate.main([str(copy), "--episodes", "1"])
