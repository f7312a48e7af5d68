"""The Figure 3 pipelines end to end on the debug preset."""

from __future__ import annotations

import json
import re
import statistics
from dataclasses import replace

import pytest
from tensordict import TensorDict

from gradcem_torchrl import PlannerConfig, PointMassEnv, make_planner
from gradcem_torchrl.experiments.toy import ToyConfig, check_cells, run_cell
from pipelines import toy


@pytest.mark.parametrize("experiment", ["dims", "obstacles"])
@pytest.mark.parametrize("mode", ["open_loop", "mpc"])
def test_each_figure_pipeline_runs_end_to_end(tmp_path, experiment, mode):
    out = tmp_path / f"{experiment}-{mode}"
    document = toy.main(
        ["--preset", "debug", "--experiment", experiment, "--mode", mode, "--out", str(out)]
    )
    saved = json.loads((out / "results.json").read_text())
    assert saved == json.loads(json.dumps(document))
    x_values = [2, 3]
    assert saved["x_name"] == ("dims" if experiment == "dims" else "grid_size")
    assert set(saved["results"]) == {"cem", "grad", "gradcem"}
    for points in saved["results"].values():
        assert [p["x"] for p in points] == x_values
        for point in points:
            assert len(point["returns"]) == 3
            # The mean's standard error, from the sample standard deviation.
            assert point["sem"] == pytest.approx(statistics.stdev(point["returns"]) / 3**0.5)
            assert point["wall_time_s"] > 0
            assert all(r <= 0 for r in point["returns"])  # the reward is −‖p − 1‖²
    assert saved["config"]["mode"] == mode
    for image in ("reward.png", "trajectories.png"):
        assert (out / image).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_interrupted_experiment_goes_on_from_its_finished_cells(tmp_path, monkeypatch, capsys):
    from gradcem_torchrl.experiments import toy as experiments

    out = tmp_path / "fig"
    argv = ["--preset", "debug", "--experiment", "dims", "--out", str(out)]
    real = experiments.run_cell
    ran, killed = [], []

    def run_cell(config, name, x):
        if (name, x) == ("gradcem", 3) and not killed:  # killed while running the last cell
            killed.append(True)
            raise KeyboardInterrupt
        ran.append((name, x))
        return real(config, name, x)

    monkeypatch.setattr(experiments, "run_cell", run_cell)
    with pytest.raises(KeyboardInterrupt):
        toy.main(argv)
    assert len(list((out / "cells").glob("*.pt"))) == 5 and not (out / "results.json").exists()
    before = {path: path.read_bytes() for path in out.rglob("*") if path.is_file()}
    with pytest.raises(SystemExit, match=r"another experiment \(differs in: runs \(--runs\): 3 "):
        toy.main([*argv, "--runs", "4"])
    with pytest.raises(SystemExit, match=r"planner\.lr \(--lr\): 0\.1 here, 0\.3 asked"):
        toy.main([*argv, "--lr", "0.3"])
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file()} == before
    ran.clear()
    capsys.readouterr()
    resumed = toy.main(argv)
    assert ran == [("gradcem", 3)]  # only the cell it had not finished
    assert "5 of 6 cells were finished by an earlier, interrupted run" in capsys.readouterr().out
    assert not (out / "cells").exists()  # all in results.json: a run again is a new run
    monkeypatch.setattr(experiments, "run_cell", real)
    fresh = toy.main(["--preset", "debug", "--experiment", "dims", "--out", str(tmp_path / "b")])
    for name, points in fresh["results"].items():  # the resumed run is the uninterrupted one
        assert [p["returns"] for p in resumed["results"][name]] == [p["returns"] for p in points]
    ran.clear()
    monkeypatch.setattr(experiments, "run_cell", run_cell)
    toy.main(argv)
    assert len(ran) == 6  # a finished experiment run again runs again
    finished = (out / "results.json").read_bytes()
    with pytest.raises(SystemExit, match=r"finished experiment of another configuration .*runs"):
        toy.main([*argv, "--runs", "2"])  # would replace it and its figures
    assert (out / "results.json").read_bytes() == finished


