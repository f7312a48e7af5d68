"""Run folders a user leaves behind: killed before a checkpoint, renamed, resumed with other
flags, or not a run folder at all."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pytest
from killing import run_until_killed_after_checkpoint

from gradcem_torchrl.training import PRESETS, train
from gradcem_torchrl.training.layout import RunFolder
from pipelines import train as train_cli

DEBUG = PRESETS["debug"]


def _episodes(root, suffix=".mcap"):
    """Episode file names under every run subfolder of ``root/episodes``."""
    return sorted(p.name for p in (root / "episodes").glob(f"*/*{suffix}"))


@pytest.mark.parametrize("killed", ["before", "while hashing"])
def test_a_run_killed_before_its_first_checkpoint_resumes_afresh_and_keeps_its_files(
    tmp_path, killed
):
    run = tmp_path / "run"
    train(DEBUG, run)
    if killed == "before":
        shutil.rmtree(run / "checkpoints")
    else:  # its first checkpoint written, its checksums not: none to resume from
        for checkpoint in sorted((run / "checkpoints").iterdir())[1:]:
            shutil.rmtree(checkpoint)
        (next((run / "checkpoints").iterdir()) / "checksums.json").unlink()
    old_losses = (run / "logs" / "scalars" / "train" / "loss.csv").read_text()
    with pytest.raises(FileExistsError, match="already holds a training run"):
        train(DEBUG, run)
    with pytest.warns(UserWarning, match="no complete checkpoint yet .* starting it afresh"):
        resumed = train(DEBUG, run, resume=True)
    assert resumed.state.episodes == 4 and resumed.state.updates == 9
    assert all((c / "checksums.json").is_file() for c in (run / "checkpoints").iterdir())
    # The killed session's replay storage is gone: only this session's is left.
    assert len(list(RunFolder(run).buffers.glob("session-*"))) == 1
    # The new session's episodes are numbered from 0; the old ones are kept aside.
    assert _episodes(run) == [f"episode_{i:06d}.mcap" for i in range(4)] + [
        "eval_000000.mcap",
        "eval_000001.mcap",
    ]
    assert len(_episodes(run, ".after-checkpoint")) == 6
    losses = run / "logs" / "scalars" / "train" / "loss.csv"
    assert len(losses.read_text().splitlines()) == 9  # this session's rows only
    aside = losses.with_name("loss.csv.after-checkpoint").read_text()
    assert aside == old_losses


def test_resume_without_a_run_is_still_an_error(tmp_path):
    (tmp_path / "typo").mkdir()
    with pytest.raises(FileNotFoundError, match="No checkpoint to resume from"):
        train(DEBUG, tmp_path / "typo", resume=True)


def test_a_fresh_run_numbers_its_episodes_from_zero_after_a_dead_runs_leftovers(tmp_path):
    leftover = tmp_path / "run" / "episodes" / "died" / "episode_000000.mcap.part"
    leftover.parent.mkdir(parents=True)
    leftover.write_bytes(b"partial")
    train(DEBUG, tmp_path / "run")
    assert _episodes(tmp_path / "run")[:4] == [f"episode_{i:06d}.mcap" for i in range(4)]
    moved = leftover.with_name(leftover.name + ".after-checkpoint")
    assert moved.read_bytes() == b"partial"


def test_a_renamed_run_rewinds_the_files_under_its_old_name(tmp_path, monkeypatch):
    run_until_killed_after_checkpoint(
        monkeypatch, lambda: train(DEBUG, tmp_path / "old"), episodes=2
    )
    # Episode 2's checkpoint was written; the kill came before episode 3 and the rest.
    run = tmp_path / "new"
    (tmp_path / "old").rename(run)
    (run / "episodes" / "old" / "episode_000002.mcap").write_bytes(b"written after it")
    assert sorted((run / "checkpoints").iterdir())[-1].name == "checkpoint-000000000040"
    train(DEBUG, run, resume=True)
    # The killed session's replay storage is superseded by the checkpoint: only one is left.
    assert len(list(RunFolder(run).buffers.glob("session-*"))) == 1
    kept = sorted(p.relative_to(run / "episodes").as_posix() for p in run.glob("episodes/*/ep*"))
    assert [name for name in kept if name.endswith(".mcap")] == [
        "new/episode_000002.mcap",
        "new/episode_000003.mcap",
        "old/episode_000000.mcap",
        "old/episode_000001.mcap",
    ]
    assert "old/episode_000002.mcap.after-checkpoint" in kept


def test_resuming_with_episodes_left_that_fill_no_whole_batch_is_refused(tmp_path):
    run = tmp_path / "run"
    three = dataclasses.replace(DEBUG, collect=dataclasses.replace(DEBUG.collect, total_episodes=3))
    train(three, run)
    collect = dataclasses.replace(DEBUG.collect, total_episodes=6, episodes_per_iteration=2)
    with pytest.raises(ValueError, match="collected 3 episodes, not a multiple of the 2"):
        train(dataclasses.replace(DEBUG, collect=collect), run, resume=True)
    collect = dataclasses.replace(collect, episodes_per_iteration=3)
    assert train(dataclasses.replace(DEBUG, collect=collect), run, resume=True).state.episodes == 6


def test_training_into_a_checkpoint_is_refused(tmp_path):
    run = tmp_path / "run"
    train(DEBUG, run)
    checkpoint = sorted(RunFolder(run).checkpoints.iterdir())[-1]
    with pytest.raises(FileExistsError, match="is a checkpoint, not a run folder"):
        train(DEBUG, checkpoint)
    assert not (checkpoint / ".lock").exists()  # refused before the lock: nothing written
    # The checkpoints folder (a rotation) is no run folder either.
    with pytest.raises(FileExistsError, match=r"holds checkpoints \(a run's checkpoints folder"):
        train(DEBUG, RunFolder(run).checkpoints)
    # A run folder holding a checkpoint under another name (an export) is still one.
    shutil.copytree(checkpoint, run / "exported")
    RunFolder(run).refuse_unless_free(resume=True)
    shutil.copytree(checkpoint, tmp_path / "other" / checkpoint.name)  # a rotation, no run
    with pytest.raises(FileExistsError, match=r"holds checkpoints"):
        RunFolder(tmp_path / "other").refuse_unless_free(resume=True)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match=r"No checkpoint to resume from: .* holds no run"):
        train(DEBUG, empty, resume=True)
    assert list(empty.iterdir()) == []


def test_the_cli_resumes_with_the_runs_own_flags_not_the_presets(tmp_path, capsys):
    run = str(tmp_path / "run")
    train_cli.main(["--preset", "debug", "--run-dir", run, "--planner", "cem", "--episodes", "3"])
    train_cli.main(["--run-dir", run, "--resume", "--episodes", "4"])
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["planner"]["name"] == "cem" and config["collect"]["total_episodes"] == 4
    with pytest.raises(SystemExit, match=r"--preset cpu differs from the run .* in: env, model"):
        train_cli.main(["--preset", "cpu", "--run-dir", run, "--resume", "--episodes", "5"])
    train_cli.main(["--preset", "debug", "--run-dir", run, "--resume", "--episodes", "5"])
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["planner"]["name"] == "cem" and config["collect"]["total_episodes"] == 5


def test_offline_training_keeps_to_a_folder_of_its_own_and_logs_by_updates(tmp_path):
    from gradcem_torchrl.training.offline import train_offline

    online = tmp_path / "online"
    three = dataclasses.replace(DEBUG, collect=dataclasses.replace(DEBUG.collect, total_episodes=3))
    train(three, online)
    logs, before = online / "episodes", sorted(p.name for p in online.rglob("*"))
    with pytest.raises(FileExistsError, match="already holds a training run"):
        train_offline(DEBUG, logs, online, updates=4)
    with pytest.raises(ValueError, match="holds an online run"):
        train_offline(DEBUG, logs, online, updates=4, resume=True)
    assert sorted(p.name for p in online.rglob("*")) == before  # nothing written there
    offline = tmp_path / "offline"
    train_offline(DEBUG, logs, offline, updates=4, checkpoint_every=2)
    steps = [
        line.split(",")[0]
        for line in (offline / "logs" / "scalars" / "train" / "loss.csv").read_text().splitlines()
    ]
    assert steps == ["1", "2", "3", "4"]  # DEBUG logs every update, at its update count
    # Killed after the checkpoint at 2 (the one at 4 never written): no row twice.
    shutil.rmtree(offline / "checkpoints" / "checkpoint-000000000004")
    train_offline(DEBUG, logs, offline, updates=4, checkpoint_every=2, resume=True)
    loss = (offline / "logs" / "scalars" / "train" / "loss.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in loss] == steps
    with pytest.raises(FileExistsError, match="already holds a training run"):
        train_offline(DEBUG, logs, offline, updates=6)
    with pytest.raises(ValueError, match="holds an offline training run"):
        train(DEBUG, offline, resume=True)
    # The CLI resumes it with its own configuration: no --preset needed (the default, cpu,
    # is another model).
    train_cli.main(
        ["--run-dir", str(offline), "--offline", str(logs), "--updates", "6", "--resume"]
    )
    assert len((offline / "logs" / "scalars" / "train" / "loss.csv").read_text().splitlines()) == 6


def test_an_offline_run_stopped_before_its_first_checkpoint_resumes_afresh(tmp_path):
    from gradcem_torchrl.training.offline import train_offline

    three = dataclasses.replace(DEBUG, collect=dataclasses.replace(DEBUG.collect, total_episodes=3))
    train(three, tmp_path / "online")
    offline = tmp_path / "offline"
    offline.mkdir()
    (offline / "config.json").write_text(DEBUG.to_json())  # as a run killed at start-up
    with pytest.warns(UserWarning, match="no complete checkpoint yet .* starting it afresh"):
        trainer = train_offline(
            DEBUG, tmp_path / "online" / "episodes", offline, updates=2, resume=True
        )
    assert trainer.state.updates == 2
    with pytest.raises(FileNotFoundError, match="No checkpoint to resume from"):
        train_offline(
            DEBUG, tmp_path / "online" / "episodes", tmp_path / "nothing", updates=2, resume=True
        )


def test_the_cli_resumes_a_run_stopped_before_its_first_checkpoint_with_its_config(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    own = dataclasses.replace(DEBUG, env=dataclasses.replace(DEBUG.env, task="pendulum"), seed=5)
    (run / "config.json").write_text(own.to_json())
    args = train_cli.parse_args(["--run-dir", str(run), "--resume"])
    assert train_cli.resolve_config(args) == own  # not the cpu preset
    args = train_cli.parse_args(["--run-dir", str(run), "--resume", "--seed", "6"])
    assert train_cli.resolve_config(args) == dataclasses.replace(own, seed=6)
    (run / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"cannot be read .* give --preset and the run's flags"):
        train_cli.resolve_config(args)
    # As the message says: with --preset, the run (no checkpoint) starts afresh from it.
    args = train_cli.parse_args(["--run-dir", str(run), "--resume", "--preset", "debug"])
    assert train_cli.resolve_config(args) == DEBUG


def test_the_cli_says_in_one_line_why_a_run_cannot_start(tmp_path, monkeypatch):
    a_file = tmp_path / "a-file"
    a_file.write_text("notes")
    debug = ["--preset", "debug", "--run-dir"]
    cases = [
        ([*debug, str(a_file)], "is a file, not a run folder"),
        ([*debug, str(tmp_path / "new"), "--device", "banana"], "device 'banana' is not a device"),
        ([*debug, str(tmp_path / "missing"), "--resume"], "missing does not exist"),
        (
            [*debug, str(tmp_path / "new"), "--task", "Hopper-v5", "--gymnasium-kwarg", "x=1"],
            r"Hopper-v5 does not take the gymnasium kwargs \{'x': 1\}",
        ),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit, match=message) as stopped:
            train_cli.main(argv)
        assert str(stopped.value).startswith("train: error: ")
    assert a_file.read_text() == "notes"
    assert not (tmp_path / "new").exists() and not (tmp_path / "missing").exists()
    # An error from inside the training loop is no refusal: its traceback is kept.
    from gradcem_torchrl.training.loop import Trainer

    def update(self, count):
        if count:  # after the seed episodes, logged for the offline run below
            raise ValueError("diverged")

    monkeypatch.setattr(Trainer, "update", update)
    with pytest.raises(ValueError, match="diverged"):
        train_cli.main([*debug, str(tmp_path / "run")])
    monkeypatch.undo()
    # Offline, the loop is the updates themselves.
    from gradcem_torchrl.world_model import PlaNetLoss

    def loss(self, batch):
        raise ValueError("bad batch")

    monkeypatch.setattr(PlaNetLoss, "forward", loss)
    offline = [*debug, str(tmp_path / "offline"), "--offline"]
    with pytest.raises(SystemExit, match="no such file or folder"):
        train_cli.main([*offline, str(tmp_path / "no-logs"), "--updates", "2"])
    assert not (tmp_path / "offline").exists()
    with pytest.raises(ValueError, match="bad batch"):
        train_cli.main([*offline, str(tmp_path / "run" / "episodes"), "--updates", "2"])


def test_offline_logs_of_another_observation_or_task_are_named(tmp_path):
    from gradcem_torchrl.training.offline import train_offline

    three = dataclasses.replace(DEBUG, collect=dataclasses.replace(DEBUG.collect, total_episodes=3))
    train(three, tmp_path / "online")
    logs = tmp_path / "online" / "episodes"
    pixels = dataclasses.replace(DEBUG, env=dataclasses.replace(DEBUG.env, from_pixels=True))
    with pytest.raises(KeyError, match=r"no \('next', 'pixels'\) entry"):
        train_offline(pixels, logs, tmp_path / "new" / "deep" / "pixels", updates=2)
    assert not (tmp_path / "new").exists()  # refused once converted: nothing is left
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "notes.txt").write_text("mine")
    with pytest.raises(KeyError, match=r"no \('next', 'pixels'\) entry"):
        train_offline(pixels, logs, tmp_path / "kept", updates=2)
    kept = sorted(p.name for p in (tmp_path / "kept").iterdir())
    assert kept == [".lock", "notes.txt"]  # the user's file kept, the conversion taken away
    reacher = dataclasses.replace(DEBUG, env=dataclasses.replace(DEBUG.env, task="reacher-easy"))
    with pytest.raises(ValueError, match=r"recorded on cartpole-swingup \(dmc\); this run trains"):
        train_offline(reacher, logs, tmp_path / "reacher", updates=2)
    # 20-step episodes, 32-step sequences: named, not TorchRL's sampler failing mid-loop.
    with pytest.raises(ValueError, match=r"at most 20 steps long, .*sequence_length 32\)"):
        train_offline(PRESETS["cpu"], logs, tmp_path / "short", updates=2)
    assert not (tmp_path / "short").exists()


def test_a_refused_offline_run_takes_away_only_what_it_made(tmp_path, monkeypatch):
    from gradcem_torchrl.training import offline

    three = dataclasses.replace(DEBUG, collect=dataclasses.replace(DEBUG.collect, total_episodes=3))
    train(three, tmp_path / "online")
    logs, sweep = tmp_path / "online" / "episodes", tmp_path / "sweep"

    def refused(*args):
        raise ValueError("refused")

    def refused_beside_a_sibling(*args):
        (sweep / "sibling").mkdir()  # another session's run, started during the conversion
        refused()

    with monkeypatch.context() as patch:
        patch.setattr(offline, "_check_logs_fit", refused_beside_a_sibling)
        with pytest.raises(ValueError, match="refused"):
            offline.train_offline(DEBUG, logs, sweep / "run", updates=2)
    assert [p.name for p in sweep.iterdir()] == ["sibling"]  # its run gone, the sibling kept
    # "a/../b" is b: nothing is left of either.
    with pytest.raises(KeyError, match=r"no \('next', 'pixels'\) entry"):
        pixels = dataclasses.replace(DEBUG, env=dataclasses.replace(DEBUG.env, from_pixels=True))
        offline.train_offline(pixels, logs, tmp_path / "a" / ".." / "b", updates=2)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    # A refused resume leaves the run's configuration as it was.
    run = tmp_path / "offline"
    offline.train_offline(DEBUG, logs, run, updates=2)
    saved = (run / "config.json").read_text()
    log = dataclasses.replace(DEBUG.log, every_updates=7)
    with monkeypatch.context() as patch:
        patch.setattr(offline, "_check_logs_fit", refused)
        with pytest.raises(ValueError, match="refused"):
            offline.train_offline(
                dataclasses.replace(DEBUG, log=log), logs, run, updates=4, resume=True
            )
    assert (run / "config.json").read_text() == saved


def test_an_offline_run_killed_while_converting_its_logs_resumes_afresh(tmp_path, monkeypatch):
    from gradcem_torchrl.training import offline

    three = dataclasses.replace(DEBUG, collect=dataclasses.replace(DEBUG.collect, total_episodes=3))
    train(three, tmp_path / "online")
    logs, run = tmp_path / "online" / "episodes", tmp_path / "offline"

    def killed(*args):
        raise KeyboardInterrupt  # as a kill: no refusal's cleanup

    with monkeypatch.context() as patch:
        patch.setattr(offline, "_check_logs_fit", killed)
        with pytest.raises(KeyboardInterrupt):
            offline.train_offline(DEBUG, logs, run, updates=2)
    assert (run / "config.json").exists()  # a run to resume, though it has no checkpoint
    with pytest.warns(UserWarning, match="no complete checkpoint yet .* starting it afresh"):
        trainer = offline.train_offline(DEBUG, logs, run, updates=2, resume=True)
    assert trainer.state.updates == 2


def test_a_run_whose_checkpoints_hold_no_buffer_is_refused_on_resume(tmp_path):
    run = tmp_path / "run"
    checkpoint = dataclasses.replace(DEBUG.checkpoint, include_buffer=False)
    three = dataclasses.replace(
        DEBUG,
        collect=dataclasses.replace(DEBUG.collect, total_episodes=3),
        checkpoint=checkpoint,
    )
    train(three, run)
    before = sorted(str(p) for p in run.rglob("*"))
    more = dataclasses.replace(three, collect=DEBUG.collect)
    with pytest.raises(ValueError, match="holds no replay buffer"):
        train(more, run, resume=True)
    # What the checkpoint holds decides, not the session's setting.
    with pytest.raises(ValueError, match="holds no replay buffer"):
        train(dataclasses.replace(more, checkpoint=DEBUG.checkpoint), run, resume=True)
    assert sorted(str(p) for p in run.rglob("*") if "session-" not in str(p)) == [
        p for p in before if "session-" not in p
    ]


def test_offline_resume_refuses_other_logs_than_those_it_converted(tmp_path):
    from gradcem_torchrl.training.offline import train_offline

    three = dataclasses.replace(DEBUG, collect=dataclasses.replace(DEBUG.collect, total_episodes=3))
    for name in ("a", "b"):
        train(dataclasses.replace(three, seed=len(name) + ord(name)), tmp_path / name)
    offline = tmp_path / "offline"
    train_offline(DEBUG, tmp_path / "a" / "episodes", offline, updates=2)
    with pytest.raises(ValueError, match="holds a conversion of other episode files") as error:
        train_offline(DEBUG, tmp_path / "b" / "episodes", offline, updates=4, resume=True)
    # The way on that offline training can take (it always converts into RUN/buffer):
    b_logs, buffer = tmp_path / "b" / "episodes", offline / "buffer"
    assert f"replay convert {b_logs} --out {buffer} --overwrite" in str(error.value)
    more = train_offline(DEBUG, tmp_path / "a" / "episodes", offline, updates=4, resume=True)
    assert more.state.updates == 4


def test_a_second_session_in_a_run_folder_is_refused_and_changes_nothing(tmp_path, capsys):
    from gradcem_torchrl.training.layout import RunFolderBusyError
    from gradcem_torchrl.training.offline import train_offline

    run = tmp_path / "run"
    leftover = run / "episodes" / "run" / "episode_000000.mcap"
    leftover.parent.mkdir(parents=True)
    leftover.write_bytes(b"the live session's episode")
    (run / "config.json").write_text(DEBUG.to_json())
    before = sorted((str(p), p.read_bytes()) for p in run.rglob("*") if p.is_file())
    with RunFolder(run).lock():  # the live session
        for start in (
            lambda: train(DEBUG, run, resume=True),
            lambda: train(DEBUG, run),
            lambda: train_offline(DEBUG, leftover.parent, run, updates=2, resume=True),
        ):
            with pytest.raises(RunFolderBusyError, match=r"in use by another training session"):
                start()
        with pytest.raises(SystemExit, match=r"train: error: .* in use by another training"):
            train_cli.main(["--run-dir", str(run), "--resume"])
        after = sorted((str(p), p.read_bytes()) for p in run.rglob("*") if p.is_file())
    assert [a for a in after if not a[0].endswith(".lock")] == before
    # Once the live session ends, the folder is free again (a lock held by a process that
    # died is released with it).
    with RunFolder(run).lock() as lock:
        assert lock.folder.lock_file.read_text().strip().isdigit()
