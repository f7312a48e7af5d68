"""The optimiser on analytic objectives: no environment involved."""

from __future__ import annotations

import itertools

import pytest
import torch

from gradcem_torchrl.planners import ActionAscent, SearchConfig, optimize_sequences


def quadratic(target: torch.Tensor):
    """Returns of ``[*b, G, H, A]`` sequences: ``−‖a − target‖²`` summed over steps."""
    return lambda actions: -((actions - target) ** 2).sum((-2, -1))


class Counting:
    def __init__(self, objective) -> None:
        self.objective = objective
        self.calls = 0

    def __call__(self, actions):
        self.calls += 1
        return self.objective(actions)


def run(config: SearchConfig, objective, shape=(5, 4), seed: int = 0, **kwargs):
    torch.manual_seed(seed)
    return optimize_sequences(objective, torch.zeros(shape), torch.ones(shape), config, **kwargs)


def test_lr_zero_grad_cem_is_cem_with_elites_kept():
    objective = quadratic(torch.tensor([0.3, -0.2, 0.5, 0.1]))
    grad_cem = run(SearchConfig(20, 4, 8, grad_steps=1, lr=0.0, optimizer="sgd"), objective)
    cem = run(SearchConfig(20, 4, 8, keep_elites=True), objective, method="cem")
    for key in ("action_sequence", "return", "mean", "std", "iteration_best_return"):
        torch.testing.assert_close(grad_cem[key], cem[key], rtol=0, atol=0)


def test_grad_cem_beats_cem_in_high_dimension_at_equal_budget():
    # A smooth 20-D objective: CEM's population of 20 cannot resolve it in 10 iterations.
    target = torch.linspace(-0.8, 0.8, 20)
    objective = quadratic(target)
    budget = dict(num_candidates=20, top_k=4, optim_steps=10)
    gaps = []
    for seed in range(5):
        grad_cem = run(SearchConfig(**budget, grad_steps=1), objective, shape=(10, 20), seed=seed)
        cem = run(SearchConfig(**budget), objective, (10, 20), seed, method="cem")
        gaps.append(float(grad_cem["return"] - cem["return"]))
    assert min(gaps) > 0
    assert sum(gaps) / len(gaps) > 10.0


def test_returned_sequence_was_evaluated_and_is_the_best_seen():
    objective = quadratic(torch.tensor([0.5, -0.5, 0.2, 0.0]))
    for rank in ("rescore", "stale"):
        plan = run(SearchConfig(16, 3, 6, rank=rank), objective)
        torch.testing.assert_close(objective(plan["action_sequence"][None])[0], plan["return"])
        assert plan["return"] >= plan["iteration_best_return"].max()


def test_rank_modes_cost_and_batching():
    objective = Counting(quadratic(torch.zeros(4)))
    run(SearchConfig(10, 2, 5, rank="rescore"), objective, shape=(3, 2, 5, 4))
    assert objective.calls == 10  # one gradient evaluation + one rescore per iteration
    objective.calls = 0
    plan = run(SearchConfig(10, 2, 5, rank="stale"), objective, shape=(3, 2, 5, 4))
    assert objective.calls == 5
    assert plan["action_sequence"].shape == (3, 2, 5, 4)
    assert plan["iteration_best_return"].shape == (3, 2, 5)


def test_grad_without_resampling_evaluates_once_more_at_the_end_only():
    objective = Counting(quadratic(torch.zeros(4)))
    run(SearchConfig(10, None, 6), objective, method="grad")
    assert objective.calls == 7


def test_top_k_one_gives_no_nan():
    plan = run(SearchConfig(10, 1, 5), quadratic(torch.ones(4)), method="cem")
    assert torch.isfinite(plan["mean"]).all() and torch.isfinite(plan["std"]).all()
    assert (plan["std"] == 0).all()
    floored = run(SearchConfig(10, 1, 5, min_std=0.05), quadratic(torch.ones(4)), method="cem")
    assert (floored["std"] == 0.05).all()


