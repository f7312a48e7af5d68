"""Named planner settings, the authors' semantics, gradient steps on the best M, CLI flags."""

from __future__ import annotations

import argparse
import dataclasses
import warnings

import numpy as np
import pytest
import torch

from gradcem_torchrl.envs import PointMassConfig
from gradcem_torchrl.planners import ActionAscent, PlannerConfig, SearchConfig, optimize_sequences
from gradcem_torchrl.planners.settings import (
    SETTING_FIELDS,
    SETTINGS,
    add_planner_arguments,
    planner_from_args,
    planner_settings,
    with_settings,
)

TARGET = torch.tensor([0.5, -0.5, 0.2])


def objective(actions: torch.Tensor) -> torch.Tensor:
    return -((actions - TARGET) ** 2).sum((-2, -1))


def search(config: SearchConfig, seed: int = 0, shape=(4, 3), method: str = "gradcem"):
    torch.manual_seed(seed)
    mean, std = torch.zeros(shape), torch.ones(shape)
    return optimize_sequences(objective, mean, std, config, method=method)


def test_every_setting_names_every_field_with_a_valid_value():
    assert set(SETTINGS) == {"default", "authors", "paper"}
    for name, values in SETTINGS.items():
        assert set(values) == set(SETTING_FIELDS), name
        config = with_settings(PlannerConfig(name="gradcem", num_candidates=20, top_k=4), name)
        assert {k: getattr(config, k) for k in SETTING_FIELDS} == values
        for method in ("gradcem", "cem", "grad"):
            config.search.check(method)


def test_default_setting_is_the_config_defaults_and_the_documented_choice():
    config = PlannerConfig()
    assert {k: getattr(config, k) for k in SETTING_FIELDS} == SETTINGS["default"]
    # The tuned defaults (README, "Receding horizon on a learned model").
    assert (config.optimizer, config.lr, config.rank, config.warm_start) == (
        "adam",
        0.1,
        "rescore",
        True,
    )
    assert (config.act_on, config.grad_top, config.reset_redrawn) == ("best", None, True)
    # The planners' own keyword defaults are the same setting.
    from gradcem_torchrl import GradCEMPlanner, PointMassEnv

    planner = GradCEMPlanner(PointMassEnv.single_obstacle(dims=2), 5, 2, 10, 2)
    search = planner.search
    assert (search.optimizer, search.lr, search.rank, planner.warm_start) == (
        "adam",
        0.1,
        "rescore",
        True,
    )


def test_authors_and_paper_settings_are_what_their_sources_say():
    authors = planner_settings("authors")
    assert authors["optimizer"] == "rmsprop" and authors["lr"] == 0.1
    assert authors["max_grad_norm"] == 1.0 and authors["rank"] == "stale"
    assert authors["act_on"] == "final" and authors["reset_redrawn"] is False
    assert authors["warm_start"] is False and authors["grad_top"] is None
    paper = planner_settings("paper")
    assert paper["optimizer"] == "sgd" and paper["rank"] == "rescore"
    assert paper["act_on"] == "best" and paper["grad_top"] is None
    with pytest.raises(ValueError, match="Unknown planner settings 'nope'"):
        planner_settings("nope")


def test_settings_keep_the_budget():
    base = PlannerConfig(planning_horizon=7, optim_steps=3, num_candidates=30, top_k=5)
    config = with_settings(base, "paper")
    assert (config.planning_horizon, config.optim_steps, config.num_candidates, config.top_k) == (
        7,
        3,
        30,
        5,
    )


def test_a_setting_given_to_cem_keeps_only_the_fields_cem_reads():
    from gradcem_torchrl import CEMPlanner, PointMassEnv

    env = PointMassEnv.single_obstacle(dims=2)
    with pytest.raises(TypeError, match=r"CEMPlanner has no option .*'optimizer'"):
        CEMPlanner(env, 5, 2, 10, 2, **planner_settings("authors"))
    cem = planner_settings("authors", "cem")
    assert set(cem) == {"init_std", "min_std", "act_on", "warm_start"}
    assert CEMPlanner(env, 5, 2, 10, 2, **cem).search.act_on == "final"


def test_final_cem_acts_on_the_last_mean_and_reports_its_return():
    config = SearchConfig(20, 4, 5, act_on="final")
    plan = search(config, method="cem")
    torch.testing.assert_close(plan["action_sequence"], plan["mean"])
    torch.testing.assert_close(plan["return"], objective(plan["mean"].unsqueeze(-3)).squeeze(-1))


