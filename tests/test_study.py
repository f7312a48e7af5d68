"""The study pipeline: cell bookkeeping, aggregation and t-tests, the table, the debug grid."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil
import warnings
from pathlib import Path

import pytest
from killing import run_until_killed_after_checkpoint

from gradcem_torchrl.study import cells as cells_module
from gradcem_torchrl.study.aggregate import (
    PlannerSummary,
    StudyResults,
    compare,
    load_results,
    marks_of,
    study_table,
    summarize,
)
from gradcem_torchrl.study.cells import (
    CellPaths,
    LegacyCurveWarning,
    cell_status,
    finished_curve,
    read_log,
    run_cell,
)
from gradcem_torchrl.study.curves import (
    Curve,
    CurvePoint,
    ResultFileError,
    read_cross,
    read_curve,
    write_cross,
    write_curve,
)
from gradcem_torchrl.study.grid import GRIDS
from pipelines import study as study_cli

DEBUG = GRIDS["debug"]
CELL = DEBUG.cell("cartpole-swingup/cem/seed-0")


@pytest.fixture(scope="module")
def debug_study(tmp_path_factory):
    """The debug grid run once end to end through the command line, one process."""
    root = tmp_path_factory.mktemp("study")
    out, runs = root / "out", root / "runs"
    table = study_cli.main(
        ["--grid", "debug", "--jobs", "1", "--out", str(out), "--runs", str(runs)]
    )
    return out, runs, table


def count_trainings(monkeypatch) -> list[dict]:
    """Counts the calls of ``train`` made by the cells (still training)."""
    calls: list[dict] = []
    real = cells_module.train

    def counting(config, run_dir, **kwargs):
        calls.append({"run_dir": run_dir, **kwargs})
        return real(config, run_dir, **kwargs)

    monkeypatch.setattr(cells_module, "train", counting)
    return calls


def test_debug_grid_end_to_end(debug_study):
    out, runs, table = debug_study
    budget = DEBUG.budget("cartpole-swingup")
    for cell in DEBUG.cells():
        paths = CellPaths(cell, out, runs)
        curve = read_curve(paths.curve)
        assert [p.env_steps for p in curve.points] == [40, 80]  # 20-step episodes
        assert [p.episodes for p in curve.points] == [2, 4]
        assert len(curve.points) == budget.evaluations
        assert all(p.planning_ms > 0 for p in curve.points)
        walls = curve.column("wall_s")
        assert 0 < walls[0] <= walls[1]
        returns = [value for _, value in read_log(paths.run_dir, "collect/episode_return")]
        assert curve.random_return == pytest.approx(sum(returns[:2]) / 2, rel=1e-5)
        assert curve.points[-1].train_return == pytest.approx(returns[-1], rel=1e-5)
        evals = [value for _, value in read_log(paths.run_dir, "eval/return_mean")]
        assert curve.column("eval_return") == pytest.approx(evals, rel=1e-5)
        assert paths.cross.exists() and curve.cell["planner"] == cell.planner
    assert (out / "table.md").read_text() == table
    row = next(line for line in table.splitlines() if line.startswith("| cartpole-swingup | 80"))
    assert row.count("(n=2)") == 4 and "not run" not in table
    for figure in ("summary.png", "cartpole-swingup.png"):
        assert (out / figure).stat().st_size > 1000


def test_a_finished_cell_is_skipped(debug_study, monkeypatch):
    out, runs, table = debug_study
    calls = count_trainings(monkeypatch)
    before = {p: p.read_bytes() for p in out.rglob("*.csv")}
    again = study_cli.main(
        ["--grid", "debug", "--jobs", "1", "--out", str(out), "--runs", str(runs)]
    )
    assert calls == [] and again == table
    assert {p: p.read_bytes() for p in out.rglob("*.csv")} == before
    curve, finished = run_cell(CellPaths(CELL, out, runs))
    assert finished and calls == [] and curve == read_curve(CellPaths(CELL, out, runs).curve)


def kill_after_checkpoint(monkeypatch, paths: CellPaths, episodes: int) -> None:
    """Runs the cell and dies right after its checkpoint at ``episodes``."""
    run_until_killed_after_checkpoint(monkeypatch, lambda: run_cell(paths), episodes=episodes)


def test_an_interrupted_cell_resumes_from_its_checkpoint(debug_study, tmp_path, monkeypatch):
    out, runs, _ = debug_study
    paths = CellPaths(CELL, tmp_path / "out", tmp_path / "runs")
    kill_after_checkpoint(monkeypatch, paths, episodes=2)
    assert not paths.curve.exists() and cell_status(paths) == "interrupted"
    calls = count_trainings(monkeypatch)
    curve, finished = run_cell(paths)
    assert not finished and [call["resume"] for call in calls] == [True]
    uninterrupted = read_curve(CellPaths(CELL, out, runs).curve)
    assert len(curve.points) == len(uninterrupted.points)
    assert curve.column("env_steps") == uninterrupted.column("env_steps")
    assert curve.column("episodes") == uninterrupted.column("episodes")
    # The resume is exact, and the wall clock counts the killed session too.
    assert curve.column("eval_return") == pytest.approx(uninterrupted.column("eval_return"))
    killed = json.loads((paths.run_dir / "study-clock.json").read_text())["sessions"][0]
    assert curve.points[0].wall_s > killed > 0
    assert cell_status(paths) == "finished" and paths.cross.exists()


def test_a_cell_killed_before_its_last_updates_finishes_them(debug_study, tmp_path, monkeypatch):
    from gradcem_torchrl.study.cells import model_record

    paths = CellPaths(CELL, tmp_path / "out", tmp_path / "runs")
    kill_after_checkpoint(monkeypatch, paths, episodes=4)  # the last episode's checkpoint
    assert cell_status(paths) == "interrupted" and not paths.curve.exists()
    curve, was_finished = run_cell(paths)
    assert not was_finished and len(curve.points) == CELL.grid.budget(CELL.task).evaluations
    assert cell_status(paths) == "finished"
    # The owed updates were made: the uninterrupted run's count, and its last evaluation.
    out, runs, _ = debug_study
    assert model_record(CELL.config(), paths.run_dir)["updates"] == 9
    uninterrupted = read_curve(CellPaths(CELL, out, runs).curve)
    assert curve.points[-1].eval_return == pytest.approx(uninterrupted.points[-1].eval_return)


CORRUPTIONS = {
    "garbage": (lambda text: "not a curve\n", r"not a curve file"),
    "header": (lambda text: text.replace("wall_s", "wall"), r"wrong column line"),
    "field": (lambda text: text.replace("\n40,2,", "\n40,"), r"has 5 fields, expected 6"),
    "number": (lambda text: re.sub(r"\n40,2,[^,]+", "\n40,2,abc", text), r"not a number"),
    "infinite": (lambda text: re.sub(r"\n40,2,[^,]+", "\n40,2,inf", text), r"not a finite"),
    "marker": (lambda text: text.rsplit("# complete", 1)[0], r"no completion marker"),
    "config": (lambda text: text.replace('"episodes": 4', '"episodes": 6'), r"episodes differ"),
    "order": (lambda text: text.replace("\n40,2,", "\n80,2,"), r"line 7: .* training order"),
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_a_corrupt_curve_file_is_an_error_naming_it(debug_study, tmp_path, monkeypatch, kind):
    out, runs, _ = debug_study
    shutil.copytree(out, tmp_path / "out")
    paths = CellPaths(CELL, tmp_path / "out", runs)
    corrupt, problem = CORRUPTIONS[kind]
    paths.curve.write_text(corrupt(paths.curve.read_text()))
    text = paths.curve.read_text()
    calls = count_trainings(monkeypatch)
    for attempt in (lambda: cell_status(paths), lambda: run_cell(paths)):
        with pytest.raises(ResultFileError, match=re.escape(str(paths.curve))) as error:
            attempt()
        assert re.search(problem, error.value.problem)
    argv = ["--grid", "debug", "--jobs", "1", "--out", str(paths.results), "--runs", str(runs)]
    with pytest.raises(SystemExit, match=re.escape(str(paths.curve))):
        study_cli.main(argv)
    assert calls == [] and paths.curve.read_text() == text  # neither recomputed nor rewritten


def _changed_preset(monkeypatch, name: str = "debug") -> None:
    """The grid's preset with settings the curve header's summary does not show."""
    from gradcem_torchrl.training import presets

    preset = presets.PRESETS[name]
    changed = dataclasses.replace(
        preset,
        optim=dataclasses.replace(preset.optim, lr=0.5),
        replay=dataclasses.replace(preset.replay, batch_sequences=1),
        model=dataclasses.replace(preset.model, free_nats=0.0),
    )
    monkeypatch.setitem(presets.PRESETS, name, changed)


def test_a_finished_cell_of_another_training_configuration_is_refused(debug_study, monkeypatch):
    # The header's summary (budget, model sizes, planner) used to be all that was compared:
    # curves trained with another learning rate or batch counted as finished cells.
    out, runs, _ = debug_study
    paths = CellPaths(CELL, out, runs)
    assert cell_status(paths) == "finished"
    _changed_preset(monkeypatch, DEBUG.preset)
    with pytest.raises(ResultFileError, match=re.escape(str(paths.curve))) as error:
        cell_status(paths)
    assert re.search(
        r"training\.model\.free_nats, training\.optim\.lr, "
        r"training\.replay\.batch_sequences differ",
        error.value.problem,
    )
    with pytest.raises(ResultFileError, match=r"training\.optim\.lr"):
        load_results(DEBUG, out, runs)


def _without_training(path) -> None:
    """Rewrites a curve file's header as it was before it recorded the training sections."""
    lines = path.read_text().splitlines(keepends=True)
    config = json.loads(lines[2].removeprefix("# config: "))
    del config["training"]
    lines[2] = f"# config: {json.dumps(config, sort_keys=True)}\n"
    path.write_text("".join(lines))