def test_bounds_are_respected_by_every_candidate():
    seen = []

    def objective(actions):
        seen.append(actions.detach().clone())
        return quadratic(torch.full((4,), 3.0))(actions)

    low, high = -torch.ones(4), 0.5 * torch.ones(4)
    plan = run(SearchConfig(12, 3, 4, lr=1.0, optimizer="sgd"), objective, low=low, high=high)
    population = torch.cat(seen)
    assert (population >= low).all() and (population <= high).all()
    assert torch.allclose(plan["action_sequence"], high.expand(5, 4), atol=1e-3)


def test_nan_returns_are_reported():
    def objective(actions):
        returns = quadratic(torch.zeros(4))(actions)
        return torch.where(actions[..., 0, 0] > 0, torch.nan, returns)

    with pytest.raises(FloatingPointError, match="NaN for"):
        run(SearchConfig(10, 2, 3), objective, method="cem")


def test_objective_with_wrong_shape_is_reported():
    with pytest.raises(ValueError, match=r"\[\*batch, G\]"):
        run(SearchConfig(10, 2, 3), lambda actions: actions.sum(-1), method="cem")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(top_k=0), "top_k must be at least 1"),
        (dict(optim_steps=0), "optim_steps must be a positive integer"),
        (dict(num_candidates=0), "num_candidates must be a positive integer"),
        (dict(grad_steps=-1), "grad_steps"),
        (dict(rank="best"), "Unknown rank mode"),
        (dict(optimizer="lbfgs"), "Unknown gradient optimiser"),
        (dict(act_on="mean"), "Unknown act_on"),
        (dict(lr=-0.1), "learning rate"),
        (dict(max_grad_norm=0.0), "max_grad_norm"),
        (dict(init_std=0.0), "init_std"),
        (dict(min_std=-1.0), "min_std"),
        (dict(grad_top=11), "grad_top"),
        (dict(grad_top=0), "grad_top"),
    ],
)
def test_bad_search_configs(kwargs, message):
    base = dict(num_candidates=10, top_k=2, optim_steps=3)
    with pytest.raises(ValueError, match=message):
        SearchConfig(**{**base, **kwargs})


@pytest.mark.parametrize(
    "method, kwargs, message",
    [
        ("gradcem", dict(top_k=10), "must be smaller than num_candidates"),
        ("cem", dict(top_k=12), "must be smaller than num_candidates"),
        ("cem", dict(top_k=None), "cem needs top_k"),
        ("gradcem", dict(grad_steps=0), "needs grad_steps >= 1"),
        ("grad", dict(grad_steps=0), "needs grad_steps >= 1"),
        ("newton", dict(), "Unknown search method"),
    ],
)
def test_a_method_refuses_a_search_it_cannot_run(method, kwargs, message):
    config = SearchConfig(**{**dict(num_candidates=10, top_k=2, optim_steps=3), **kwargs})
    with pytest.raises(ValueError, match=message):
        config.check(method)
    with pytest.raises(ValueError, match=message):
        run(config, quadratic(torch.zeros(4)), method=method)


def test_each_method_ignores_the_fields_it_does_not_read():
    # Grad has no elites (K may be anything), CEM takes no gradient steps.
    SearchConfig(10, 50, 3).check("grad")
    SearchConfig(10, 2, 3, grad_steps=0).check("cem")


@pytest.mark.parametrize("kind", ["sgd", "rmsprop", "adam"])
def test_ascent_matches_torch_optimisers(kind):
    torch.manual_seed(0)
    start = torch.randn(2, 6, 5, 3, dtype=torch.float64)
    grads = [torch.randn_like(start) for _ in range(4)]
    ours, ascent = start.clone(), ActionAscent(kind, 0.05, start)
    theirs = start.clone().requires_grad_(True)
    optimiser = {"sgd": torch.optim.SGD, "rmsprop": torch.optim.RMSprop, "adam": torch.optim.Adam}
    reference = optimiser[kind]([theirs], lr=0.05, maximize=True)
    for grad in grads:
        ours = ascent.step(ours, grad)
        theirs.grad = grad.clone()
        reference.step()
    torch.testing.assert_close(ours, theirs.detach(), rtol=1e-10, atol=1e-12)