def test_final_gradcem_acts_on_the_first_ranked_slot_after_its_unevaluated_step():
    # Replays the authors' loop by hand: the acted sequence is the argmax of the last stale
    # returns, moved by one more RMSprop step that was never scored.
    config = SearchConfig(
        10,
        3,
        1,
        optimizer="rmsprop",
        rank="stale",
        act_on="final",
        reset_redrawn=False,
        max_grad_norm=None,
    )
    torch.manual_seed(0)
    start = torch.randn(10, 4, 3)  # what _sample draws from N(0, 1) with this seed
    leaf = start.clone().requires_grad_(True)
    returns = objective(leaf)
    (grad,) = torch.autograd.grad(returns.sum(), leaf)
    stepped = ActionAscent("rmsprop", 0.1, start).step(start, grad)
    expected = stepped[returns.argmax()]
    plan = search(config)
    torch.testing.assert_close(plan["action_sequence"], expected)
    assert not torch.allclose(plan["action_sequence"], start[returns.argmax()])


def test_final_acts_on_each_batch_entrys_own_first_ranked_slot():
    # Three problems at once, each with its own target: the acted sequence of entry b is
    # entry b's first-ranked slot (by its last, stale, returns) after one more SGD step.
    targets = torch.tensor([[0.5], [-0.5], [0.0]]).expand(3, 3).unsqueeze(-2)  # [3, 1, 3]

    def batched(actions: torch.Tensor) -> torch.Tensor:  # [3, G, 4, 3] -> [3, G]
        return -((actions - targets.unsqueeze(-3)) ** 2).sum((-2, -1))

    seen: list[torch.Tensor] = []

    def spy(actions: torch.Tensor) -> torch.Tensor:
        seen.append(actions.detach().clone())
        return batched(actions)

    config = SearchConfig(
        10, 3, 2, optimizer="sgd", lr=0.1, rank="stale", act_on="final", max_grad_norm=None
    )
    torch.manual_seed(0)
    plan = optimize_sequences(spy, torch.zeros(3, 4, 3), torch.ones(3, 4, 3), config)
    last = seen[-2]  # the last gradient pass (the final call scores the acted sequences)
    first = batched(last).argmax(-1)  # [3]
    stepped = last + 0.1 * (-2 * (last - targets.unsqueeze(-3)))
    torch.testing.assert_close(plan["action_sequence"], stepped[torch.arange(3), first])


def test_best_acts_on_an_evaluated_sequence_final_may_not():
    for act_on in ("best", "final"):
        plan = search(SearchConfig(16, 3, 4, rank="stale", act_on=act_on))
        torch.testing.assert_close(
            plan["return"], objective(plan["action_sequence"].unsqueeze(-3)).squeeze(-1)
        )
    best = search(SearchConfig(16, 3, 4, rank="stale"))
    assert best["return"] >= best["iteration_best_return"].max() - 1e-6


class Recording:
    """An objective that records the population shapes it is asked to score."""

    def __init__(self) -> None:
        self.shapes: list[tuple[int, ...]] = []
        self.graph: list[bool] = []

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        self.shapes.append(tuple(actions.shape))
        self.graph.append(actions.requires_grad)
        return objective(actions)


def test_grad_top_steps_only_the_best_m_of_a_full_scoring():
    recorder = Recording()
    torch.manual_seed(0)
    config = SearchConfig(20, 4, 3, grad_top=5, optimizer="adam", lr=0.05)
    optimize_sequences(recorder, torch.zeros(4, 3), torch.ones(4, 3), config)
    # Per iteration: score all 20 (no graph), one gradient pass on 5, rescore the 5.
    assert recorder.shapes == [(20, 4, 3), (5, 4, 3), (5, 4, 3)] * 3
    assert recorder.graph == [False, True, False] * 3


def test_grad_top_moves_exactly_the_best_m_candidates():
    torch.manual_seed(0)
    population = torch.randn(12, 4, 3)
    returns = objective(population)
    top = returns.topk(4).indices
    seen: list[torch.Tensor] = []

    def spy(actions: torch.Tensor) -> torch.Tensor:
        seen.append(actions.detach().clone())
        return objective(actions)

    torch.manual_seed(0)
    config = SearchConfig(12, 3, 1, grad_top=4, optimizer="sgd", lr=0.1, max_grad_norm=None)
    optimize_sequences(spy, torch.zeros(4, 3), torch.ones(4, 3), config)
    torch.testing.assert_close(seen[0], population)
    torch.testing.assert_close(seen[1], population[top])  # the stepped ones, before the step
    grad = -2 * (population[top] - TARGET)
    torch.testing.assert_close(seen[2], population[top] + 0.1 * grad)