def test_an_older_curve_is_checked_against_its_run_folders_config(
    debug_study, tmp_path, monkeypatch
):
    out, runs, _ = debug_study
    shutil.copytree(out, tmp_path / "out")
    paths = CellPaths(CELL, tmp_path / "out", runs)
    _without_training(paths.curve)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its run folder says what it trained with: no warning
        assert cell_status(paths) == "finished"
    without_runs = CellPaths(CELL, tmp_path / "out", tmp_path / "no-runs")
    with pytest.warns(LegacyCurveWarning, match=r"only their summaries .* are checked"):
        assert cell_status(without_runs) == "finished"
    results_only = CellPaths(CELL, tmp_path / "out")  # no runs folder: nothing looked up
    with pytest.warns(LegacyCurveWarning, match=r"only their summaries .* are checked"):
        finished_curve(results_only)
    with pytest.raises(ValueError, match=r"No runs folder was given for the cell"):
        _ = results_only.run_dir
    _changed_preset(monkeypatch, DEBUG.preset)
    with pytest.raises(ResultFileError, match=r"training\.optim\.lr"):
        cell_status(paths)


def test_an_older_curve_whose_run_config_is_unreadable_is_a_result_file_error(
    debug_study, tmp_path
):
    out, runs, _ = debug_study
    shutil.copytree(out, tmp_path / "out")
    shutil.copytree(runs / CELL.name, tmp_path / "runs" / CELL.name)
    paths = CellPaths(CELL, tmp_path / "out", tmp_path / "runs")
    _without_training(paths.curve)
    config = paths.run_dir / "config.json"
    config.write_text(config.read_text()[:40])  # cut short
    with pytest.raises(ResultFileError, match=re.escape(str(paths.curve))) as error:
        cell_status(paths)
    assert re.search(r"config\.json that would tell the rest is unreadable", error.value.problem)


