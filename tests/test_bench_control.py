"""The receding-horizon control benchmark: specs, cached episodes, one-process timing, table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from gradcem_torchrl.benchmarks.control import parse_control_spec, run_episodes, time_specs
from gradcem_torchrl.benchmarks.control_report import (
    control_rows,
    control_table,
    plot_control,
    plot_prediction,
)
from gradcem_torchrl.planners import PlannerConfig

SHIPPED = Path(__file__).parents[1] / "checkpoints" / "cartpole-swingup"


def test_specs_parse_to_the_planner_config_the_cli_builds():
    spec = parse_control_spec("gradcem@authors:optim_steps=3,warm_start=true,max_grad_norm=none")
    config = spec.planner_config(PlannerConfig(num_candidates=50, top_k=5))
    assert (config.name, config.rank, config.act_on) == ("gradcem", "stale", "final")
    assert (config.optim_steps, config.warm_start, config.max_grad_norm) == (3, True, None)
    assert config.num_candidates == 50
    assert spec.slug == "gradcem_authors_optim_steps=3_warm_start=true_max_grad_norm=none"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("mppi", "Unknown planner 'mppi'"),
        ("cem@fast", "Unknown settings 'fast'"),
        ("cem:optim_steps", "expected FIELD=VALUE"),
        ("cem:name=grad", "'name' is not a planner field"),
        ("cem:compile=true", "'compile' cannot be set in a spec"),
        ("cem:compile_mode=default", "'compile_mode' cannot be set in a spec"),
        ("cem:lr=0.1", "the cem planner does not read lr"),
        ("torchrl_cem:init_std=0.5,optimizer=adam", "does not read init_std, optimizer"),
    ],
)
def test_bad_specs_are_named(text, message):
    with pytest.raises(ValueError, match=message):
        parse_control_spec(text)


def test_a_spec_passes_mppi_temperature_to_evaluate():
    spec = parse_control_spec("torchrl_mppi:mppi_temperature=2")
    assert spec.cli() == ["--planner", "torchrl_mppi", "--mppi-temperature", "2"]
    assert spec.planner_config(PlannerConfig()).mppi_temperature == 2.0


def test_a_bad_value_is_refused_before_any_episode_runs():
    with pytest.raises(SystemExit):
        parse_control_spec("cem:optim_steps=many")


def test_episodes_are_cached_timed_tabled_and_plotted(tmp_path):
    specs = [
        parse_control_spec("cem:optim_steps=1,num_candidates=10,top_k=2"),
        parse_control_spec("gradcem:optim_steps=1,num_candidates=10,top_k=2"),
    ]
    seen = []
    results = run_episodes(
        SHIPPED, specs, tmp_path, episodes=1, seed=3, on_result=lambda *a: seen.append(a)
    )
    assert [cached for _, _, cached in seen] == [False, False]
    for spec in specs:
        saved = json.loads((tmp_path / "runs" / f"{spec.slug}.json").read_text())
        assert saved["spec"] == spec.text and saved["planner"]["optim_steps"] == 1
        assert len(saved["returns"]) == 1 and saved["prediction"]["horizon"] == 12
    seen.clear()
    again = run_episodes(
        SHIPPED, specs, tmp_path, episodes=1, seed=3, on_result=lambda *a: seen.append(a)
    )
    assert [cached for _, _, cached in seen] == [True, True] and again == results
    # A run of other settings into this folder would have replaced these results.
    before = (tmp_path / "runs" / f"{specs[0].slug}.json").read_text()
    with pytest.raises(ValueError, match=r"measured with episodes=1 \(this run: episodes=2\)"):
        run_episodes(SHIPPED, specs, tmp_path, episodes=2, seed=3)
    assert (tmp_path / "runs" / f"{specs[0].slug}.json").read_text() == before
    timing = time_specs(SHIPPED, specs, starts=2, repeats=1)
    rows = control_rows(specs, results, timing)
    assert rows[0]["ms_ratio"] == 1.0
    assert rows[1]["ms_ratio"] == pytest.approx(timing[specs[1].text] / timing[specs[0].text])
    missing = parse_control_spec("grad:optim_steps=1")
    table = control_table([*rows, *control_rows([missing], {})])
    assert table.count("\n") == 2 + 3 - 1 and "not run" in table.splitlines()[-1]
    plot_control(rows, tmp_path / "control.png")
    plot_prediction(specs, results, tmp_path / "prediction.png")
    assert (tmp_path / "control.png").stat().st_size > 0
    assert (tmp_path / "prediction.png").stat().st_size > 0


def test_rows_pair_episodes_with_the_baseline():
    specs = [parse_control_spec("cem"), parse_control_spec("gradcem")]

    def result(returns):
        mean = sum(returns) / len(returns)
        std = (sum((r - mean) ** 2 for r in returns) / len(returns)) ** 0.5
        return {"returns": returns, "return_mean": mean, "return_std": std, "planning_ms": 1.0}

    results = {"cem": result([10.0, 20.0, 30.0]), "gradcem": result([12.0, 21.0, 36.0])}
    rows = control_rows(specs, results)
    assert rows[1]["diff_mean"] == pytest.approx(3.0)  # differences 2, 1, 6
    assert rows[1]["diff_sem"] == pytest.approx((7.0 / 3) ** 0.5)
    assert rows[0]["diff_mean"] == 0.0 and "ms_ratio" not in rows[0]
    assert "+3.0 ± 1.5" in control_table(rows)
    # Standard errors use the sample standard deviation: cem's returns 10, 20, 30 give 10 / √3.
    assert rows[0]["return_sem"] == pytest.approx(10.0 / 3**0.5)


def test_one_episode_has_a_paired_difference_but_no_standard_error():
    specs = [parse_control_spec("cem"), parse_control_spec("gradcem")]
    results = {
        name: {"returns": [value], "return_mean": value, "return_std": 0.0, "planning_ms": 1.0}
        for name, value in (("cem", 10.0), ("gradcem", 12.5))
    }
    results["gradcem"]["prediction"] = {"predicted_mean": None, "gap_mean": None}  # null
    rows = control_rows(specs, results)
    assert rows[1]["diff_mean"] == 2.5 and math.isnan(rows[1]["diff_sem"])
    assert "| 12.5 ± – | +2.5 ± – | 1.0 | – | – | – |" in control_table(rows)


def test_an_unreadable_cached_result_is_an_error_naming_it(tmp_path):
    spec = parse_control_spec("cem:optim_steps=1")
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / f"{spec.slug}.json").write_text('{"episodes": 1')
    with pytest.raises(RuntimeError, match=r"cached result .*cem_optim_steps=1\.json"):
        run_episodes(SHIPPED, [spec], tmp_path, episodes=1, seed=0)


def test_a_cached_result_of_another_checkpoint_at_the_same_path_is_evaluated_again(
    tmp_path, monkeypatch
):
    import shutil

    from gradcem_torchrl.training import checkpointing

    checkpoint = tmp_path / "model"
    shutil.copytree(SHIPPED, checkpoint)
    spec = parse_control_spec("cem:optim_steps=1,num_candidates=10,top_k=2")
    seen = []
    for _ in range(2):
        run_episodes(
            checkpoint, [spec], tmp_path, episodes=1, seed=0, on_result=lambda *a: seen.append(a[2])
        )
    assert seen == [False, True]
    monkeypatch.chdir(tmp_path)  # the same checkpoint, its path written another way
    run_episodes(
        Path("model"), [spec], tmp_path, episodes=1, seed=0, on_result=lambda *a: seen.append(a[2])
    )
    assert seen == [False, True, True]
    # Measured from this folder with a relative path, then read from another one.
    other = parse_control_spec("cem:optim_steps=1,num_candidates=12,top_k=2")
    run_episodes(Path("model"), [other], tmp_path, episodes=1, seed=0)
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    run_episodes(
        checkpoint, [other], tmp_path, episodes=1, seed=0, on_result=lambda *a: seen.append(a[2])
    )
    assert seen == [False, True, True, True]
    seen.pop()
    monkeypatch.setattr(checkpointing, "checkpoint_digest", lambda folder: "retrained")
    run_episodes(
        checkpoint, [spec], tmp_path, episodes=1, seed=0, on_result=lambda *a: seen.append(a[2])
    )
    assert seen == [False, True, True, False]
    path = tmp_path / "runs" / f"{spec.slug}.json"
    saved = json.loads(path.read_text())
    assert saved["checkpoint_digest"] == "retrained" and saved["device"] == "cpu"
    path.write_text(json.dumps({**saved, "device": "cuda"}))  # measured on another device
    with pytest.raises(ValueError, match=r"device='cuda' \(this run: device='cpu'\)"):
        run_episodes(checkpoint, [spec], tmp_path, episodes=1, seed=0)  # not replaced
    assert json.loads(path.read_text())["device"] == "cuda"


def test_the_checkpoint_digest_tells_checkpoints_apart(tmp_path):
    from gradcem_torchrl.training.checkpointing import checkpoint_digest, write_checksums

    folder = tmp_path / "ckpt"
    (folder / "model").mkdir(parents=True)
    (folder / "model" / "weights.pt").write_bytes(b"one")
    unverified = checkpoint_digest(folder)  # no checksums.json: the files' own digests
    write_checksums(folder)
    first = checkpoint_digest(folder)
    (folder / "model" / "weights.pt").write_bytes(b"two")
    assert checkpoint_digest(folder) == first  # checksums.json, as the loader verifies it
    write_checksums(folder)
    assert len({unverified, first, checkpoint_digest(folder)}) == 3
    archive = tmp_path / "checkpoint.pt"  # a checkpoint that is one file
    archive.write_bytes(b"one")
    before = checkpoint_digest(archive)
    archive.write_bytes(b"two")
    assert checkpoint_digest(archive) != before


def test_every_spec_is_timed_on_the_same_latents_on_one_thread(monkeypatch):
    import torch

    from gradcem_torchrl.training import builders

    seen: dict[int, list[float]] = {}
    threads_seen: list[int] = []
    threads = torch.get_num_threads()
    build = builders.build_planner

    class Recording:
        """A planner that notes the belief of each call it plans."""

        def __init__(self, planner):
            self.planner = planner

        def __getattr__(self, name):
            return getattr(self.planner, name)

        def __call__(self, td):
            seen.setdefault(id(self), []).append(float(td["belief"].sum()))
            threads_seen.append(torch.get_num_threads())
            return self.planner(td)

    monkeypatch.setattr(builders, "build_planner", lambda *a, **k: Recording(build(*a, **k)))
    specs = [
        parse_control_spec("cem:optim_steps=1,num_candidates=10,top_k=2"),
        parse_control_spec("grad:optim_steps=1,num_candidates=10,top_k=2"),
    ]
    torch.set_num_threads(2)
    try:
        time_specs(SHIPPED, specs, starts=3, repeats=4)
        assert torch.get_num_threads() == 2  # given back
    finally:
        torch.set_num_threads(threads)
    assert set(threads_seen) == {1}  # the figures are labelled "one thread"
    calls = [c for c in seen.values() if len(c) >= 4]  # the timed planners
    assert len(calls) == 2
    assert calls[0] == calls[1]  # each planner from latent 0, 1, 2, 0, ...
    assert len(set(calls[0][:3])) == 3


def test_the_timing_uses_the_checkpoint_and_seed_of_the_episodes(tmp_path, monkeypatch):
    # A run that saves a checkpoint between the episodes and the timing: one checkpoint,
    # found once, for both; and the seed given, not 0.
    from pipelines import bench_control

    seen = {}

    def episodes(checkpoint, specs, out, *, resolved, **kwargs):
        seen["episodes"] = resolved
        out.mkdir(parents=True)
        result = {"returns": [1.0, 2.0], "return_mean": 1.5, "return_std": 0.5, "planning_ms": 1}
        return {spec.text: result for spec in specs}

    def timing(checkpoint, specs, *, seed, **kwargs):
        seen["timing"], seen["seed"] = checkpoint, seed
        return {spec.text: 1.0 for spec in specs}

    monkeypatch.setattr(bench_control, "run_episodes", episodes)
    monkeypatch.setattr(bench_control, "time_specs", timing)
    argv = [SHIPPED, "--specs", "cem", "gradcem", "--out", tmp_path / "out", "--seed", "5"]
    threads = torch.get_num_threads()
    torch.set_num_threads(threads + 1)  # this process's threads are not what the figures ran on
    try:
        bench_control.main([str(a) for a in argv] + ["--timing-repeats", "1"])
    finally:
        torch.set_num_threads(threads)
    assert seen == {"episodes": SHIPPED, "timing": SHIPPED, "seed": 5}
    document = json.loads((tmp_path / "out" / "control.json").read_text())
    assert document["machine"]["torch_threads"] == 1
