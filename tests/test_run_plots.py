"""Learning curves read back from a real run's logs, plotted, tabled and written as CSV."""

from __future__ import annotations

import pytest

from gradcem_torchrl.training.layout import RunFolder
from gradcem_torchrl.training.run_plots import read_run_curves
from pipelines import plot_runs
from pipelines import train as train_cli


@pytest.fixture(scope="module")
def debug_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("plots") / "run"
    train_cli.main(["--preset", "debug", "--run-dir", str(run), "--no-tensorboard"])
    return run


def test_curves_are_what_the_run_logged(debug_run):
    curves = read_run_curves(debug_run)
    scalars = RunFolder(debug_run).logs / "scalars"
    eval_lines = (scalars / "eval" / "return_mean.csv").read_text().split()
    assert [f"{s},{v}" for s, v in curves.eval_return] == [
        f"{int(float(line.split(',')[0]))},{float(line.split(',')[1])}" for line in eval_lines
    ]
    assert [s for s, _ in curves.eval_return] == [40, 80]  # the debug preset's schedule
    assert len(curves.collect_return) == 4
    assert [updates for updates, _ in curves.loss] == list(range(1, 10))  # logged every update


def test_the_pipeline_plots_tables_and_writes_csvs(debug_run, tmp_path, capsys):
    out = tmp_path / "fig" / "curves.png"
    runs, csv = [str(debug_run), str(debug_run)], str(tmp_path / "csv")
    table = plot_runs.main([*runs, "--labels", "a", "b", "--out", str(out), "--csv", csv])
    assert out.stat().st_size > 10_000  # a drawn figure
    first = read_run_curves(debug_run).eval_return[0][1]
    assert table.splitlines()[2] == f"| 40 | {first:.1f} | {first:.1f} |"
    assert "figure:" in capsys.readouterr().out
    lines = (tmp_path / "csv" / "b" / "eval_return.csv").read_text().splitlines()
    assert lines[0] == "env_steps,return" and len(lines) == 3
    assert len((tmp_path / "csv" / "a" / "collect_return.csv").read_text().splitlines()) == 5


def test_a_folder_without_logs_and_mismatched_labels_are_named(debug_run, tmp_path, capsys):
    offline = tmp_path / "offline"
    episodes = str(debug_run / "episodes")
    flags = ["--no-tensorboard", "--offline", episodes, "--updates", "4"]
    train_cli.main(["--preset", "debug", "--run-dir", str(offline), *flags])
    only_losses = read_run_curves(offline)
    assert [u for u, _ in only_losses.loss] == [1, 2, 3, 4] and not only_losses.eval_return
    figure = tmp_path / "offline.png"
    assert plot_runs.main([str(offline), "--out", str(figure)]).count("\n") == 1  # no rows
    printed = capsys.readouterr().out
    assert "no evaluations in these runs" in printed and "| env steps |" not in printed
    assert figure.stat().st_size > 10_000  # the loss panel alone
    with pytest.raises(SystemExit, match="holds no training logs"):
        plot_runs.main([str(tmp_path), "--out", str(tmp_path / "x.png")])
    with pytest.raises(SystemExit, match="1 labels for 2 runs"):
        plot_runs.main([str(debug_run), str(debug_run), "--labels", "a", "--out", "x.png"])
    with pytest.raises(SystemExit, match=r"the label\(s\) run name more than one of the runs"):
        plot_runs.main([str(debug_run), str(debug_run), "--out", "x.png"])  # both "run"
    with pytest.raises(SystemExit, match=r"the label\(s\) a name more than one of the runs"):
        plot_runs.main([str(debug_run), str(debug_run), "--labels", "a", "a", "--out", "x.png"])
    csv = tmp_path / "csv" / "in"  # a label '..' wrote its CSVs into csv/, beside the others
    with pytest.raises(SystemExit, match=r"'\.\.' would not"):
        plot_runs.main([str(debug_run), "--labels", "..", "--csv", str(csv), "--out", "x.png"])
    assert not (tmp_path / "csv").exists()


def test_export_refuses_what_is_not_a_run_in_one_line(tmp_path):
    from pipelines import export

    with pytest.raises(SystemExit, match=r"export: error: .* neither a checkpoint nor a folder"):
        export.main([str(tmp_path), str(tmp_path / "out")])
    with pytest.raises(SystemExit, match="export: error: No such checkpoint or run folder"):
        export.main([str(tmp_path / "missing"), str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()


def test_a_live_runs_half_written_row_is_left_out_and_bad_files_are_named(debug_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(debug_run, run)
    scalars = RunFolder(run).logs / "scalars"
    losses = scalars / "train" / "loss.csv"
    with open(losses, "a") as log:
        log.write("10,0.5")  # a row the live run has not finished writing
    assert len(read_run_curves(run).loss) == 9  # its logged rows, not the half-written one
    out = str(tmp_path / "x.png")
    losses.write_text(losses.read_text() + "\n11\n")  # a malformed row
    with pytest.raises(SystemExit, match=r"plot_runs: error: .*loss\.csv, line 11: '11' is not"):
        plot_runs.main([str(run), "--out", out])
    losses.write_text("1,0.5\n")
    config = RunFolder(run).config_file
    config.write_text("{\n")
    with pytest.raises(SystemExit, match=r"plot_runs: error: .*config\.json is unreadable"):
        plot_runs.main([str(run), "--out", out])
    config.write_text('{"log": {"every_updates": 0}}')
    with pytest.raises(SystemExit, match=r"plot_runs: error: log\.every_updates must be"):
        plot_runs.main([str(run), "--out", out])