def test_the_committed_paper_state_curves_still_load():
    # They predate the whole configuration in the header, and their run folders are not kept.
    root = Path(__file__).parents[1] / "results" / "study" / "paper-state"
    with pytest.warns(LegacyCurveWarning):
        results = load_results(GRIDS["paper-state"], root)
    assert sum(len(seeds) for seeds in results.curves.values()) == len(GRIDS["paper-state"].cells())


# Synthetic curves at env steps 100, 200, 300 (known answers below).
CEM_ROWS = {0: [0.0, 0.0, 0.0], 1: [2.0, 4.0, 4.0], 2: [0.0, 2.0, 2.0]}
GRADCEM_ROWS = {0: [1.0, 3.0, 3.0], 1: [1.0, 5.0, 5.0], 2: [3.0, 7.0, 7.0]}


def synthetic(rows: list[float], steps=(100, 200, 300), random_return=-1.0) -> Curve:
    points = tuple(
        CurvePoint(step, i + 1, value, 0.0, 1.0, 1.0)
        for i, (step, value) in enumerate(zip(steps, rows, strict=True))
    )
    return Curve({}, {}, random_return, points)


def cell_curve(cell, rows: list[float]) -> Curve:
    """A :func:`synthetic` curve with ``cell``'s header and configuration, as it finished."""
    from gradcem_torchrl.study.cells import cell_header

    curve = synthetic(rows)
    config = json.loads(json.dumps(cell.summary()))
    return Curve(cell_header(cell), config, curve.random_return, curve.points)


def summaries() -> tuple[PlannerSummary, PlannerSummary]:
    marks = (100.0, 200.0, 300.0)
    cem = summarize({s: synthetic(r) for s, r in CEM_ROWS.items()}, marks)
    gradcem = summarize({s: synthetic(r) for s, r in GRADCEM_ROWS.items()}, marks)
    return cem, gradcem


def test_mean_std_final_and_area_under_the_curve():
    cem, gradcem = summaries()
    assert cem.mean == pytest.approx([2 / 3, 2.0, 2.0])
    # finals 0, 4, 2: sample variance ((0-2)^2 + (4-2)^2 + 0) / 2 = 4
    assert cem.std[-1] == pytest.approx(2.0) and cem.finals == {0: 0.0, 1: 4.0, 2: 2.0}
    # trapezoid over steps 100..300, divided by 200: (a + 2b + c) / 4
    assert cem.aucs == pytest.approx({0: 0.0, 1: 3.5, 2: 1.5})
    assert gradcem.aucs == pytest.approx({0: 2.5, 1: 4.0, 2: 6.0})
    assert cem.random_return == -1.0 and cem.n == 3


def test_curves_are_interpolated_onto_common_marks():
    sparse = synthetic([0.0, 4.0], steps=(100, 300))
    dense = synthetic([1.0, 1.0, 1.0, 1.0], steps=(0, 100, 200, 300))
    marks = marks_of([sparse, dense])
    assert marks == (100.0, 200.0, 300.0)  # the range both cover
    summary = summarize({0: sparse, 1: dense}, marks)
    assert summary.returns == ((0.0, 2.0, 4.0), (1.0, 1.0, 1.0))


def test_welch_and_paired_t_tests_match_the_textbook_formulas():
    cem, gradcem = summaries()
    comparison = compare(cem, gradcem, "cartpole-swingup")
    # Welch: means 5 and 2, variances 4 and 4, n = 3: t = 3 / sqrt(4/3 + 4/3); df = 4
    # (Welch–Satterthwaite); Student's t CDF for 4 dof, x = t / sqrt(1 + t^2/4):
    # 1/2 + 3/8 x (1 - t^2 / (12 (1 + t^2/4))).
    t = 3 / math.sqrt(8 / 3)
    x = t / math.sqrt(1 + t * t / 4)
    cdf4 = 0.5 + 3 / 8 * x * (1 - t * t / (12 * (1 + t * t / 4)))
    assert comparison.welch == pytest.approx((t, 2 * (1 - cdf4)))
    # Paired by seed: differences 3, 1, 5: mean 3, sd 2, t = 3 / (2 / sqrt 3), df = 2,
    # whose CDF is 1/2 + t / (2 sqrt(2 + t^2)): two-sided p = 1 - t / sqrt(2 + t^2).
    t = 3 / (2 / math.sqrt(3))
    assert comparison.paired == pytest.approx((t, 1 - t / math.sqrt(2 + t * t), 3))
    assert comparison.verdict == "agree"  # equal or better, not significant: p = 0.12
    assert compare(cem, gradcem, "pendulum").verdict == "disagree"  # needs p < 0.05


