"""Bad numbers on the command lines are argparse errors that name the flag."""

from __future__ import annotations

import pytest

from pipelines import bench_control, bench_planners, evaluate, replay, toy


@pytest.mark.parametrize(
    ("main", "argv", "flag"),
    [
        (evaluate.parse_args, ["ckpt", "--episodes", "0"], "--episodes"),
        (bench_planners.parse_args, ["--out", "o", "--repeats", "0"], "--repeats"),
        (bench_planners.parse_args, ["--out", "o", "--batches", "0"], "--batches"),
        (bench_control.parse_args, ["ckpt", "--out", "o", "--episodes", "0"], "--episodes"),
        (bench_control.parse_args, ["ckpt", "--out", "o", "--specs", "cem@nope"], "nope"),
        (bench_control.parse_args, ["ckpt", "--out", "o", "--specs", "cem:colour=red"], "colour"),
        (toy.parse_args, ["--out", "o", "--planners", "torchrl_cem"], "--planners"),
        (toy.parse_args, ["--out", "o", "--seeds", "0"], "--seeds"),
    ],
)
def test_bad_numbers_and_names_are_named(main, argv, flag, capsys):
    with pytest.raises(SystemExit):
        main(argv)
    assert flag in capsys.readouterr().err


def test_replay_view_count_zero_is_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        replay.main(["view", str(tmp_path), "--count", "0", "--out", str(tmp_path / "a.png")])
    assert "--count" in capsys.readouterr().err