def test_ascent_reset_forgets_only_the_replaced_candidates():
    start = torch.zeros(1, 4, 2, 1)
    ascent = ActionAscent("adam", 0.1, start)
    first = ascent.step(start, torch.ones_like(start))
    ascent.reset(torch.tensor([[1, 3]]))
    second = ascent.step(first, 2 * torch.ones_like(start)) - first
    # Replaced candidates restart Adam's bias correction: their step is the first step again.
    torch.testing.assert_close(second[:, [1, 3]], first[:, [1, 3]])
    assert not torch.allclose(second[:, [0, 2]], first[:, [0, 2]])


def test_gradient_clipping_bounds_each_time_step():
    from gradcem_torchrl.planners.ascent import clip_per_step

    grad = torch.tensor([[3.0, 4.0], [0.3, 0.4]])
    clipped = clip_per_step(grad, 1.0)
    torch.testing.assert_close(clipped.norm(dim=-1), torch.tensor([1.0, 0.5]), atol=1e-5, rtol=0)


def test_the_search_errors_say_exactly_what_went_wrong():
    from gradcem_torchrl.planners import NonDifferentiableObjectiveError

    config = SearchConfig(10, 2, 3)

    def raised(objective, method="gradcem") -> str:
        with pytest.raises((FloatingPointError, NonDifferentiableObjectiveError)) as error:
            run(config, objective, method=method)
        return str(error.value)

    assert raised(lambda a: a.detach().sum((-2, -1))) == (
        "The planning objective's returns do not depend differentiably on the actions: a "
        "gradient planner (GradCEMPlanner, GradPlanner) needs an environment whose step is "
        "differentiable (use CEMPlanner for non-differentiable environments), and returns "
        "that depend on the actions within the planning horizon (with planning_horizon=1 and "
        "a reward of the state before the action they do not)."
    )
    weight = torch.nn.Parameter(torch.ones(()))
    assert raised(lambda a: weight * torch.ones(a.shape[:-2])) == (
        "The planning objective's returns do not depend on the actions (their graph reaches "
        "other tensors only): a gradient planner needs returns that are a differentiable "
        "function of the actions."
    )
    # CEM, 3 iterations of 10: the first 2 of every call are NaN.
    nan_first_two = lambda a: torch.where(  # noqa: E731
        torch.arange(10) < 2, torch.nan, -(a**2).sum((-2, -1))
    )
    assert raised(nan_first_two, "cem") == (
        "The objective returned NaN for 6 of 30 evaluated action sequences; check the model "
        "(or the environment) for diverging states."
    )

    def masked_sqrt(actions):  # finite returns, NaN gradients where an action is negative
        return torch.where(actions > 0, actions.sqrt(), torch.zeros_like(actions)).sum((-2, -1))

    message = raised(masked_sqrt)
    assert message.startswith("The action-gradient of the objective was NaN or infinite in ")
    # Grad+CEM, 3 iterations x 1 step, over 10 candidates x 5 steps x 4 dims: 600 entries.
    assert message.endswith(
        " of 600 entries although the returns were not NaN (e.g. sqrt or log in a masked "
        "torch.where branch); the gradient steps would have moved the plans to NaN."
    )


def test_the_ascent_errors_say_exactly_what_is_wrong():
    with pytest.raises(ValueError) as error:
        ActionAscent("lbfgs", 0.1, torch.zeros(2, 3, 1))
    assert str(error.value) == "Unknown gradient optimiser 'lbfgs': use 'sgd', 'rmsprop' or 'adam'."
    with pytest.raises(ValueError) as error:
        ActionAscent("sgd", -0.5, torch.zeros(2, 3, 1))
    assert str(error.value) == "The learning rate must be non-negative, got -0.5."


def test_a_tie_keeps_the_first_sequence_that_reached_the_best_return():
    seen = []

    def flat(actions):  # every sequence scores 0
        seen.append(actions.detach().clone())
        return (actions * 0).sum((-2, -1))

    plan = run(SearchConfig(8, 2, 3), flat, method="cem")
    torch.testing.assert_close(plan["action_sequence"], seen[0][0])