def test_grad_top_writes_the_stepped_candidates_back_into_the_population():
    torch.manual_seed(0)
    population = torch.randn(12, 4, 3)  # what the search samples first with this seed
    returns = objective(population)
    top = returns.topk(4).indices
    stepped = population.clone()
    stepped[top] = population[top] + 0.1 * (-2 * (population[top] - TARGET))  # one SGD step
    rescored = objective(stepped)  # the 8 others keep their returns, the 4 are rescored
    elites = stepped[rescored.topk(3).indices]
    torch.manual_seed(0)
    config = SearchConfig(12, 3, 1, grad_top=4, optimizer="sgd", lr=0.1, max_grad_norm=None)
    plan = optimize_sequences(objective, torch.zeros(4, 3), torch.ones(4, 3), config)
    torch.testing.assert_close(plan["mean"], elites.mean(0))
    torch.testing.assert_close(plan["std"], elites.std(0, correction=0))


def test_grad_top_keeps_per_candidate_optimiser_state():
    # Adam state of candidate i follows candidate i: stepping a subset twice equals two
    # steps of a one-candidate optimiser.
    population = torch.zeros(5, 2, 1)
    ascent = ActionAscent("adam", 0.1, population)
    index = torch.tensor([3])
    part = population[index].clone()
    for grad in (1.0, -0.5):
        part = ascent.step(part, torch.full_like(part, grad), index=index)
    reference = ActionAscent("adam", 0.1, torch.zeros(1, 2, 1))
    alone = torch.zeros(1, 2, 1)
    for grad in (1.0, -0.5):
        alone = reference.step(alone, torch.full_like(alone, grad))
    torch.testing.assert_close(part, alone)
    assert torch.equal(ascent._square_avg[[0, 1, 2, 4]], torch.zeros(4, 2, 1))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(grad_top=0), "grad_top must be between 1"),
        (dict(grad_top=21), "grad_top must be between 1"),
        (dict(act_on="mean"), "Unknown act_on 'mean'"),
        (dict(init_std=float("nan")), "init_std must be a finite number, got nan"),
        (dict(lr=float("nan")), "lr must be a finite number, got nan"),
        (dict(min_std=float("inf")), "min_std must be a finite number, got inf"),
        (dict(max_grad_norm=float("nan")), "max_grad_norm must be a finite number"),
        (dict(grad_steps=1.5), "grad_steps must be an integer, got 1.5"),
        (dict(grad_top=True), "grad_top must be an integer, got True"),
    ],
)
def test_bad_new_search_options_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SearchConfig(20, 4, 3, **kwargs)
    with pytest.raises(ValueError, match=r"num_candidates must be an integer, got 20\.0"):
        SearchConfig(20.0, 4, 3)


def redrawn_first_steps(reset_redrawn: bool) -> torch.Tensor:
    """|step| of the candidates redrawn before iteration 2, in that iteration (RMSprop 0.1)."""
    seen: list[torch.Tensor] = []

    def spy(actions: torch.Tensor) -> torch.Tensor:
        seen.append(actions.detach().clone())
        return objective(actions)

    torch.manual_seed(0)
    config = SearchConfig(
        12, 3, 2, optimizer="rmsprop", max_grad_norm=None, reset_redrawn=reset_redrawn
    )
    optimize_sequences(spy, torch.zeros(4, 3), torch.ones(4, 3), config)
    # Calls: gradient pass, rescoring, per iteration.
    before, after, ranked = seen[2], seen[3], seen[1]
    redrawn = (before != ranked).flatten(1).any(-1)
    assert int(redrawn.sum()) == 12 - 3
    return (after - before)[redrawn].abs()


def test_redrawn_candidates_take_rmsprops_fresh_first_step_unless_state_is_kept():
    # RMSprop's first step is lr / sqrt(1 - alpha) = 1 per coordinate, whatever the gradient.
    torch.testing.assert_close(redrawn_first_steps(True), torch.ones(9, 4, 3), rtol=0, atol=1e-4)
    kept = redrawn_first_steps(False)
    assert float((kept - 1).abs().mean()) > 0.1