def test_verdicts_follow_the_sign_and_the_paired_p_value():
    marks = (100.0,)
    base = {0: 0.0, 1: 4.0, 2: 2.0}
    cem = summarize({s: synthetic([v], steps=(100,)) for s, v in base.items()}, marks)
    ahead = {s: synthetic([v + 10 + s], steps=(100,)) for s, v in base.items()}
    better = summarize(ahead, marks)  # differences 10, 11, 12: p ≈ 0.003
    assert compare(cem, better, "pendulum").verdict == "agree"
    assert compare(better, cem, "cartpole-balance").verdict == "disagree"  # CEM better
    assert compare(cem, None, "pendulum").verdict == "not run"
    one = summarize({0: synthetic([1.0], steps=(100,))}, marks)
    assert compare(one, one, "pendulum").verdict == "too few seeds"


def test_the_verdicts_sign_comes_from_the_seeds_both_planners_have():
    marks = (100.0,)
    cem = {0: 10.0, 1: 12.0, 2: 14.0, 3: -1000.0}  # seed 3: CEM's only
    gradcem = {0: 5.0, 1: 6.0, 2: 8.0, 4: 1000.0}  # seed 4: Grad+CEM's only
    cem, gradcem = (
        summarize({s: synthetic([v], steps=(100,)) for s, v in runs.items()}, marks)
        for runs in (cem, gradcem)
    )
    comparison = compare(cem, gradcem, "cartpole-balance")  # claim: equal or better
    assert comparison.paired[2] == 3 and comparison.paired[1] < 0.05  # behind on 0, 1, 2
    assert comparison.verdict == "disagree"  # though its mean over its own seeds is ahead
    # Identical runs (every paired difference 0, no t statistic): no difference.
    same = summarize({s: synthetic([float(s)], steps=(100,)) for s in range(3)}, marks)
    assert compare(same, same, "cartpole-balance").verdict == "agree"
    assert compare(same, same, "pendulum").verdict == "disagree"  # claim: significantly better
    broken = summarize(
        {s: synthetic([math.nan if s else 1.0], steps=(100,)) for s in range(3)}, marks
    )
    assert compare(same, broken, "cartpole-balance").verdict == "undefined (a final return is NaN)"


def test_a_verdict_on_fewer_seeds_than_the_grid_is_marked_preliminary(tmp_path):
    # With a third planner, Grad, whose cells have not started.
    grid = dataclasses.replace(GRIDS["paper-state"], planners=("cem", "gradcem", "grad"))
    for planner in ("cem", "gradcem"):
        for seed, rows in CEM_ROWS.items():
            if planner == "gradcem" and seed == 2:
                continue  # a cell still to run
            shifted = [value + (20.0 if planner == "gradcem" else 0.0) for value in rows]
            cell = grid.cell(f"reacher-easy/{planner}/seed-{seed}")  # 3 evaluations
            write_curve(cell_curve(cell, shifted), CellPaths(cell, tmp_path, tmp_path).curve)
    table = study_table(load_results(grid, tmp_path))
    row = next(line for line in table.splitlines() if line.startswith("| reacher-easy "))
    assert row.endswith("(preliminary: 2 of 3 seeds) |")
    assert "(n=2)" in row and "(n=3)" in row
    # Grad+CEM's third seed in, the comparison is whole: a third planner still running
    # (Grad, no seed yet) does not make it preliminary.
    cell = grid.cell("reacher-easy/gradcem/seed-2")
    shifted = [value + 20.0 for value in CEM_ROWS[2]]
    write_curve(cell_curve(cell, shifted), CellPaths(cell, tmp_path, tmp_path).curve)
    table = study_table(load_results(grid, tmp_path))
    row = next(line for line in table.splitlines() if line.startswith("| reacher-easy "))
    assert "preliminary" not in row


def test_the_table_reports_cells_not_run_as_not_run(tmp_path):
    grid = GRIDS["paper-state"]
    for seed, rows in CEM_ROWS.items():
        cell = grid.cell(f"reacher-easy/cem/seed-{seed}")
        write_curve(cell_curve(cell, rows), CellPaths(cell, tmp_path, tmp_path).curve)
    results = load_results(grid, tmp_path)
    assert isinstance(results, StudyResults) and set(results.curves) == {("reacher-easy", "cem")}
    table = study_table(results)
    rows = {line.split(" | ")[0][2:]: line for line in table.splitlines()[2:8]}
    assert list(rows) == list(grid.tasks)
    done = rows["reacher-easy"]
    assert "2.0 ± 2.0 (n=3)" in done and done.endswith("| not run |")
    for task in (task for task in grid.tasks if task != "reacher-easy"):
        assert rows[task].count("not run") == 5  # 2 finals, 2 AUCs, the verdict
    assert done.count("not run") == 3  # Grad+CEM's final and AUC, the verdict
    cross = table.split("\n\n")[1]
    assert all("not run" in line for line in cross.splitlines()[2:])


