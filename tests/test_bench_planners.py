"""The fast planning path, the compiled path and the planner benchmarks."""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest
import torch
from conftest import DriftEnv
from tensordict import TensorDict
from torchrl.data import Bounded

from gradcem_torchrl import GradCEMPlanner
from gradcem_torchrl.benchmarks import (
    LatencyCase,
    ModelSize,
    QualitySweep,
    latent_planning_env,
    matched_budgets,
    measure_case,
    peak_memory_bytes,
    plan_returns,
    planner_on,
    planner_spec,
    precision_pairs,
    profile_call,
    random_start,
    report,
    sweep_quality,
    time_interleaved,
    time_to_target,
)
from gradcem_torchrl.envs import PointMassEnv
from gradcem_torchrl.planners import (
    ActionAscent,
    PlannerConfig,
    SearchConfig,
    compiled_rollout,
    env_objective,
    optimize_sequences,
)
from gradcem_torchrl.planners.objective import _RolloutObjective
from gradcem_torchrl.world_model import LatentImaginationEnv, PlaNetWorldModel, WorldModelConfig
from gradcem_torchrl.world_model import rollout as rollout_module
from gradcem_torchrl.world_model.rollout import fast_elu, fast_tanh
from pipelines import bench_planners

TINY = ModelSize(belief=16, state=6, hidden=24)


