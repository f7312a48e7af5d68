"""The training benchmark: its clock charges time to the right phase, and a real debug run's
phases add up to its wall time with one call counted per checkpoint and evaluation."""

from __future__ import annotations

import time

import pytest

from gradcem_torchrl.benchmarks.training import PHASES, PhaseClock, bench_config
from gradcem_torchrl.training import PRESETS
from pipelines import bench_training


def test_the_innermost_phase_is_charged_except_inside_an_absorbing_one():
    clock = PhaseClock()
    with clock.phase("update"):
        time.sleep(0.02)
        with clock.phase("plan"):
            time.sleep(0.03)
    with clock.phase("evaluate"):
        time.sleep(0.01)
        with clock.phase("plan"):  # evaluation's planning is evaluation's
            time.sleep(0.02)
    assert clock.calls == {"plan": 1, "update": 1, "record": 0, "checkpoint": 0, "evaluate": 1}
    assert 0.02 <= clock.seconds["update"] < 0.03 + 0.02  # its own time, not plan's
    assert clock.seconds["plan"] >= 0.03
    assert clock.seconds["evaluate"] >= 0.03
    assert clock.seconds["record"] == clock.seconds["checkpoint"] == 0.0


def test_timing_wraps_and_restores_the_methods():
    class Owner:
        def work(self, value):
            return 2 * value

    original = Owner.work
    clock = PhaseClock()
    with clock.timing([("plan", Owner, "work")]):
        assert Owner().work(3) == 6
    assert Owner.work is original and clock.calls["plan"] == 1


def test_a_debug_run_splits_its_wall_time_into_the_phases(tmp_path):
    rows = bench_training.main(["--presets", "debug", "--episodes", "3", "--out", str(tmp_path)])
    (row,) = rows
    assert row["episodes"] == 3 and row["evaluations"] == 1  # evaluated once, at the end
    assert all(row["seconds"][phase] > 0 for phase in PHASES)
    debug = PRESETS["debug"]
    assert row["calls"]["checkpoint"] == 3 // debug.checkpoint.every_episodes + 1  # + final
    assert row["calls"]["evaluate"] == 1
    assert row["updates"] == 3 * debug.optim.updates_per_iteration  # from the seed episode on
    table = (tmp_path / "table.md").read_text()
    assert table.splitlines()[2].startswith("| debug | 3 | 3 |")


def test_start_up_is_setup_and_the_loop_s_untimed_rest_is_env(tmp_path, monkeypatch):
    # On a fake clock that only building the agent (before the loop) and each collected
    # batch (in the loop, outside every timed call) move on: the env phase used to hold
    # the start-up too, as wall time less the timed phases.
    from types import SimpleNamespace

    from gradcem_torchrl.benchmarks import training as bench_module
    from gradcem_torchrl.training import run as training_run

    now = [0.0]
    monkeypatch.setattr(bench_module, "time", SimpleNamespace(perf_counter=lambda: now[0]))
    real_build = training_run.build_agent

    def slow_build(config):
        now[0] += 100.0
        return real_build(config)

    def on_batch(config, state):
        return lambda batch, state: now.__setitem__(0, now[0] + 10.0)

    monkeypatch.setattr(training_run, "build_agent", slow_build)
    monkeypatch.setattr(training_run, "_progress", on_batch)
    config = bench_config(PRESETS["debug"], episodes=3, seed_episodes=1)
    row = bench_module.measure_training(config, tmp_path / "run")
    batches = row["episodes"] // config.collect.episodes_per_iteration
    # One policy call a planned step, the collector's own call at construction left out.
    planned = (config.collect.total_episodes - config.collect.seed_episodes) * (
        config.env.resolved().max_episode_steps
    )
    assert row["calls"]["plan"] == planned
    assert row["seconds"]["setup"] == 100.0
    assert row["seconds"]["env"] == 10.0 * batches > 0
    assert row["wall_s"] == 100.0 + 10.0 * batches


def test_bad_benchmark_inputs_are_refused():
    with pytest.raises(SystemExit):
        bench_training.parse_args(["--episodes", "2", "--seed-episodes", "2"])
    config = bench_config(PRESETS["cpu"], episodes=4, seed_episodes=1)
    assert config.collect.total_episodes == 4 and config.eval.every_episodes == 4
    assert not config.log.tensorboard


def test_bench_checkpoint_saves_both_ways_and_the_runs_hold_only_the_steps_written():
    from gradcem_torchrl.benchmarks.timing import machine_info
    from pipelines import bench_checkpoint

    args = bench_checkpoint.parse_args(
        ["--preset", "debug", "--steps", "40", "1000", "--repeats", "1"]
    )
    result = bench_checkpoint.run(args)
    part, full = result["rows"]
    assert (part["steps"], full["steps"], full["capacity"]) == (40, 1000, 1000)
    # A part-filled buffer's checkpoint is smaller; a full one is the same either way.
    assert part["written_mb"] < part["torchrl_mb"]
    assert full["written_mb"] == pytest.approx(full["torchrl_mb"], rel=1e-3)
    assert part["size_ratio"] == pytest.approx(part["written_mb"] / part["torchrl_mb"])
    assert result["machine"]["torch_threads"] == 1
    text = bench_checkpoint.table(result)
    assert machine_info()["device_name"] in text
    assert "| 40 / 1000 |" in text and "| 1000 / 1000 |" in text


def test_bench_checkpoint_refuses_more_steps_than_the_capacity(capsys):
    from pipelines import bench_checkpoint

    with pytest.raises(SystemExit):
        bench_checkpoint.parse_args(["--preset", "debug", "--steps", "1001"])
    assert "--steps 1001 is past debug's capacity (1000)" in capsys.readouterr().err