class Recorder:
    """An objective that keeps every population it scores."""

    def __init__(self, objective) -> None:
        self.objective, self.seen = objective, []

    def __call__(self, actions):
        self.seen.append(actions.detach().clone())
        return self.objective(actions)


def _rows(population):  # [G, H, A] -> a set of candidate rows
    return {tuple(row.flatten().tolist()) for row in population}


def test_classic_cem_redraws_the_whole_population_and_keeping_elites_keeps_them():
    objective = quadratic(torch.tensor([0.3, -0.2, 0.5, 0.1]))
    for keep in (False, True):
        recorder = Recorder(objective)
        run(SearchConfig(12, 3, 2, keep_elites=keep), recorder, method="cem")
        first, second = recorder.seen
        elites = first[objective(first).argsort(descending=True)[:3]]
        kept = _rows(elites) & _rows(second)
        assert len(kept) == (3 if keep else 0), keep


def test_grad_steps_the_same_sequences_on_and_evaluates_the_last_ones():
    target = torch.tensor([0.3, -0.2, 0.5, 0.1])
    recorder = Recorder(quadratic(target))
    config = SearchConfig(6, None, 3, optimizer="sgd", lr=0.1, max_grad_norm=None)
    plan = run(config, recorder, method="grad")
    seen = recorder.seen  # 3 gradient passes, then the rescoring of the last step
    assert len(seen) == 4
    for before, after in itertools.pairwise(seen):
        torch.testing.assert_close(after, before + 0.1 * (-2 * (before - target)))
    last = seen[-1]
    best = quadratic(target)(last).argmax()
    torch.testing.assert_close(plan["action_sequence"], last[best])
    # No distribution update: the mean is the acted sequence, the std the initial one.
    torch.testing.assert_close(plan["mean"], plan["action_sequence"])
    torch.testing.assert_close(plan["std"], torch.ones(5, 4))


def test_cem_ignores_the_gradient_fields_of_its_config():
    objective = quadratic(torch.zeros(4))
    reference = run(SearchConfig(10, 2, 3), objective, method="cem")
    for fields in (dict(rank="stale"), dict(grad_top=3), dict(grad_steps=0, lr=5.0)):
        plan = run(SearchConfig(10, 2, 3, **fields), objective, method="cem")
        torch.testing.assert_close(plan["action_sequence"], reference["action_sequence"])


def test_grad_ignores_grad_top_and_steps_every_start():
    objective = quadratic(torch.zeros(4))
    recorder = Recorder(objective)
    plan = run(SearchConfig(8, None, 2, grad_steps=2, grad_top=2), recorder, method="grad")
    assert {p.shape[0] for p in recorder.seen} == {8}  # all G starts, never the top 2
    reference = run(SearchConfig(8, None, 2, grad_steps=2), objective, method="grad")
    torch.testing.assert_close(plan["action_sequence"], reference["action_sequence"])


@pytest.mark.parametrize("method", ["gradcem", "grad", "cem"])
def test_a_search_under_inference_mode_is_the_search_under_no_grad(method):
    objective = quadratic(torch.tensor([0.5, -0.5, 0.2, 0.0]))
    config = SearchConfig(10, None if method == "grad" else 2, 3)
    bounds = dict(low=-torch.ones(4), high=torch.ones(4))
    reference = run(config, objective, method=method, **bounds)
    with torch.inference_mode():
        plan = run(config, objective, method=method, **bounds)  # inference-mode bounds too
    torch.testing.assert_close(plan["action_sequence"], reference["action_sequence"])
    torch.testing.assert_close(plan["return"], reference["return"])