def test_unknown_tasks_are_refused_by_the_command_line(capsys):
    with pytest.raises(SystemExit):
        study_cli.parse_args(["--grid", "debug", "--only-tasks", "pendulum"])
    assert "has no tasks ['pendulum']" in capsys.readouterr().err


def test_output_folders_that_cannot_be_right_are_refused_before_anything_runs(tmp_path, capsys):
    a_file = tmp_path / "a-file"
    a_file.write_text("mine")
    with pytest.raises(SystemExit):
        study_cli.parse_args(["--grid", "debug", "--runs", str(a_file)])
    assert "a-file is a file, not a folder" in capsys.readouterr().err
    # --aggregate-only over a folder without results: a typo, not an all-"not run" table
    with pytest.raises(SystemExit, match="holds no finished cell of the grid 'debug'"):
        study_cli.main(["--grid", "debug", "--aggregate-only", "--out", str(tmp_path / "typo")])
    assert not (tmp_path / "typo").exists() and a_file.read_text() == "mine"


def test_with_one_job_a_failing_cell_leaves_the_others_running(tmp_path, monkeypatch):
    from gradcem_torchrl.study import runner

    ran = []

    def fake_run_cell(paths):
        ran.append(paths.cell.name)
        if len(ran) == 1:
            raise RuntimeError("the first cell broke")
        return "curve", True

    monkeypatch.setattr(runner, "run_cell", fake_run_cell)
    cells = list(DEBUG.cells())
    with pytest.raises(runner.CellFailed, match=r"failed: RuntimeError: the first cell broke"):
        runner.run_cells(cells, tmp_path / "out", tmp_path / "runs", jobs=1)
    assert ran == [cell.name for cell in cells]


def test_an_interrupt_starts_no_further_cell(tmp_path, monkeypatch):
    import time

    from gradcem_torchrl.study import runner

    started = []

    def fake_child(paths, running):
        started.append(paths.cell.name)
        if len(started) == 1:
            raise KeyboardInterrupt
        time.sleep(0.3)
        return "killed"

    monkeypatch.setattr(runner, "_run_child", fake_child)
    cells = [*DEBUG.cells(), *DEBUG.cells()] * 2  # more cells than the two jobs
    with pytest.raises(KeyboardInterrupt):
        runner.run_cells(cells, tmp_path / "out", tmp_path / "runs", jobs=2)
    assert len(started) <= 3 < len(cells)


def _cells_of(pid: int) -> list[int]:
    """The live (not zombie) cell processes whose parent is ``pid``, from ``/proc`` (the
    study has other children: multiprocessing's resource tracker)."""
    children = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            command = (stat.parent / "cmdline").read_bytes()
        except OSError:  # ended while read
            continue
        cell = b"gradcem_torchrl.study.runner" in command
        if cell and fields[0] != "Z" and int(fields[1]) == pid:
            children.append(int(stat.parent.name))
    return children


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _wait_for(condition, timeout: float) -> bool:
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.2)
    return condition()


def test_a_killed_study_leaves_no_cell_process_training(tmp_path):
    # SIGTERM (kill, a scheduler) stops the cells' processes before the study ends: they
    # used to train on as orphans, beside the next session's.
    import os
    import signal
    import subprocess
    import sys

    argv = ["--grid", "debug", "--jobs", "2", "--out", str(tmp_path / "out")]
    study = subprocess.Popen(
        [sys.executable, "-m", "pipelines.study", *argv, "--runs", str(tmp_path / "runs")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        assert _wait_for(lambda: len(_cells_of(study.pid)) == 2, timeout=120)
        cells = _cells_of(study.pid)
        os.kill(study.pid, signal.SIGTERM)
        study.wait(timeout=60)
        assert not any(_alive(pid) for pid in cells), cells  # stopped before the study ended
    finally:
        study.kill()
        study.wait()
    assert study.returncode == 128 + signal.SIGTERM, study.stderr.read().decode()[-2000:]


def test_a_cell_process_ends_when_its_study_is_killed_outright():
    # SIGKILL cannot be caught: each cell's process watches for its study's end itself.
    import os
    import signal
    import subprocess
    import sys

    child = (
        "import os, time; from gradcem_torchrl.study import runner; "
        "runner._exit_with_parent(int(os.environ[runner.PARENT]), period=0.1); time.sleep(60)"
    )
    parent = (
        "import os, subprocess, sys, time; from gradcem_torchrl.study import runner; "
        f"env = {{**os.environ, runner.PARENT: str(os.getpid())}}; "
        f"c = subprocess.Popen([sys.executable, '-c', {child!r}], env=env); "
        "print(c.pid, flush=True); time.sleep(60)"
    )
    study = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True)
    try:
        cell = int(study.stdout.readline())
        assert _wait_for(lambda: _alive(cell), timeout=10)
        os.kill(study.pid, signal.SIGKILL)
        study.wait(timeout=10)
        assert _wait_for(lambda: not _alive(cell), timeout=20), "the cell trains on, orphaned"
    finally:
        study.kill()
        study.wait()


def test_a_cells_process_watches_its_study_before_it_trains(monkeypatch):
    from gradcem_torchrl.study import runner

    calls = []
    monkeypatch.setenv(runner.PARENT, "4242")
    monkeypatch.setattr(runner, "_exit_with_parent", lambda parent: calls.append(("watch", parent)))
    monkeypatch.setattr(runner, "run_cell", lambda paths: calls.append(("cell", paths.cell.name)))
    runner._child(["debug", CELL.name, "out", "runs"])
    assert calls == [("watch", 4242), ("cell", CELL.name)]


def test_an_ignored_hangup_stays_ignored_and_a_stopped_study_starts_no_process():
    # nohup ignores SIGHUP so that a study outlives its terminal: it used to be caught.
    import signal
    import sys

    from gradcem_torchrl.study import runner

    before = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    terminate = signal.getsignal(signal.SIGTERM)  # another library's handler, maybe
    try:
        with runner._stopping_on(signal.SIGTERM, signal.SIGHUP):
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) not in (terminate, signal.SIG_IGN)
        assert signal.getsignal(signal.SIGTERM) is terminate  # put back as it was
    finally:
        signal.signal(signal.SIGHUP, before)
    children = runner._Children()
    sleeper = children.start([sys.executable, "-c", "import time; time.sleep(30)"])
    children.stop()
    assert sleeper.wait(timeout=10) == -signal.SIGTERM  # the running one is stopped
    assert children.start([sys.executable, "-c", "pass"]) is None  # and none starts after