def test_cells_of_another_version_or_unreadable_ones_are_refused(tmp_path, monkeypatch):
    from gradcem_torchrl.experiments import toy as experiments

    config = toy.PRESETS["debug"]
    folder = tmp_path / "fig"
    experiments.run_experiment(config, folder=folder)
    recorded = json.loads((folder / "cells" / "config.json").read_text())
    assert recorded["versions"]["torch"] and recorded["config"]["runs"] == config.runs
    monkeypatch.setattr(experiments, "_versions", lambda: {**recorded["versions"], "torch": "9"})
    with pytest.raises(experiments.ToyFolderError, match=r"computed by .* delete .*cells to run"):
        experiments.run_experiment(config, folder=folder)
    monkeypatch.undo()
    older = dict(recorded["config"])
    del older["planner"]["lr"], older["layout"]  # fields added since: their defaults
    (folder / "cells" / "config.json").write_text(json.dumps({**recorded, "config": older}))
    assert len(experiments.run_experiment(config, folder=folder)) == 6
    (folder / "cells" / "cem_2.pt").write_bytes(b"cut")
    with pytest.raises(experiments.ToyFolderError, match=r"cells/cem_2\.pt cannot be read"):
        experiments.run_experiment(config, folder=folder)
    (folder / "cells" / "cem_2.pt").write_bytes((folder / "cells" / "grad_2.pt").read_bytes())
    with pytest.raises(experiments.ToyFolderError, match="holds grad at 2, not cem at 2"):
        experiments.run_experiment(config, folder=folder)
    (folder / "cells" / "config.json").write_text("[1, 2]")
    with pytest.raises(experiments.ToyFolderError, match="cannot be read as a toy experiment"):
        experiments.run_experiment(config, folder=folder)


def test_cli_overrides_the_preset_without_touching_it():
    config, out = toy.parse_args(
        ["--preset", "debug", "--dims", "4", "7", "--runs", "2", "--lr", "0.3", "--out", "x"]
    )
    assert config.dims == (4, 7) and config.runs == 2 and config.planner.lr == 0.3
    assert str(out) == "x"
    assert toy.PRESETS["debug"].planner.lr == 0.1
    assert toy.PRESETS["paper"].runs == 50 and toy.PRESETS["paper"].dims == tuple(range(2, 21))


def test_reported_return_is_the_return_executed_in_the_environment():
    config = ToyConfig(
        dims=(3,),
        runs=4,
        planner=PlannerConfig(planning_horizon=50, num_candidates=10, top_k=2, optim_steps=3),
    )
    result = run_cell(config, "gradcem", 3)
    assert result.positions.shape == (4, 51, 3) and result.actions.shape == (4, 50, 3)
    # Replayed from the origin in a fresh env through its pure direct rollout (not the step
    # loop the cell ran), the executed actions earn the reported returns.
    env = PointMassEnv.single_obstacle(dims=3)
    assert env.horizon == 50
    start = env.reset(TensorDict(batch_size=[4]))
    assert bool((start["position"] == 0).all())
    replayed = env.rollout_returns(start, result.actions.unsqueeze(1)).squeeze(1)  # [runs]
    assert result.returns == pytest.approx(replayed.tolist(), abs=1e-5)
    # And the sparse reward is paid on the position after step H − 1.
    final = result.positions[:, -2]
    assert result.returns == pytest.approx((-((final - 1) ** 2).sum(-1)).tolist(), abs=1e-5)
    assert len(set(result.returns)) == 4  # four different runs, not one repeated


def test_bad_experiment_configs():
    with pytest.raises(ValueError, match="Unknown experiment"):
        ToyConfig(experiment="height")
    with pytest.raises(ValueError, match="runs must be positive"):
        ToyConfig(runs=0)
    with pytest.raises(ValueError, match="No dims values"):
        ToyConfig(dims=())
    with pytest.raises(SystemExit):
        toy.parse_args(["--experiment", "dims"])  # --out is required


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--dims", "2", "3", "2"], r"dims repeats 2: give each value once"),
        (["--planners", "cem", "cem"], r"planners repeats cem: give each value once"),
        (["--seed", str(2**64)], r"seed must be in \[0, 2\*\*64\), got 18446744073709551616"),
        (["--seed", "-1"], r"seed must be in \[0, 2\*\*64\), got -1"),
    ],
)
def test_cli_refuses_repeated_values_and_seeds_out_of_range_before_writing(
    tmp_path, capsys, flags, message
):
    # A repeated value would be run and reported twice; a seed out of range crashed in
    # torch.manual_seed after the folder was written, which then refused the corrected seed.
    out = tmp_path / "out"
    with pytest.raises(SystemExit):
        toy.main(["--preset", "debug", *flags, "--out", str(out)])
    assert re.search(message, capsys.readouterr().err)
    assert not out.exists()