def parse(argv: list[str], base: PlannerConfig | None = None, **kwargs) -> PlannerConfig:
    parser = argparse.ArgumentParser()
    add_planner_arguments(parser, **kwargs)
    return planner_from_args(base or PlannerConfig(), parser.parse_args(argv))


def test_cli_flags_are_the_field_names_and_apply_after_settings():
    config = parse(["--settings", "authors", "--lr", "0.02", "--grad-top", "7", "--warm-start"])
    assert (config.rank, config.lr, config.grad_top, config.warm_start) == ("stale", 0.02, 7, True)
    assert parse(["--max-grad-norm", "none"]).max_grad_norm is None
    assert parse(["--grad-top", "none"], PlannerConfig(grad_top=3)).grad_top is None
    assert parse(["--planner", "cem"]).name == "cem"
    base = PlannerConfig(num_candidates=33, top_k=3)
    assert parse(["--num-candidates", "50", "--top-k", "5"]).num_candidates == 50
    assert parse(["--planning-horizon", "3", "--optim-steps", "2"]).planning_horizon == 3
    assert parse([], base) == base


def test_cli_rejects_bad_values_with_the_flag_name(capsys):
    with pytest.raises(SystemExit):
        parse(["--grad-top", "many"])
    err = capsys.readouterr().err
    assert "--grad-top" in err and "expected int or 'none', got 'many'" in err
    flags = (
        ("--rank", "best"),
        ("--optimizer", "lbfgs"),
        ("--planner", "mppi"),
        ("--settings", "nope"),
    )
    for flag, value in flags:
        with pytest.raises(SystemExit):
            parse([flag, value])
        assert f"{flag}: invalid choice: '{value}'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse(["--lr", "fast"])
    assert "--lr: invalid float value: 'fast'" in capsys.readouterr().err
    for flag, value in (("--lr", "nan"), ("--init-std", "inf"), ("--max-grad-norm", "inf")):
        with pytest.raises(SystemExit):
            parse([flag, value])
        assert f"{flag}: expected a finite number, got '{value}'" in capsys.readouterr().err
    # An option the chosen planner does not read is named, not ignored without a word.
    with pytest.warns(UserWarning, match="--keep-elites, --min-std: not read by the grad plan"):
        parse(["--planner", "grad", "--lr", "0.5", "--keep-elites", "--min-std", "0.1"])
    with pytest.warns(UserWarning, match="--lr: not read by the cem planner"):
        parse(["--planner", "cem", "--lr", "0.5"])
    with pytest.warns(UserWarning, match="--init-std: not read by the torchrl_cem planner"):
        parse(["--planner", "torchrl_cem", "--init-std", "0.5"])
    with pytest.warns(UserWarning, match="--settings authors: not read by the torchrl_cem"):
        parse(["--planner", "torchrl_cem", "--settings", "authors"])
    with pytest.warns(UserWarning, match="--mppi-temperature: not read by the cem planner"):
        parse(["--planner", "cem", "--mppi-temperature", "2"])
    assert parse(["--planner", "torchrl_mppi", "--mppi-temperature", "2"]).mppi_temperature == 2
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parse(["--planner", "cem", "--keep-elites", "--settings", "authors"])
        parse(["--keep-elites"], name=False)  # several planners: each reads its own
    # A pipeline comparing planners (toy's --planners) names an option none of them reads.
    compared = argparse.Namespace(planners=["cem", "torchrl_cem"], lr=0.5, settings=None)
    with pytest.warns(UserWarning, match=r"--lr: not read by the cem or torchrl_cem planner"):
        planner_from_args(PlannerConfig(), compared)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        planner_from_args(
            PlannerConfig(), argparse.Namespace(planners=["cem", "grad"], lr=0.5, settings=None)
        )
    # Without --planner (pipelines that compare planners), the base's name is kept.
    assert parse([], PlannerConfig(name="cem"), name=False).name == "cem"
    assert parse(["--planner", "cem", "--no-warm-start", "--keep-elites"]).warm_start is False
    with pytest.raises(SystemExit):
        parse(["--planner", "cem"], name=False)