def test_the_plan_of_a_batched_search_is_batched_and_reports_each_iteration():
    recorder = Recorder(quadratic(torch.zeros(4)))
    plan = run(SearchConfig(10, 2, 3), recorder, shape=(3, 5, 4), method="cem")
    assert plan.batch_size == (3,)
    means = torch.stack([quadratic(torch.zeros(4))(p).mean(-1) for p in recorder.seen], -1)
    torch.testing.assert_close(plan["iteration_mean_return"], means)  # [3, T]
    assert plan["iteration_best_return"].shape == (3, 3)


def test_all_minus_inf_is_an_exact_message():
    with pytest.raises(FloatingPointError) as error:
        run(SearchConfig(10, 2, 3), lambda a: a.sum((-2, -1)) * 0 - torch.inf, method="cem")
    assert str(error.value) == (
        "Every evaluated action sequence had a return of -inf (or the objective's states "
        "diverged): there is no plan to act on."
    )


def test_grad_top_may_be_one_or_the_whole_population():
    for grad_top in (1, 10):
        plan = run(SearchConfig(10, 2, 2, grad_top=grad_top), quadratic(torch.zeros(4)))
        assert plan["action_sequence"].shape == (5, 4)


def test_bounds_per_batch_entry_hold_each_row_and_other_shapes_are_refused():
    objective = quadratic(torch.full((2,), 0.9))
    mean, std = torch.zeros(3, 3, 2), torch.ones(3, 3, 2)  # [B=3, H=3, A=2]
    high = torch.tensor([1.0, 0.1, 1.0]).reshape(3, 1, 1, 1).expand(3, 1, 1, 2)
    torch.manual_seed(0)
    plan = optimize_sequences(objective, mean, std, SearchConfig(16, 4, 3), low=-high, high=high)
    assert plan["action_sequence"][1].abs().max() <= 0.1  # row 1's own bound, at every step
    assert plan["action_sequence"][0].max() > 0.5
    # [B, A] with B = H would hold the time steps, not the rows: refused, with the shapes.
    for bad in (high[:, 0, 0], high[:, 0]):
        with pytest.raises(ValueError, match=r"high has shape \[3, .*\[3, 1, 1, 2\]"):
            optimize_sequences(objective, mean, std, SearchConfig(16, 4, 3), high=bad)
    # Shared bounds, and per-entry ones with leading batch dims left to broadcasting, pass.
    for good in (torch.tensor(1.0), torch.ones(2), torch.ones(1, 1, 2), torch.ones(3, 1, 1, 1)):
        optimize_sequences(
            objective,
            torch.zeros(4, 3, 3, 2),
            torch.ones(4, 3, 3, 2),
            SearchConfig(8, 2, 1),
            high=good,
        )


def test_a_mean_and_std_of_other_shapes_are_refused_by_name():
    objective, config = quadratic(torch.zeros(2)), SearchConfig(8, 2, 1)
    mean = torch.zeros(5, 2)  # [H, A]
    with pytest.raises(ValueError, match=r"std has shape \[3, 5, 2\] and mean \[5, 2\]"):
        optimize_sequences(objective, mean, torch.ones(3, 5, 2), config)
    with pytest.raises(ValueError, match=r"std has shape \[5\] and mean \[5, 2\]"):
        optimize_sequences(objective, mean, torch.ones(5), config)
    with pytest.raises(ValueError, match=r"mean has shape \[5\]: it is \[\*batch, H, A\]"):
        optimize_sequences(objective, torch.zeros(5), torch.ones(5), config)


def test_one_bound_alone_is_enforced():
    recorder = Recorder(quadratic(torch.full((4,), -3.0)))
    low = torch.full((4,), -0.5)
    run(SearchConfig(10, 2, 3, optimizer="sgd", lr=1.0), recorder, low=low)
    assert bool((torch.cat(recorder.seen) >= low).all())


def test_an_objective_of_the_wrong_shape_is_an_exact_message():
    with pytest.raises(ValueError) as error:
        run(SearchConfig(10, 2, 3), lambda actions: actions.sum(-1), shape=(2, 5, 4), method="cem")
    assert str(error.value) == (
        "The objective returned shape (2, 10, 5) for actions of shape (2, 10, 5, 4); expected "
        "(2, 10) ([*batch, G])."
    )
