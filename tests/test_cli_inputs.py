"""Bad numbers on the command lines are argparse errors that name the flag."""

from __future__ import annotations

import pytest
import torch

from pipelines import (
    bench_collection,
    bench_control,
    bench_planners,
    evaluate,
    export,
    replay,
    toy,
)
from pipelines import train as train_cli


@pytest.mark.parametrize(
    ("main", "argv", "flag"),
    [
        (evaluate.parse_args, ["ckpt", "--episodes", "0"], "--episodes"),
        (evaluate.parse_args, ["ckpt", "--frames", "f.jpg"], "--frames f.jpg: choose a .png"),
        (bench_planners.parse_args, ["--out", "o", "--repeats", "0"], "--repeats"),
        (bench_planners.parse_args, ["--out", "o", "--batches", "0"], "--batches"),
        (
            bench_planners.parse_args,
            ["--out", "o", "--seed", str(2**64)],
            "expected a seed in [0, 2**31)",
        ),
        (
            bench_control.parse_args,
            ["ckpt", "--out", "o", "--seed", "-1"],
            "--seed: expected a seed",
        ),
        # were measured as "not run: refused by the pipeline", exiting 0
        (bench_collection.parse_args, ["--cases", "state single 0"], "WORKERS must be at least 1"),
        (bench_collection.parse_args, ["--cases", "state single 2"], "with one worker, not 2"),
        (bench_control.parse_args, ["ckpt", "--out", "o", "--episodes", "0"], "--episodes"),
        (bench_control.parse_args, ["ckpt", "--out", "o", "--specs", "cem@nope"], "nope"),
        (bench_control.parse_args, ["ckpt", "--out", "o", "--specs", "cem:colour=red"], "colour"),
        (toy.parse_args, ["--out", "o", "--planners", "torchrl_cem"], "--planners"),
        (toy.parse_args, ["--out", "o", "--runs", "0"], "--runs"),
        # recorded in results.json though never read
        (
            toy.parse_args,
            ["--out", "o", "--experiment", "obstacles", "--dims", "10"],
            "--dims applies to --experiment dims only",
        ),
        (toy.parse_args, ["--out", "o", "--layout", "authors"], "--layout applies to --experiment"),
        (toy.parse_args, ["--out", "o", "--dims", "2", "1"], "--dims: expected a dimension of"),
        # was a traceback once the latency part (minutes) had run
        (
            bench_planners.parse_args,
            ["--out", "o", "--toy-dims", "1"],
            "--toy-dims: expected a dimension of at least 2",
        ),
        (
            train_cli.parse_args,
            ["--run-dir", "r", "--no-record", "--record-frames"],
            "--record-frames records camera frames into the episode logs, which --no-record",
        ),
        (toy.parse_args, ["--out", "o", "--planning-horizon", "1"], "horizon must be >= 2"),
        (toy.parse_args, ["--out", "o", "--top-k", "2", "--num-candidates", "2"], "top_k (2)"),
        (
            toy.parse_args,
            ["--out", "o", "--experiment", "obstacles", "--num-obstacles", "0"],
            "grid_size must be >= 1",
        ),
        (train_cli.parse_args, ["--run-dir", "r", "--offline", "l", "--updates", "0"], "--updates"),
        (train_cli.parse_args, ["--run-dir", "r", "--updates", "5"], "--offline training only"),
        (train_cli.parse_args, ["--run-dir", "r", "--checkpoint-every", "5"], "--offline"),
        (
            train_cli.parse_args,
            ["--run-dir", "r", "--offline", "l", "--episodes", "9"],
            "--episodes applies to online training",
        ),
        (
            train_cli.parse_args,
            ["--run-dir", "r", "--offline", "l", "--updates-per-iteration", "50", "--workers", "2"],
            "--updates-per-iteration, --workers applies to online training only",
        ),
        (
            train_cli.parse_args,
            ["--run-dir", "r", "--offline", "l", "--no-record"],
            "--record/--no-record applies to online training only",
        ),
        (
            train_cli.parse_args,
            ["--run-dir", "r", "--task", "Foo-v0"],
            "not a registered Gymnasium id",
        ),
        (train_cli.parse_args, ["--run-dir", "r", "--gymnasium-kwarg", "x"], "NAME=VALUE"),
        (
            train_cli.parse_args,
            ["--run-dir", "r", "--gymnasium-kwarg", "a=[1]"],
            "a: a value is a bool, number, string or null",
        ),
    ],
)
def test_bad_numbers_and_names_are_named(main, argv, flag, capsys):
    with pytest.raises(SystemExit):
        main(argv)
    assert flag in capsys.readouterr().err


def test_evaluate_refuses_output_paths_it_could_not_write_before_any_episode(tmp_path, capsys):
    # The figures of a long evaluation used to be lost at the end, in a traceback.
    (tmp_path / "taken.json").mkdir()
    (tmp_path / "a-file").write_text("mine")
    for flags, message in [
        (["--json", str(tmp_path / "taken.json")], "taken.json is a folder, not a file"),
        (["--frames", str(tmp_path / "a-file" / "f.png")], "a-file is a file, not a folder"),
    ]:
        with pytest.raises(SystemExit):
            evaluate.parse_args(["ckpt", *flags])
        assert message in capsys.readouterr().err
    assert (tmp_path / "a-file").read_text() == "mine"