def test_authors_layout_replays_their_loop_exactly():
    for n in (5, 7):
        np.random.seed(0)
        expected = []
        for x in np.linspace(-0.7, 1.3, n):
            for y in np.linspace(-0.7, 1.3, n):
                x = x + np.random.uniform(-0.1 / n, 0.1 / n)
                y = y + np.random.uniform(-0.1 / n, 0.1 / n)
                expected.append([x, y])
        config = PointMassConfig(obstacles="grid", grid_size=n, layout="authors")
        np.testing.assert_array_equal(
            config.obstacle_centres().numpy(), np.asarray(expected, dtype=np.float32)
        )
    seeded = PointMassConfig(obstacles="grid", grid_size=5).obstacle_centres()
    assert not torch.allclose(
        seeded, PointMassConfig(obstacles="grid", grid_size=5, layout="authors").obstacle_centres()
    )


def test_origin_inside_an_obstacle_for_the_grids_the_readme_names():
    def inside(layout: str) -> list[int]:
        sizes = []
        for n in range(5, 11):
            config = PointMassConfig(obstacles="grid", grid_size=n, layout=layout)
            if bool((config.obstacle_centres().norm(dim=-1) < config.radius).any()):
                sizes.append(n)
        return sizes

    assert inside("seeded") == [7, 9, 10]
    assert inside("authors") == [6, 7, 9, 10]


def test_unknown_layout_is_named():
    with pytest.raises(ValueError, match="unknown layout 'grid'"):
        dataclasses.replace(PointMassConfig(), layout="grid")


def test_a_nan_action_gradient_with_finite_returns_is_reported():
    def masked_sqrt(actions: torch.Tensor) -> torch.Tensor:
        # Finite returns, but the untaken branch's sqrt of a negative number poisons the
        # gradient wherever an action is negative.
        safe = torch.where(actions > 0, actions.sqrt(), torch.zeros_like(actions))
        return safe.sum((-2, -1))

    with pytest.raises(FloatingPointError, match=r"action-gradient .* NaN or infinite"):
        search_with(masked_sqrt, SearchConfig(10, 3, 2))


def search_with(fn, config: SearchConfig, method: str = "gradcem"):
    torch.manual_seed(0)
    return optimize_sequences(fn, torch.zeros(4, 3), torch.ones(4, 3), config, method=method)


@pytest.mark.parametrize("method", ["cem", "gradcem", "grad"])
def test_all_minus_inf_returns_are_reported_not_a_zero_plan(method):
    def hopeless(actions: torch.Tensor) -> torch.Tensor:
        return actions.sum((-2, -1)) * 0 - torch.inf

    with pytest.raises(FloatingPointError, match="return of -inf"):
        search_with(hopeless, SearchConfig(10, 3, 2), method)


def test_an_objective_of_parameters_only_is_not_differentiable_in_the_actions():
    from gradcem_torchrl.planners import NonDifferentiableObjectiveError

    weight = torch.nn.Parameter(torch.ones(()))

    def parameters_only(actions: torch.Tensor) -> torch.Tensor:
        return weight * torch.ones(actions.shape[:-2])

    with pytest.raises(NonDifferentiableObjectiveError, match="do not depend on the actions"):
        search_with(parameters_only, SearchConfig(10, 3, 2))


def test_every_planner_flag_has_its_fields_docstring_as_help():
    from gradcem_torchrl.planners.settings import WITHOUT_FLAGS, field_docs

    parser = argparse.ArgumentParser()
    add_planner_arguments(parser)
    docs = field_docs(PlannerConfig)
    flags = [
        a for a in parser._actions if a.dest in {f.name for f in dataclasses.fields(PlannerConfig)}
    ]
    flagged = len(dataclasses.fields(PlannerConfig)) - len(WITHOUT_FLAGS)
    assert len(flags) == flagged  # (the name is --planner's)
    for action in flags:
        assert action.help == docs[action.dest] and action.help.endswith("."), action.dest
    assert docs["lr"] == "Gradient-ascent learning rate."
    assert "%" not in parser.format_help().replace("%%", "")  # argparse formatted every help


def test_planner_flags_still_parse_without_the_sources(monkeypatch):
    # An install without .py files (only .pyc) has no docstrings to read: no help, no crash.
    import inspect

    from gradcem_torchrl.planners.settings import field_docs

    def no_source(obj):
        raise OSError("could not get source code")

    monkeypatch.setattr(inspect, "getsource", no_source)
    assert field_docs(PlannerConfig) == {}
    assert parse(["--lr", "0.5"]).lr == 0.5
