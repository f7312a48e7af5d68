"""pipelines.plot_evals: evaluation returns side by side."""

from __future__ import annotations

import json

import pytest

from pipelines import plot_evals


def test_returns_of_evaluate_files_are_plotted_and_tabled(tmp_path):
    files = []
    for name, returns in (("base", [10.0, 20.0, 30.0]), ("balanced", [40.0, 44.0])):
        path = tmp_path / name / "eval.json"
        path.parent.mkdir()
        path.write_text(json.dumps({"returns": returns, "return_mean": 0.0}))
        files.append(str(path))
    figure = tmp_path / "figures" / "eval.png"  # its folder is made
    text = plot_evals.main([*files, "--out", str(figure)])
    assert "| base | 3 | 20.0 ± 5.8 |" in text  # 10 / √3: the sample std's standard error
    assert "| balanced | 2 | 42.0 ± 2.0 |" in text
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pooled = plot_evals.main(
        ["+".join(files), files[1], "--labels", "all", "b", "--out", str(figure)]
    )
    assert "| all | 5 | 28.8 ± 6.3 |" in pooled  # 10, 20, 30, 40, 44 in one column
    with pytest.raises(SystemExit, match="1 labels for 2 files"):
        plot_evals.main([*files, "--labels", "a", "--out", str(figure)])
    with pytest.raises(SystemExit, match=r"the label\(s\) a name more than one of the files"):
        plot_evals.main([*files, "--labels", "a", "a", "--out", str(figure)])
    broken = tmp_path / "broken.json"
    broken.write_text('{"return_mean": 1.0}')
    with pytest.raises(SystemExit, match=r"broken\.json is not a JSON file of pipelines\.evaluate"):
        plot_evals.main([str(broken), "--out", str(figure)])
    broken.write_text('{"returns": [1.0, null]}')
    with pytest.raises(SystemExit, match="holds no finite episode returns"):
        plot_evals.main([str(broken), "--out", str(figure)])
    broken.write_text('{"returns": 5}')  # was a TypeError traceback
    with pytest.raises(SystemExit, match=r"broken\.json holds no list of episode returns"):
        plot_evals.main([str(broken), "--out", str(figure)])


def test_files_in_the_current_folder_are_labelled_by_their_names(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name, returns in (("seed0.json", [1.0, 3.0]), ("seed1.json", [5.0])):
        (tmp_path / name).write_text(json.dumps({"returns": returns}))
    text = plot_evals.main(["seed0.json", "seed1.json", "--out", "f.png"])
    assert "| seed0 | 2 | 2.0 ± 1.0 |" in text and "| seed1 | 1 | 5.0 ± – |" in text