def test_output_paths_it_could_not_write_are_refused_before_reading_anything(tmp_path, capsys):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("kept")
    missing = str(tmp_path / "no-such-episode.mcap")  # refused before it is looked for
    for argv, message in (
        (["view", missing, "--out", str(tmp_path / "strip.jpg")], "choose a .png"),
        (["view", missing, "--out", f"{a_file}/strip.png"], "is a file, not a folder"),
        (["recover", missing, "--out", f"{a_file}/x.mcap"], "is a file, not a folder"),
    ):
        with pytest.raises(SystemExit):
            replay.main(argv)
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        export.main(["checkpoints/cartpole-swingup", f"{a_file}/sub"])
    assert "is a file, not a folder" in capsys.readouterr().err
    assert a_file.read_text() == "kept"


def test_replay_view_count_zero_is_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        replay.main(["view", str(tmp_path), "--count", "0", "--out", str(tmp_path / "a.png")])
    assert "--count" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--seed", "-1"], "seed must be an int >= 0, got -1"),
        (["--top-k", "500"], "top_k (500) must be smaller than num_candidates (200)"),
        (["--device", "cuda"], "this machine has no CUDA device"),
        (["--device", "banana"], "device 'banana' is not a device"),
    ],
)
def test_evaluate_refuses_impossible_flags_with_a_message(flags, message, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # on any machine
    with pytest.raises(SystemExit) as error:
        evaluate.main(["checkpoints/cartpole-swingup", "--episodes", "1", *flags])
    assert str(error.value).startswith("evaluate: error: ") and message in str(error.value)


def test_evaluate_warns_of_a_seed_whose_start_states_the_run_has_seen(capsys):
    # The shipped checkpoint's run has seed 0: its evaluation env was seeded 10000.
    evaluate.main(["checkpoints/cartpole-swingup", "--episodes", "1", "--seed", "10000"])
    assert "the episodes the run evaluated during training" in capsys.readouterr().err
    evaluate.main(["checkpoints/cartpole-swingup", "--episodes", "1", "--seed", "3"])
    assert "warning" not in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (
            ["--what", "latency", "--checkpoint", "x", "--runs", "3"],
            "--checkpoint, --runs: quality",
        ),
        (["--what", "quality", "--repeats", "2", "--no-memory"], "--repeats, --no-memory: latency"),
    ],
)
def test_bench_planners_refuses_the_flags_of_a_part_it_does_not_run(flags, message, capsys):
    # They used to be read by nobody, the run going on as if they had not been given.
    with pytest.raises(SystemExit):
        bench_planners.parse_args(["--out", "o", *flags])
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--planners", "foo"], "Unknown planner 'foo'"),
        (["--num-candidates", "1"], "top_k (2) must be smaller than num_candidates (1)"),
        # was a traceback after the whole latency run and the toy sweep
        (["--checkpoint", "no-such-run"], "--checkpoint: No such checkpoint or run folder"),
    ],
)
def test_bench_planners_refuses_a_planner_or_budget_before_measuring(tmp_path, flags, message):
    out = tmp_path / "bench"
    with pytest.raises(SystemExit) as error:
        bench_planners.main(["--preset", "quick", "--out", str(out), *flags])
    assert str(error.value).startswith("bench_planners: error: ") and message in str(error.value)
    assert not out.exists()  # nothing measured, nothing written


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["no-such-run"], "No such checkpoint or run folder: no-such-run"),
        # was found only when the spec's turn came, after the others' episodes
        (
            ["checkpoints/cartpole-swingup", "--specs", "cem", "gradcem:top_k=500"],
            "spec 'gradcem:top_k=500': top_k (500) must be smaller than num_candidates (200)",
        ),
    ],
)
def test_bench_control_refuses_a_checkpoint_or_spec_before_any_episode(tmp_path, argv, message):
    out = tmp_path / "control"
    with pytest.raises(SystemExit) as error:
        bench_control.main([*argv, "--out", str(out)])
    assert str(error.value).startswith("bench_control: error: ") and message in str(error.value)
    assert not out.exists()


@pytest.mark.parametrize(
    ("main", "argv"), [(bench_planners, ["--out", "o"]), (bench_control, ["ckpt", "--out", "o"])]
)
def test_benchmarks_refuse_a_device_torch_does_not_know_at_parse_time(main, argv, capsys):
    with pytest.raises(SystemExit):
        main.parse_args([*argv, "--device", "banana"])
    assert "device 'banana' is not a device" in capsys.readouterr().err


def test_bench_mcap_refuses_a_folder_with_files_before_writing(tmp_path):
    from pipelines import bench_mcap

    (tmp_path / "earlier.mcap").write_text("a previous run's")
    with pytest.raises(SystemExit, match="is not empty: give a new folder"):
        bench_mcap.main(["--steps", "2", "--episodes", "1", "--out", str(tmp_path)])
    assert [p.name for p in tmp_path.iterdir()] == ["earlier.mcap"]