def test_open_loop_refuses_a_planner_that_returns_no_plan_mpc_takes_it():
    budget = PlannerConfig(planning_horizon=5, num_candidates=6, top_k=2, optim_steps=1)
    config = ToyConfig(dims=(2,), runs=2, planners=("torchrl_cem",), planner=budget)
    with pytest.raises(ValueError, match=r"'torchrl_cem' \(CEMPlanner\) returns one action"):
        check_cells(config)
    check_cells(replace(config, mode="mpc"))
    assert len(run_cell(replace(config, mode="mpc"), "torchrl_cem", 2).returns) == 2
    with pytest.raises(ValueError, match=r"obstacle_seed must be in \[0, 2\*\*32\)"):
        ToyConfig(experiment="obstacles", layout="authors", obstacle_seed=2**32)  # NumPy's
    assert ToyConfig(experiment="obstacles", obstacle_seed=2**40, seed=2**40).seed == 2**40


def test_factory_builds_each_planner_and_rejects_unknown_names():
    env = PointMassEnv.single_obstacle(dims=2)
    names = {n: type(make_planner(PlannerConfig(name=n), env)).__name__ for n in ("cem", "grad")}
    assert names == {"cem": "CEMPlanner", "grad": "GradPlanner"}
    with pytest.raises(ValueError, match="Unknown planner"):
        make_planner(PlannerConfig(name="mppi"), env)


def test_mpc_warm_starts_unless_the_planner_says_not_to(monkeypatch):
    from gradcem_torchrl.experiments import toy as experiment

    built = []

    def recording(config, env):
        built.append(config.warm_start)
        return make_planner(config, env)

    monkeypatch.setattr(experiment, "make_planner", recording)
    budget = PlannerConfig(planning_horizon=5, num_candidates=6, top_k=2, optim_steps=1)
    for mode, warm_start in [("mpc", True), ("mpc", False), ("open_loop", True)]:
        config = ToyConfig(
            dims=(2,), runs=2, mode=mode, planner=replace(budget, warm_start=warm_start)
        )
        run_cell(config, "cem", 2)
    assert built == [True, False, False]  # open loop plans once per run: nothing to carry


def test_mpc_may_plan_over_fewer_steps_than_an_episode_has(monkeypatch):
    # The planner's horizon sets the env's length (dt, the reward's step) only by default.
    from gradcem_torchrl.experiments import toy as experiment

    budget = PlannerConfig(planning_horizon=5, num_candidates=6, top_k=2, optim_steps=1)
    envs = []
    monkeypatch.setattr(
        experiment,
        "make_planner",
        lambda config, env: envs.append(env) or make_planner(config, env),
    )
    config = ToyConfig(dims=(2,), runs=2, mode="mpc", planner=budget, episode_horizon=20)
    result = run_cell(config, "cem", 2)
    assert result.actions.shape == (2, 20, 2)
    assert envs[0].horizon == 20 and envs[0].dt == pytest.approx(2.5 / 20)
    assert ToyConfig(dims=(2,), planner=budget).horizon == 5  # by default, the planner's
    with pytest.raises(ValueError, match=r"open_loop executes its one plan whole"):
        ToyConfig(dims=(2,), planner=budget, episode_horizon=20)
    with pytest.raises(ValueError, match="episode_horizon must be positive"):
        ToyConfig(dims=(2,), mode="mpc", episode_horizon=0)
    parsed, _ = toy.parse_args(
        ["--preset", "debug", "--mode", "mpc", "--episode-horizon", "30", "--out", "x"]
    )
    assert parsed.horizon == 30 and parsed.planner.planning_horizon == 10
    with pytest.raises(SystemExit):
        toy.parse_args(["--preset", "debug", "--episode-horizon", "30", "--out", "x"])


def test_one_run_has_no_standard_error_and_its_results_are_standard_json():
    import torch

    from gradcem_torchrl.experiments.toy import CellResult

    one = CellResult("cem", 2, [-1.5], 0.1, torch.zeros(1, 3, 2), torch.zeros(1, 2, 2))
    summary = one.summary()
    assert summary["sem"] is None and summary["std"] == 0.0 and summary["mean"] == -1.5
    assert json.loads(json.dumps(summary, allow_nan=False)) == summary  # no NaN in the file
