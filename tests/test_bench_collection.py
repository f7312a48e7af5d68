"""The collection benchmark's parsing, measurement and table (its figures are not asserted)."""

from __future__ import annotations

import argparse

import pytest

from gradcem_torchrl.benchmarks.collection import CollectionCase, case_config, measure_case
from gradcem_torchrl.training import PRESETS
from pipelines import bench_collection


def test_cases_parse_and_bad_ones_are_named():
    case = bench_collection.parse_case("pixels ray 2")
    assert (case.collector, case.workers, case.pixels) == ("ray", 2, True)
    assert case.name == "pixels ray x2"
    for text in ("state threads 2", "depth single 1", "state single"):
        with pytest.raises(argparse.ArgumentTypeError, match=r"expected 'state\|pixels"):
            bench_collection.parse_case(text)
    with pytest.raises(argparse.ArgumentTypeError, match="WORKERS must be an integer"):
        bench_collection.parse_case("state multisync two")


def test_case_config_fills_a_batch_with_one_episode_per_worker():
    sync = case_config(PRESETS["cpu"], CollectionCase("multisync", 2, pixels=False))
    assert (sync.collect.workers, sync.collect.episodes_per_iteration) == (2, 2)
    asynchronous = case_config(PRESETS["cpu"], CollectionCase("multiasync", 3, pixels=True))
    assert asynchronous.collect.episodes_per_iteration == 1 and asynchronous.env.from_pixels
    assert not asynchronous.record.enabled


def test_measure_case_times_episodes_after_the_warm_up(monkeypatch):
    # On a clock that reads 0 before the collector is built, then 100, 110 and 130 as the
    # warm-up batch and two measured episodes arrive: start-up is the 100, and the two
    # episodes take the 30 after it.
    from types import SimpleNamespace

    from gradcem_torchrl.benchmarks import collection

    clock = iter([0.0, 100.0, 110.0, 130.0])
    monkeypatch.setattr(collection, "time", SimpleNamespace(perf_counter=lambda: next(clock)))
    config = case_config(PRESETS["debug"], CollectionCase("single", 1, pixels=False))
    result = measure_case(config, episodes=2)
    steps = config.env.max_episode_steps
    assert result == {
        "startup_s": 100.0,
        "steps_per_s": 2 * steps / 30.0,
        "s_per_episode": 15.0,
        "episodes": 2,
    }


def test_table_compares_with_single_and_marks_what_did_not_run():
    result = {
        "machine": {"device_name": "CPU X", "cpu_count": 2, "torch": "t", "torchrl": "r"},
        "rows": [
            {"case": "state single x1", "startup_s": 1, "steps_per_s": 10.0, "s_per_episode": 12.5},
            {"case": "state ray x2", "startup_s": 9, "steps_per_s": 18.0, "s_per_episode": 6.9},
            {"case": "pixels ray x2", "startup_s": 9, "steps_per_s": 5.0, "s_per_episode": 25.0},
            {"case": "pixels ray x3", "not_run": "collect.collector='ray' cannot render"},
            {"case": "state single x0", "not_run": "collect.workers must be at least 1"},
        ],
        "update_ms": {"state": 50.0, "pixels": 1000.0},
        "update_ms_threads": {"state": {"1": 50.0, "2": 40.0}},
    }
    text = bench_collection.table(result)
    assert "| state ray x2 | 9.0 | 18.0 | 6.9 | 1.80 |" in text
    assert "| pixels ray x2 | 9.0 | 5.0 | 25.0 | not run |" in text
    assert "| state | 50 | 2.5 |" in text  # 12.5 s / (100 updates x 0.05 s)
    assert "| pixels | 1000 | not run |" in text
    assert "| pixels ray x3 | not run: refused by the pipeline |" in text
    assert "| state single x0 | not run: refused by the pipeline |" in text  # not the base
    assert "| state | 50 | 40 | 1.25 |" in text
    assert text.startswith("CPU: CPU X, 2 cores")


def test_plot_writes_a_figure(tmp_path):
    result = {
        "machine": {"device_name": "CPU X"},
        "rows": [{"case": "state single x1", "steps_per_s": 10.0}],
    }
    bench_collection.plot(result, tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000


def test_a_case_whose_extra_is_not_installed_is_not_run_and_the_others_are(tmp_path, monkeypatch):
    # Ray is an optional extra: its ImportError ended the whole benchmark, losing the cases
    # measured before it.
    def measure(config, episodes):
        if config.collect.collector == "ray":
            raise ImportError("collect.collector='ray' needs Ray: pip install -e \".[ray]\"")
        return {"startup_s": 1.0, "steps_per_s": 10.0, "s_per_episode": 12.5, "episodes": 1}

    monkeypatch.setattr(bench_collection, "measure_case", measure)
    monkeypatch.setattr(bench_collection, "time_updates", lambda config, updates: 50.0)
    argv = ["--cases", "state single 1", "state ray 2", "--out", str(tmp_path)]
    bench_collection.main(argv)
    table = (tmp_path / "table.md").read_text()
    assert "| state single x1 | 1.0 | 10.0 | 12.5 | 1.00 |" in table
    assert "| state ray x2 | not run: not installed |" in table