@pytest.fixture
def one_thread():
    """Tiny ops with several threads on a busy machine mostly wait for the scheduler."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny_env(action_dim: int = 3) -> LatentImaginationEnv:
    return latent_planning_env(action_dim, TINY, seed=0)


def start(batch: tuple[int, ...]) -> TensorDict:
    torch.manual_seed(1)
    latent = {"state": torch.randn(*batch, TINY.state), "belief": torch.rand(*batch, TINY.belief)}
    return TensorDict(latent, batch_size=batch)


def stepwise_returns(model: PlaNetWorldModel, td: TensorDict, actions: torch.Tensor):
    """The reference: one full prior step and one reward-head call per imagined step."""
    candidates = actions.shape[-3]
    state = td["state"].unsqueeze(-2).expand(*actions.shape[:-2], TINY.state)
    belief = td["belief"].unsqueeze(-2).expand(*actions.shape[:-2], TINY.belief)
    total = torch.zeros(actions.shape[:-2])
    for action in actions.unbind(-2):
        state, _, belief = model.transition(state, belief, action)
        total = total + model.reward(state, belief).squeeze(-1)
    assert total.shape[-1] == candidates
    return total


@pytest.mark.parametrize(
    "batch, horizon, action_dim",
    [((), 7, 3), ((2,), 7, 3), ((2, 3), 7, 3), ((), 1, 1), ((2,), 1, 2)],
)
def test_fast_path_matches_env_rollout_and_stepwise_in_returns_and_gradients(
    batch, horizon, action_dim
):
    env = tiny_env(action_dim)
    td = start(batch)
    actions = (torch.rand(*batch, 5, horizon, action_dim) * 2 - 1).requires_grad_(True)
    direct = env.rollout_returns(td, actions)
    generic = _RolloutObjective(env, td, ("next", "reward"), "action")(actions)
    reference = stepwise_returns(env.model, td, actions)
    grads = [torch.autograd.grad(r.sum(), actions)[0] for r in (direct, generic, reference)]
    for other, grad in zip((generic, reference), grads[1:], strict=True):
        torch.testing.assert_close(direct, other, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(grads[0], grad, rtol=1e-5, atol=1e-7)
    assert grads[0].abs().sum() > 0
    with torch.no_grad():  # how the planners score: the exp/sigmoid activations
        scored = env.rollout_returns(td, actions)
    torch.testing.assert_close(scored, reference.detach(), rtol=1e-5, atol=1e-6)


def test_fast_path_bounds_memory_by_scoring_rewards_in_chunks(monkeypatch):
    env = tiny_env()
    td = start((2,))
    actions = torch.rand(2, 6, 9, 3) * 2 - 1
    flushed: list[int] = []  # steps scored per call of the reward head's rest
    flush = rollout_module._RewardSum._flush

    def counting(self):
        flushed.append(len(self._waiting))
        flush(self)

    monkeypatch.setattr(rollout_module._RewardSum, "_flush", counting)
    with torch.no_grad():
        whole = env.rollout_returns(td, actions)
        assert [n for n in flushed if n] == [9]  # 9 steps × 12 rows fit in 4096: one call
        flushed.clear()
        monkeypatch.setattr(rollout_module._RewardSum, "max_rows", 24)  # 2 steps of 2 × 6 rows
        chunked = env.rollout_returns(td, actions)
    assert [n for n in flushed if n] == [2, 2, 2, 2, 1]
    torch.testing.assert_close(whole, chunked, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize(
    "fast, exact", [(fast_elu, torch.nn.functional.elu), (fast_tanh, torch.tanh)]
)
def test_fast_activations_match_aten_with_and_without_a_graph(fast, exact):
    x = torch.linspace(-12, 12, 601).requires_grad_()
    (grad,) = torch.autograd.grad(fast(x).sum(), x)
    (reference,) = torch.autograd.grad(exact(x).sum(), x)
    torch.testing.assert_close(grad, reference, rtol=0, atol=0)
    with torch.no_grad():  # the exp/sigmoid path, in place on its temporaries only
        for dtype, tolerance in [(torch.float64, 1e-12), (torch.float32, 1e-6)]:
            y = x.detach().to(dtype)
            torch.testing.assert_close(fast(y), exact(y), rtol=tolerance, atol=tolerance)
            assert torch.equal(y, x.detach().to(dtype))


def test_sampled_imagination_keeps_its_random_stream():
    env = LatentImaginationEnv(tiny_env().model, Bounded(-1.0, 1.0, (3,)), sample=True)
    td, actions = start((2,)), torch.rand(2, 4, 5, 3)
    torch.manual_seed(3)
    first = env.rollout_returns(td, actions)
    torch.manual_seed(3)
    torch.testing.assert_close(first, env.rollout_returns(td, actions), rtol=0, atol=0)
    assert not torch.allclose(first, tiny_env().rollout_returns(td, actions))


def test_search_leaves_its_inputs_alone_and_in_place_ascent_is_the_same_step():
    mean, std = torch.zeros(3, 4, 2), torch.ones(3, 4, 2)
    config = SearchConfig(12, 3, 4, grad_steps=1, optimizer="adam")
    optimize_sequences(lambda a: -(a**2).sum((-2, -1)), mean, std, config, low=-0.5 * std[0, 0])
    assert (mean == 0).all() and (std == 1).all()
    actions, grad = torch.randn(5, 4, 2), torch.randn(5, 4, 2)
    for kind in ("sgd", "rmsprop", "adam"):
        copy = actions.clone()
        out_of_place = ActionAscent(kind, 0.1, actions).step(actions, grad)
        in_place = ActionAscent(kind, 0.1, copy).step(copy, grad, inplace=True)
        assert in_place is copy
        torch.testing.assert_close(out_of_place, in_place, rtol=0, atol=0)


def test_nan_returns_are_counted_over_the_whole_search():
    def objective(actions):
        # The first 5 of the 20 candidates of every call are NaN: 15 of the 60 CEM scores.
        returns = -(actions**2).sum((-2, -1))
        return torch.where(torch.arange(returns.shape[-1]) < 5, torch.nan, returns)

    with pytest.raises(FloatingPointError, match=r"NaN for 15 of 60 evaluated"):
        optimize_sequences(
            objective, torch.zeros(4, 2), torch.ones(4, 2), SearchConfig(20, 4, 3), method="cem"
        )


@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")
def test_compiled_rollout_and_planner_match_eager(one_thread):
    # A two-step horizon keeps the three compilations (forward with and without grad,
    # backward) to well under a minute on CPU.
    env = tiny_env(action_dim=2)
    td = start((2,))
    actions = (torch.rand(2, 6, 2, 2) * 2 - 1).requires_grad_(True)
    compiled = compiled_rollout(env)
    eager_returns = env.rollout_returns(td, actions)
    compiled_returns = compiled(td, actions)
    torch.testing.assert_close(compiled_returns, eager_returns, rtol=1e-5, atol=1e-6)
    grads = [torch.autograd.grad(r.sum(), actions)[0] for r in (eager_returns, compiled_returns)]
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-4, atol=1e-6)
    plans = []
    for compile_ in (False, True):
        planner = GradCEMPlanner(env, 2, 3, 6, 2, compile=compile_)
        planner._rollout = compiled if compile_ else None  # reuse the graphs compiled above
        torch.manual_seed(0)
        planner(td.clone())
        plans.append(planner.last_plan)
    for key in ("return", "action_sequence", "iteration_best_return"):
        torch.testing.assert_close(plans[1][key], plans[0][key], rtol=1e-4, atol=1e-5)
    # The compiled calls leave the model's Parameters in place (functional_call's tied
    # weights once came back as plain detached tensors: no gradients in training).
    assert all(isinstance(p, torch.nn.Parameter) for p in env.model.parameters())
    assert all(p.requires_grad for p in env.model.parameters())


@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")
def test_compiled_rollout_in_bf16_follows_the_models_weights(one_thread):
    # The bf16 copy is built and refreshed outside the compiled graph, at every call.
    env = tiny_env(action_dim=2)
    low = LatentImaginationEnv(env.model, env.action_spec, precision="bfloat16")
    td = start((2,))
    actions = (torch.rand(2, 6, 2, 2) * 2 - 1).requires_grad_(True)
    compiled = compiled_rollout(low)

    def value_and_grad(rollout):
        returns = rollout(td, actions)
        return returns.detach(), torch.autograd.grad(returns.sum(), actions)[0]

    for _ in range(2):  # before and after a weight update
        fast, fast_grad = value_and_grad(compiled)  # first: the copy is built here
        eager, eager_grad = value_and_grad(low.rollout_returns)
        assert fast.dtype == torch.float32
        torch.testing.assert_close(fast, eager, rtol=0.02, atol=0.01)  # bf16 rounding
        torch.testing.assert_close(fast_grad, eager_grad, rtol=0.05, atol=2e-3)
        with torch.no_grad():
            reference = env.rollout_returns(td, actions)
            for parameter in env.model.parameters():
                parameter.mul_(1.5)
        torch.testing.assert_close(fast, reference, rtol=0.05, atol=0.02)
    assert not torch.allclose(fast, value_and_grad(compiled)[0], atol=1e-3)  # new weights


def test_compiling_needs_a_direct_rollout():
    with pytest.raises(ValueError, match="rollout_returns"):
        compiled_rollout(DriftEnv())
    objective = env_objective(DriftEnv(), DriftEnv().reset(), rollout=lambda td, a: a.sum((-2, -1)))
    assert objective(torch.ones(4, 3, 3)).tolist() == [9.0] * 4


def test_timing_and_memory_helpers():
    times = time_interleaved({"a": lambda: None, "b": lambda: None}, repeats=4, warmup=0)
    assert {name: len(t) for name, t in times.items()} == {"a": 4, "b": 4}
    assert peak_memory_bytes(lambda: torch.empty(1 << 20).fill_(1.0)) >= 4 << 20
    a = torch.randn(64, 64)
    assert profile_call(lambda: a.relu().sum())["matmul_ms"] == 0.0
    matmuls = profile_call(lambda: [torch.addmm(a, a, a), a @ a, torch.bmm(a[None], a[None])])
    assert matmuls["matmul_ms"] > 0


def test_latency_case_measures_every_planner_against_torchrl_cem(one_thread, monkeypatch):
    import time

    from gradcem_torchrl import CEMPlanner
    from gradcem_torchrl.benchmarks import latency

    # Our CEM's calls take 40 ms more than they would: the timing must see exactly that.
    planning_call = latency._planning_call

    def slowed(planner, start, plans):
        call = planning_call(planner, start, plans)
        if not isinstance(planner, CEMPlanner):
            return call
        return lambda: (time.sleep(0.04), call())[1]

    monkeypatch.setattr(latency, "_planning_call", slowed)
    case = LatencyCase(8, horizon=3, action_dim=2, batch=2, iterations=2)
    rows = measure_case(case, size=TINY, repeats=3, memory=True)
    by_name = {row["planner"]: row for row in rows}
    assert min(by_name["cem"]["ms_all"]) >= 40.0
    assert by_name["cem"]["ms"] == sorted(by_name["cem"]["ms_all"])[1]  # the median of 3
    baseline = by_name["torchrl_cem"]
    assert by_name["cem"]["ratio"] == pytest.approx(by_name["cem"]["ms"] / baseline["ms"])
    assert [row["planner"] for row in rows] == [
        "gradcem",
        "cem",
        "grad",
        "torchrl_cem",
        "torchrl_mppi",
    ]
    assert baseline["ratio"] == pytest.approx(1.0)
    assert all(row["ms"] > 0 and row["peak_mb"] >= 0 and len(row["ms_all"]) == 3 for row in rows)
    assert baseline["matmul_ratio"] == pytest.approx(baseline["matmul_ms"] / baseline["ms"])
    assert all(row["matmul_ms"] > 0 for row in rows)
    ours = [by_name[name] for name in ("gradcem", "cem", "grad")]
    assert all(row["plan_return"] is not None and row["plan_return_se"] >= 0 for row in ours)
    assert baseline["plan_return"] is None and by_name["torchrl_mppi"]["plan_return"] is None


def test_plan_returns_score_the_plans_in_float32_from_the_start():
    env = latent_planning_env(2, TINY, seed=0)
    start = random_start(env, 2, seed=0)
    generator = torch.Generator().manual_seed(0)
    plans = [torch.rand(2, 5, 2, generator=generator) * 2 - 1 for _ in range(3)]  # [B, H, A]
    found = plan_returns(env, start, [plan.to(torch.bfloat16) for plan in plans])
    bf16_plans = torch.stack([plan.to(torch.bfloat16).float() for plan in plans], -3)
    with torch.no_grad():
        expected = env.rollout_returns(start, bf16_plans)  # [B, calls]
    assert found["plan_return"] == pytest.approx(float(expected.mean()), rel=1e-5)
    assert found["plan_return_se"] == pytest.approx(float(expected.std() / 6**0.5), rel=1e-4)
    assert plan_returns(env, start, []) == {"plan_return": None, "plan_return_se": None}


def test_quality_sweep_scores_bf16_plans_in_float32_and_pairs_them(one_thread, tmp_path):
    env = latent_planning_env(2, TINY, seed=0)
    starts = random_start(env, 3, seed=1)
    sweep = QualitySweep(candidates=(12,), iterations=(2,), planners=("cem", "cem+bf16"), runs=3)
    rows = sweep_quality(env, starts, 5, sweep, seed=4)
    full, low = rows
    assert low["planner"] == "cem+bf16" and len(low["plan_returns"]) == 3
    # Both rows' means are of the float32-scored plans (the bf16 one's own returns differ).
    for row in rows:
        assert row["return_mean"] == pytest.approx(sum(row["plan_returns"]) / 3)
    assert low["returns"] != low["plan_returns"]
    # Run i of either planner starts from starts[i % 3] with the seed 4 + i: replaying run 1
    # of the float32 planner gives its plan, whose float32 return is the one recorded.
    planner = planner_on(
        planner_spec("cem", planning_horizon=5, optim_steps=2, num_candidates=12, top_k=2), env
    )
    torch.manual_seed(5)
    with torch.no_grad():
        planner(starts[1].clone())
        expected = env.rollout_returns(starts[1], planner.last_plan["action_sequence"][None])
    assert full["plan_returns"][1] == pytest.approx(float(expected), rel=1e-5)
    assert full["plan_returns"][1] == pytest.approx(full["returns"][1], rel=1e-5)
    (pair,) = precision_pairs(rows)
    differences = [a - b for a, b in zip(low["plan_returns"], full["plan_returns"], strict=True)]
    assert pair["planner"] == "cem" and pair["runs"] == 3
    assert pair["difference"] == pytest.approx(sum(differences) / 3)
    assert pair["ms_ratio"] == pytest.approx(low["ms"] / full["ms"])
    assert report.plot_precision({"tiny": [pair]}, tmp_path / "p.png").stat().st_size > 0
    # The toy env has no learned model: no float32 rescoring, and no bf16 planning.
    toy = PointMassEnv.single_obstacle(dims=2, horizon=5)
    toy_rows = sweep_quality(
        toy,
        toy.reset().unsqueeze(0),
        5,
        QualitySweep(candidates=(8,), iterations=(1,), planners=("cem",), runs=1),
    )
    assert toy_rows[0]["plan_returns"] is None and precision_pairs(toy_rows) == []
    with pytest.raises(ValueError, match="needs a learned model"):
        sweep_quality(
            toy,
            toy.reset().unsqueeze(0),
            5,
            QualitySweep(candidates=(8,), iterations=(1,), planners=("cem+bf16",), runs=1),
        )


def test_precision_pairs_match_twins_at_the_same_budget_only():
    def row(planner, candidates, scored, ms=1.0):
        return dict(
            planner=planner, candidates=candidates, iterations=2, plan_returns=scored, ms=ms
        )

    rows = [
        row("gradcem+stale", 10, [1.0, 2.0]),
        row("gradcem+bf16+stale", 10, [2.0, 4.0], ms=3.0),  # twin: gradcem+stale at G=10
        row("gradcem+bf16", 10, [0.0, 0.0]),  # no float32 gradcem in the rows
        row("cem+bf16", 20, [1.0, 1.0]),  # cem only at G=10
        row("cem", 10, [1.0, 1.0]),
    ]
    (pair,) = precision_pairs(rows)
    assert (pair["planner"], pair["float32"], pair["bfloat16"]) == ("gradcem+stale", 1.5, 3.0)
    assert pair["difference"] == 1.5 and pair["difference_sem"] == pytest.approx(0.5)
    assert pair["ms_ratio"] == 3.0


def test_quality_analysis():
    def row(planner, candidates, iterations, ms, ret):
        return dict(
            planner=planner,
            candidates=candidates,
            iterations=iterations,
            ms=ms,
            return_mean=ret,
            return_sem=0.01,
        )

    rows = [
        row("cem", 10, 1, 1.0, -5.0),
        row("cem", 100, 1, 9.0, -2.0),
        row("gradcem", 10, 1, 3.0, -1.0),
        row("gradcem", 100, 1, 20.0, -1.5),
    ]
    reached = {(r["fraction"], r["planner"]): r["ms"] for r in time_to_target(rows, [0.5, 1.0])}
    assert reached == {
        (0.5, "cem"): 9.0,
        (0.5, "gradcem"): 3.0,
        (1.0, "cem"): None,
        (1.0, "gradcem"): 3.0,
    }
    (matched,) = matched_budgets(rows)
    assert matched["gradcem_candidates"] == 10 and matched["cem_candidates"] == 100
    assert matched["matches"] and matched["difference"] == pytest.approx(1.0)


def test_benchmark_script_runs_in_a_tiny_configuration(tmp_path):
    threads = torch.get_num_threads()
    results = bench_planners.main(
        ["--preset", "quick", "--out", str(tmp_path), "--runs", "2", "--repeats", "1"]
    )
    assert torch.get_num_threads() == threads  # restored
    assert results["machine"]["torch_threads"] == 1
    assert {row["planner"] for row in results["latency"]} >= {"cem", "torchrl_cem"}
    assert set(results["quality"]) == {"toy D=2", "world model (random weights)"}
    for name in ("latency.json", "quality.json", "latency.png", "quality.png", "summary.md"):
        assert (tmp_path / name).stat().st_size > 0
    saved = json.loads((tmp_path / "quality.json").read_text())
    assert saved["panels"]["toy D=2"]["time_to_target"]
    summary = (tmp_path / "summary.md").read_text()
    assert "ratio to TorchRL CEM" in summary and "Time in matrix products" in summary
    # Quality alone into that folder: the summary keeps the latency its JSON still holds.
    bench_planners.main(
        ["--preset", "quick", "--out", str(tmp_path), "--runs", "2", "--what", "quality"]
    )
    summary = (tmp_path / "summary.md").read_text()
    assert "## Latency, measured earlier (latency.json)" in summary
    assert "ratio to TorchRL CEM" in summary and "Quality per compute" in summary


def test_benchmark_presets_and_overrides():
    args = bench_planners.parse_args(
        ["--out", "x", "--num-candidates", "10", "100", "--horizons", "30", "--planners", "cem"]
    )
    config = bench_planners.resolve(args)
    assert [c.label for c in config.cases] == ["G=10 H=30 A=6 B=1", "G=100 H=30 A=6 B=1"]
    assert config.planners == ("cem",)
    assert config.sweep.planners == ("cem",) and config.sweep.candidates == (10, 100)
    assert config.sweep.iterations == QualitySweep().iterations  # not asked: the preset's
    args = bench_planners.parse_args(
        ["--out", "x", "--planners", "cem+bf16", "torchrl_cem", "--optim-steps", "10", "--toy-dims"]
    )
    config = bench_planners.resolve(args)
    assert config.planners == ("cem+bf16", "torchrl_cem")  # latency: against TorchRL's
    assert config.sweep.planners == ("cem+bf16",)  # quality: TorchRL's expose no plan
    assert config.sweep.iterations == (10,) and config.toy_dims == ()
    full = bench_planners.PRESETS["planet"].cases
    assert len(full) == 4 * 2 * 3 * 2 and LatencyCase(1000, 12, 1, 1) in full
    assert QualitySweep().top_k(1000) == 100
    assert WorldModelConfig().belief_size == bench_planners.PRESETS["cpu"].size.belief


def test_the_stale_variant_acts_on_its_last_gradient_step_not_on_cems_pick():
    # Ranked by pre-step returns, the best *evaluated* sequence at T=1 is a sample's: CEM's
    # pick, with the gradient step timed and thrown away. The variant acts on the step.
    env = PointMassEnv.single_obstacle(dims=10, horizon=10)
    start = env.reset()
    budget = {"planning_horizon": 10, "num_candidates": 20, "top_k": 4, "optim_steps": 1}
    plans = {}
    for spec in ("cem", "gradcem+stale"):
        planner = planner_on(planner_spec(spec, warm_start=False, **budget), env)
        torch.manual_seed(0)
        planner(start.clone())
        plans[spec] = planner.last_plan["action_sequence"]
    assert not torch.equal(plans["gradcem+stale"], plans["cem"])


def test_planner_specs_name_variants_and_refuse_bad_ones():
    config = planner_spec("gradcem+stale+compile", num_candidates=100, top_k=10, optim_steps=3)
    assert (config.name, config.rank, config.compile, config.optim_steps) == (
        "gradcem",
        "stale",
        True,
        3,
    )
    assert config.act_on == "final"  # the authors' code acts on the stepped slot
    assert planner_spec("cem+cudagraphs").compile_mode == "reduce-overhead"
    assert planner_spec("cem").rank == "rescore" and not planner_spec("cem").compile
    assert planner_spec("gradcem+gradtop", top_k=7).grad_top == 7
    assert planner_spec("gradcem+gradtop").grad_top == PlannerConfig().top_k
    assert planner_spec("gradcem").grad_top is None
    for bad, message in [
        ("cem+fast", "Unknown planner variant 'fast'"),
        ("ilqr", "Unknown planner 'ilqr'"),
        ("torchrl_cem+compile", "TorchRL's planners have no variants"),
        ("cem+stale", "only Grad+CEM ranks"),
        ("grad+gradtop", "only Grad+CEM refits to elites"),
    ]:
        with pytest.raises(ValueError, match=re.escape(message)):
            planner_spec(bad)


def _script_commands(module: str) -> list[list[str]]:
    """The argv of every ``python3 -m MODULE`` call of the prepared GPU script."""
    script = (Path(__file__).parents[1] / "pipelines" / "bench_gpu.sh").read_text()
    debug = re.search(r"local debug=\((.*)\)", script).group(1)  # the bash array
    script = script.replace('"${debug[@]}"', debug).replace("\\\n", " ")
    commands = script.split(f"python3 -m {module} ")[1:]
    return [c.split("\n")[0].replace('"$out', "out").replace('"', "").split() for c in commands]


def test_prepared_gpu_script_installs_what_the_package_imports():
    # The training steps import the episode logs' codecs: a requirement neither on the image
    # nor among the wheels fails every step that trains (zstandard once did).
    root = Path(__file__).parents[1]
    script = (root / "pipelines" / "bench_gpu.sh").read_text().replace("\\\n", " ")

    def array(name: str) -> set[str]:
        words = re.search(rf"^{name}=\(([^)]*)\)", script, re.M).group(1).split()
        return {re.split(r"[=<>\[]", word)[0].lower().replace("_", "-") for word in words}

    pyproject = (root / "pyproject.toml").read_text()
    core = re.search(r"^dependencies = \[(.*?)\]", pyproject, re.M | re.S).group(1)
    logs = re.search(r"^logs = \[(.*?)\]", pyproject, re.M).group(1)
    needed = {re.split(r"[=<>\[]", r)[0].lower() for r in re.findall(r'"([^"]+)"', core + logs)}
    assert needed <= array("WHEELS") | array("IMAGE_HAS"), needed - array("WHEELS")


def test_prepared_gpu_script_names_valid_planners_and_options(monkeypatch):
    # The script's flags, as the GPU machine parses them: --device cuda is checked there.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    commands = _script_commands("pipelines.bench_planners")
    assert len(commands) == 2
    for argv in commands:
        args = bench_planners.parse_args(argv)
        assert args.device == "cuda" and args.what == ["latency"]
        for spec in args.planners:
            planner_spec(spec)
    from pipelines import evaluate, train

    runs = [train.parse_args(argv) for argv in _script_commands("pipelines.train")]
    assert {args.preset for args in runs} == {"debug", "pixels-cpu"}
    checked = [evaluate.parse_args(argv) for argv in _script_commands("pipelines.evaluate")]
    assert len(checked) == 4
    assert all(args.device == "cuda" for args in [*runs, *checked])


def test_a_bf16_quality_run_with_toy_panels_is_refused_before_anything_runs(tmp_path):
    # The toy point mass has no bf16 copy: the sweep used to fail after the toy's float32 runs.
    argv = ["--preset", "quick", "--what", "quality", "--planners", "cem", "cem+bf16"]
    with pytest.raises(SystemExit, match=r"cem\+bf16 imagine in .* give --toy-dims with no"):
        bench_planners.main([*argv, "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()


def test_prepared_gpu_script_refuses_a_folder_of_an_earlier_run(tmp_path):
    # A rerun into the same folder would append its steps to the earlier run's steps.tsv.
    script = Path(__file__).parents[1] / "pipelines" / "bench_gpu.sh"
    earlier = tmp_path / "gpu" / "steps.tsv"
    earlier.parent.mkdir()
    earlier.write_text("train-debug\t0\t12\n")
    done = subprocess.run(
        ["bash", str(script), "run"],
        env={**os.environ, "OUT": str(tmp_path)},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 1
    assert "holds an earlier run's results" in done.stderr
    assert earlier.read_text() == "train-debug\t0\t12\n"


def test_start_latents_are_filtered_one_episode_at_a_time(monkeypatch):
    # A filter run across an episode's reset describes no state the env can be in.
    import dataclasses

    from gradcem_torchrl.benchmarks import observed_latents
    from gradcem_torchrl.envs import make_env
    from gradcem_torchrl.training.inference import load_agent

    config, agent = load_agent(Path(__file__).parents[1] / "checkpoints" / "cartpole-swingup")
    env = make_env(dataclasses.replace(config.env, max_episode_steps=20))
    observe, lengths = agent.model.observe, []

    def recording(data):
        lengths.append(data.batch_size[-1])
        return observe(data)

    monkeypatch.setattr(agent.model, "observe", recording)
    latents = observed_latents(agent.model, env, 8, steps=100)
    assert lengths == [20] * 5 and latents.batch_size == (8,)
    assert bool(latents["belief"].isfinite().all())