def test_a_second_signal_does_not_interrupt_the_stop_the_first_began():
    import os
    import signal
    import time

    from gradcem_torchrl.study import runner

    stopped = []
    with pytest.raises(SystemExit) as first, runner._stopping_on(signal.SIGTERM):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises here
        except SystemExit:
            os.kill(os.getpid(), signal.SIGTERM)  # while the cells are being stopped
            time.sleep(0.2)
            stopped.append("stop finished")
            raise
    assert first.value.code == 128 + signal.SIGTERM and stopped == ["stop finished"]


def test_a_resume_keeps_the_stamp_of_the_evaluation_its_checkpoint_holds(tmp_path):
    # A finished run's last checkpoint is saved after its last evaluation: trained on to a
    # larger budget, that row is kept by the resume, and so is its time.
    from gradcem_torchrl.study.cells import _kept_below
    from gradcem_torchrl.study.clock import CLOCK_FILE, EVAL_LOG, EvalClock
    from gradcem_torchrl.training import TrainState
    from gradcem_torchrl.training.layout import RunFolder

    assert _kept_below(None) == 0
    assert _kept_below(TrainState(frames=80, pending_eval=True)) == 80  # its row is redone
    assert _kept_below(TrainState(frames=80, pending_eval=False)) == 81
    log = RunFolder(tmp_path).logs / EVAL_LOG
    log.parent.mkdir(parents=True)
    log.write_text("40,1.5\n80,2.5\n")
    (tmp_path / CLOCK_FILE).write_text(
        json.dumps({"sessions": [3.6], "rows": {"40": 2.6, "80": 3.6}})
    )
    with EvalClock(tmp_path, kept_below=_kept_below(TrainState(frames=80)), period=3600) as clock:
        with open(log, "a") as out:
            out.write("120,3.5\n")
        clock.poll()
    assert clock.rows[80] == 3.6 and clock.rows[120] >= 3.6


def test_an_interrupted_study_says_how_to_go_on(tmp_path, monkeypatch, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(study_cli, "run", interrupted)
    argv = ["--grid", "debug", "--out", str(tmp_path / "out"), "--runs", str(tmp_path / "runs")]
    with pytest.raises(SystemExit) as exit_:
        study_cli.main(argv)
    assert exit_.value.code == 130
    assert "run the same command to go on" in capsys.readouterr().err


def test_child_processes_refuse_a_grid_they_cannot_look_up(tmp_path):
    import dataclasses

    from gradcem_torchrl.study import runner

    changed = dataclasses.replace(DEBUG, seeds=(5,))  # same name, other cells
    with pytest.raises(ValueError, match="not the registered grid of that name"):
        runner.run_cells(list(changed.cells()), tmp_path / "out", tmp_path / "runs", jobs=2)


def test_aggregation_checks_each_curve_against_its_cell(debug_study, tmp_path):
    out, _, _ = debug_study
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    curves = sorted(copy.rglob("seed-*.csv"))
    shutil.copy(curves[0], curves[1])  # one cell's curve under another's name
    with pytest.raises(ResultFileError, match="the curve of another cell"):
        load_results(DEBUG, copy)
    curves[1].write_bytes(b"\xff\xfe not text")
    with pytest.raises(ResultFileError, match="not a text file"):
        load_results(DEBUG, copy)


def test_a_cross_evaluation_of_another_cell_or_with_bad_returns_is_an_error(tmp_path):
    from gradcem_torchrl.study.cells import cell_header

    path, header = tmp_path / "seed-0.cross.json", cell_header(CELL)
    good = {"cem": {"return_mean": 2.0, "returns": [1.0, 3.0]}}
    write_cross(path, header, good)
    assert read_cross(path, header) == good
    other = cell_header(DEBUG.cell("cartpole-swingup/gradcem/seed-0"))
    with pytest.raises(ResultFileError, match="of another cell"):
        read_cross(path, other)
    for bad in (float("nan"), "11.6", True):
        write_cross(path, header, {"cem": {"return_mean": bad, "returns": [1.0]}})
        with pytest.raises(ResultFileError, match="not a finite number"):
            read_cross(path, header)


def test_a_cell_whose_run_trains_in_another_session_is_refused_not_moved(tmp_path):
    from gradcem_torchrl.training.layout import RunFolder, RunFolderBusyError

    paths = CellPaths(CELL, tmp_path / "out", tmp_path / "runs")
    log = RunFolder(paths.run_dir).logs / "scalars" / "collect" / "episodes.csv"
    log.parent.mkdir(parents=True)
    log.write_text("20,1\n")  # a live run before its first checkpoint
    busy = pytest.raises(RunFolderBusyError, match="in use by another training session")
    with RunFolder(paths.run_dir).lock(), busy:  # the lock: held by the other session
        run_cell(paths)
    assert log.read_text() == "20,1\n"
    assert [p.name for p in paths.run_dir.parent.iterdir()] == [paths.run_dir.name]


def _finished_copy(debug_study, tmp_path) -> CellPaths:
    """A copy of the debug study's finished CELL, its curve file deleted."""
    out, runs, _ = debug_study
    source = CellPaths(CELL, out, runs)
    paths = CellPaths(CELL, tmp_path / "out", tmp_path / "runs")
    shutil.copytree(source.run_dir, paths.run_dir)
    paths.cross.parent.mkdir(parents=True)
    shutil.copy(source.cross, paths.cross)
    return paths


def test_a_cross_evaluation_of_another_model_or_budget_is_refused(debug_study, tmp_path):
    paths = _finished_copy(debug_study, tmp_path)
    document = json.loads(paths.cross.read_text())
    digest = document["model"].pop("checkpoint")
    assert document["model"] == {"episodes": 4, "frames": 80, "updates": 9}
    assert re.fullmatch("[0-9a-f]{64}", digest)
    document["model"]["checkpoint"] = digest
    changes = {
        "of another model": lambda d: d["model"].update(episodes=2),
        "of another model.*'checkpoint': '0+'": lambda d: d["model"].update(checkpoint="0" * 64),
        "model \\(not recorded": lambda d: d.pop("model"),
        "holds the planners": lambda d: d["results"].pop("cem"),
        "its planners ran \\[3\\] episodes": lambda d: [
            result.update(episodes=3) for result in d["results"].values()
        ],
    }
    for match, change in changes.items():
        stale = json.loads(json.dumps(document))
        change(stale)
        paths.cross.write_text(json.dumps(stale))
        with pytest.raises(ResultFileError, match=match):
            run_cell(paths)
        assert not paths.curve.exists()
    # One written before cross files named their checkpoint: its counters are checked.
    from gradcem_torchrl.study.curves import LegacyCrossWarning

    legacy = json.loads(json.dumps(document))
    del legacy["model"]["checkpoint"]
    paths.cross.write_text(json.dumps(legacy))
    with pytest.warns(LegacyCrossWarning, match="counters only"):
        run_cell(paths)
    assert paths.curve.exists()
    paths.curve.unlink()
    paths.cross.write_text(json.dumps(document))  # the current one is kept, the curve written
    run_cell(paths)
    assert paths.curve.exists() and json.loads(paths.cross.read_text()) == document


def test_a_run_folder_trained_with_other_settings_is_refused_not_recorded_under_them(
    debug_study, tmp_path, monkeypatch
):
    # A resume checks only what the model and buffer need, so a cell's run folder trained
    # with another planner would have its logs written under the new settings' header.
    from gradcem_torchrl.study.cells import CellError
    from gradcem_torchrl.training import presets

    paths = _finished_copy(debug_study, tmp_path)
    preset = presets.PRESETS[DEBUG.preset]
    planner = dataclasses.replace(preset.planner, num_candidates=preset.planner.num_candidates + 1)
    monkeypatch.setitem(presets.PRESETS, DEBUG.preset, dataclasses.replace(preset, planner=planner))
    calls = count_trainings(monkeypatch)
    with pytest.raises(CellError, match=r"training\.planner\.num_candidates differ.*aside"):
        run_cell(paths)
    assert calls == [] and not paths.curve.exists()


def test_a_run_folder_is_compared_on_the_settings_its_results_depend_on_only(debug_study, tmp_path):
    # A field of a section no result depends on (log), unknown to this version, is no
    # reason to refuse the cell: a resume would accept it too. Other settings are refused.
    from torchrl.checkpoint import Checkpoint

    from gradcem_torchrl.study.cells import CellError, _check_trained_as
    from gradcem_torchrl.training.checkpointing import RunCheckpointer

    paths = _finished_copy(debug_study, tmp_path)
    latest = RunCheckpointer(paths.run_dir / "checkpoints", CELL.config().to_dict()).latest()
    saved: dict = {}
    Checkpoint(config=saved).load(latest, components=["config"])
    _check_trained_as(CELL.config(), saved, paths.run_dir)
    saved["log"]["some_removed_field"] = 1
    _check_trained_as(CELL.config(), saved, paths.run_dir)  # no refusal
    saved["optim"]["lr"] = saved["optim"]["lr"] * 2
    with pytest.raises(CellError, match=r"training\.optim\.lr differ"):
        _check_trained_as(CELL.config(), saved, paths.run_dir)
    saved["collect"]["total_episodes"] += 10  # the budget may grow: a run trains on
    saved["optim"]["lr"] = saved["optim"]["lr"] / 2
    _check_trained_as(CELL.config(), saved, paths.run_dir)


def test_a_cross_evaluation_of_an_earlier_model_is_refused_after_retraining(
    debug_study, tmp_path, monkeypatch
):
    # Same budget, same checkpoint counters, another model: the cross file names the
    # checkpoint it evaluated, so the new run's is not taken for it.
    paths = _finished_copy(debug_study, tmp_path)
    shutil.rmtree(paths.run_dir)
    _changed_preset(monkeypatch, DEBUG.preset)
    with pytest.raises(ResultFileError, match=r"of another model"):
        run_cell(paths)
    assert not paths.curve.exists()


def test_a_cross_evaluation_does_not_depend_on_the_global_generator(debug_study, tmp_path):
    import torch

    from gradcem_torchrl.study.cells import cross_evaluate

    paths = _finished_copy(debug_study, tmp_path)
    torch.manual_seed(1)
    first = cross_evaluate(paths, episodes=1)
    torch.manual_seed(2)
    again = cross_evaluate(paths, episodes=1)
    assert {name: result["returns"] for name, result in again.items()} == {
        name: result["returns"] for name, result in first.items()
    }


def test_a_failed_cell_still_leaves_the_table_of_the_finished_ones(
    debug_study, tmp_path, monkeypatch, capsys
):
    from gradcem_torchrl.study.runner import CellFailed

    out, runs, table = debug_study
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    (copy / "table.md").unlink()

    def failing(args):
        raise CellFailed("1 cell failed: cartpole-swingup/cem/seed-1")

    monkeypatch.setattr(study_cli, "run", failing)
    argv = ["--grid", "debug", "--out", str(copy), "--runs", str(runs)]
    with pytest.raises(SystemExit, match="1 cell failed"):
        study_cli.main(argv)
    assert (copy / "table.md").read_text() == table
    assert "table and figures of the finished cells" in capsys.readouterr().err


def test_a_cell_log_keeps_the_output_of_earlier_sessions(tmp_path, monkeypatch):
    from gradcem_torchrl.study import runner

    sessions = iter(["Traceback: the first session broke\n", "the second one too\n"])

    class FailingChild:
        def __init__(self, command, stdout, **kwargs):
            stdout.write(next(sessions))

        def wait(self) -> int:
            return 1

    monkeypatch.setattr(runner.subprocess, "Popen", FailingChild)
    paths = CellPaths(CELL, tmp_path / "out", tmp_path / "runs")
    first = runner._run_child(paths, runner._Children())
    second = runner._run_child(paths, runner._Children())
    assert "the first session broke" in first and "the second one too" in second
    log = paths.run_dir.with_name(paths.run_dir.name + ".log").read_text()
    assert log.count("--- ") == 2 and log.index("first session") < log.index("second one")


@pytest.mark.parametrize("field", ["updates_per_episode", "max_episode_steps"])
@pytest.mark.parametrize("value", [0, -3, 2.5, True])
def test_a_task_budget_refuses_settings_that_are_not_positive_integers(field, value):
    from gradcem_torchrl.study.grid import TaskBudget

    with pytest.raises(ValueError, match=f"pendulum: {field} must be"):
        TaskBudget("pendulum", episodes=20, eval_every=10, **{field: value})
    assert getattr(TaskBudget("pendulum", 20, 10, **{field: 7}), field) == 7


def test_the_random_return_is_that_of_the_seed_episodes_in_batches_of_several(tmp_path):
    from gradcem_torchrl.study.cells import build_curve
    from gradcem_torchrl.training.layout import RunFolder

    run_dir = tmp_path / "run"
    scalars = RunFolder(run_dir).logs / "scalars"
    logs = {  # batches of 2 episodes of 20 steps; the first 2 batches are the seed episodes
        "collect/episodes": [(40, 2), (80, 4), (120, 6), (160, 8)],
        "collect/episode_return": [(40, 1.0), (80, 3.0), (120, 50.0), (160, 70.0)],
        "eval/return_mean": [(80, 5.0), (160, 60.0)],
    }
    for name, rows in logs.items():
        (scalars / name).parent.mkdir(parents=True, exist_ok=True)
        (scalars / f"{name}.csv").write_text("".join(f"{s},{v}\n" for s, v in rows))
    config = CELL.config()
    config = dataclasses.replace(
        config, collect=dataclasses.replace(config.collect, seed_episodes=4)
    )
    curve = build_curve(CELL, config, run_dir)
    assert curve.random_return == pytest.approx(2.0)  # not the first 4 rows' mean (31)
    assert curve.column("episodes") == [4, 8]


def test_a_row_a_resume_rewrites_unchanged_is_stamped_when_it_is_written_again(tmp_path):
    # A deterministic resume cuts the killed session's row at 80 and writes it again, the
    # same text: a look that misses the cut used to keep the stamp of the session's start.
    import os
    import time

    from gradcem_torchrl.study.clock import EVAL_LOG, EvalClock
    from gradcem_torchrl.training.layout import RunFolder

    log = RunFolder(tmp_path).logs / EVAL_LOG
    log.parent.mkdir(parents=True)
    log.write_text("40,1.5\n80,2.5\n")
    os.utime(log, ns=(1, 1))  # written before this session
    clock = EvalClock(tmp_path, kept_below=80, period=3600)  # polled by hand here
    with clock:
        clock.poll()
        assert 80 not in clock.rows and 40 in clock.rows  # the killed session's row waits
        time.sleep(0.2)
        log.write_text("40,1.5\n80,2.5\n")  # cut and rewritten between two looks
        clock.poll()
    assert clock.rows[80] >= 0.2
