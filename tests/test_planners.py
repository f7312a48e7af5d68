"""The planners as TorchRL modules: contract, warm start, paths and errors."""

from __future__ import annotations

import warnings

import pytest
import torch
from conftest import GOAL, DirectDriftEnv, DriftEnv
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, TransformedEnv
from torchrl.modules.planners import MPCPlannerBase

from gradcem_torchrl import CEMPlanner, GradCEMPlanner, GradPlanner
from gradcem_torchrl.planners import (
    NonDifferentiableObjectiveError,
    WarmStartWithoutResetWarning,
    env_objective,
)

PLANNERS = {
    "gradcem": lambda env, **kw: GradCEMPlanner(env, 5, 4, 12, 3, **kw),
    "cem": lambda env, **kw: CEMPlanner(env, 5, 4, 12, 3, **kw),
    "grad": lambda env, **kw: GradPlanner(env, 5, 4, 12, **kw),
}


@pytest.mark.parametrize("name", PLANNERS)
@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
@pytest.mark.parametrize("env_cls", [DriftEnv, DirectDriftEnv])
def test_contract(name, batch, env_cls):
    env = env_cls()
    planner = PLANNERS[name](env)
    assert isinstance(planner, MPCPlannerBase)
    td = TensorDict({"position": torch.randn(*batch, 3), "other": torch.ones(*batch, 2)}, batch)
    before = td.clone()
    with torch.no_grad():
        out = planner(td)
    assert out["action"].shape == (*batch, 3)
    # TorchRL's forward projects the action onto the spec: the plan shows the clamping.
    plan = planner.last_plan["action_sequence"]
    assert plan.shape == (*batch, 5, 3) and bool((plan.abs() <= 1).all())
    torch.testing.assert_close(out["action"], plan[..., 0, :])
    assert set(out.keys()) == {"position", "other", "action"}
    for key in ("position", "other"):
        assert torch.equal(out[key], before[key])


def test_reset_forgets_the_last_plan_and_the_warm_start(direct_env):
    planner = GradCEMPlanner(direct_env, 5, 2, 10, 2)
    td = direct_env.reset()
    planner(td.clone())
    assert planner.last_plan is not None and planner._previous_mean is not None
    planner.reset()
    assert planner.last_plan is None and planner._previous_mean is None


def test_planner_improves_over_its_first_iteration(direct_env):
    torch.manual_seed(0)
    planner = GradCEMPlanner(direct_env, 5, 6, 20, 4)
    planner(direct_env.reset())
    best = planner.last_plan["iteration_best_return"]
    assert best[-1] > best[0]
    assert planner.last_plan["return"] >= best.max()


def test_direct_and_rollout_paths_agree_in_returns_and_gradients():
    td = TensorDict({"position": torch.randn(2, 3)}, [2])
    actions = torch.randn(2, 6, 5, 3, requires_grad=True)
    slow = env_objective(DriftEnv(), td)(actions)
    (grad_slow,) = torch.autograd.grad(slow.sum(), actions)
    fast = env_objective(DirectDriftEnv(), td)(actions)
    (grad_fast,) = torch.autograd.grad(fast.sum(), actions)
    torch.testing.assert_close(slow, fast)
    torch.testing.assert_close(grad_slow, grad_fast)


class ModelEnv(DirectDriftEnv):
    """A drift env whose step goes through a learnable layer (a stand-in world model)."""

    def __init__(self) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(3, 3)

    def transition(self, position, action):
        return super().transition(position, self.layer(action))


def test_model_parameters_never_get_grad_and_stay_unchanged():
    env = ModelEnv()
    weights = {k: v.clone() for k, v in env.state_dict().items()}
    planner = GradCEMPlanner(env, 5, 3, 10, 2)
    planner(env.reset())
    assert all(p.grad is None for p in env.parameters())
    assert all(torch.equal(v, env.state_dict()[k]) for k, v in weights.items())


def test_grad_cem_lr_zero_acts_like_cem_keeping_elites(direct_env):
    td = direct_env.reset()
    torch.manual_seed(3)
    a = GradCEMPlanner(direct_env, 5, 4, 12, 3, lr=0.0, optimizer="sgd")(td.clone())["action"]
    torch.manual_seed(3)
    b = CEMPlanner(direct_env, 5, 4, 12, 3, keep_elites=True)(td.clone())["action"]
    assert torch.equal(a, b)


def test_warm_start_shifts_the_previous_mean(direct_env):
    planner = GradCEMPlanner(direct_env, 5, 3, 10, 2, warm_start=True)
    planner.reset()
    td = direct_env.reset()
    planner(td.clone())
    previous = planner.last_plan["mean"]
    mean, std = planner._initial_distribution(td)
    torch.testing.assert_close(mean[:-1], previous[1:])
    assert torch.equal(mean[-1], torch.zeros(3))
    assert torch.equal(std, torch.ones(5, 3))
    planner.reset()
    mean, _ = planner._initial_distribution(td)
    assert torch.equal(mean, torch.zeros(5, 3))


def test_warm_start_restarts_where_an_episode_starts(direct_env):
    planner = CEMPlanner(direct_env, 5, 3, 10, 2, warm_start=True)
    td = TensorDict({"position": torch.zeros(2, 3)}, [2])
    planner(td.clone())
    previous = planner.last_plan["mean"]
    td["is_init"] = torch.tensor([[True], [False]])
    mean, _ = planner._initial_distribution(td)
    assert torch.equal(mean[0], torch.zeros(5, 3))
    torch.testing.assert_close(mean[1, :-1], previous[1, 1:])


def test_without_warm_start_every_call_starts_afresh(direct_env):
    planner = GradCEMPlanner(direct_env, 5, 3, 10, 2, warm_start=False)
    planner(direct_env.reset())
    mean, _ = planner._initial_distribution(direct_env.reset())
    assert torch.equal(mean, torch.zeros(5, 3))


@pytest.mark.parametrize("name", PLANNERS)
def test_runs_inside_a_collector(name):
    env = TransformedEnv(DirectDriftEnv(), InitTracker())
    planner = PLANNERS[name](DirectDriftEnv(), warm_start=True)
    collector = Collector(env, planner, frames_per_batch=6, total_frames=12)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch["action"].shape == (6, 3)
        assert (batch["action"].abs() <= 1).all()
    # Planned actions drive the mass towards the goal: the reward improves along the batch.
    rewards = torch.cat([b["next", "reward"] for b in batches]).squeeze(-1)
    assert rewards[-1] > rewards[0]


def test_bounds_none_leaves_candidates_unclamped_but_projects_the_action(direct_env):
    planner = GradCEMPlanner(direct_env, 5, 3, 10, 2, bounds="none", init_std=5.0)
    out = planner(direct_env.reset())
    assert (planner.last_plan["action_sequence"].abs() > 1).any()
    assert direct_env.action_spec.is_in(out["action"])


def test_gradient_planners_refuse_a_non_differentiable_env():
    env = DirectDriftEnv(differentiable=False)
    for planner in (GradCEMPlanner(env, 5, 2, 8, 2), GradPlanner(env, 5, 2, 8)):
        with pytest.raises(NonDifferentiableObjectiveError, match="differentiable"):
            planner(env.reset())
    assert CEMPlanner(env, 5, 2, 8, 2)(env.reset())["action"].shape == (3,)


class LockedEnv(DriftEnv):
    batch_locked = True


@pytest.mark.parametrize(
    "build, error, message",
    [
        (lambda e: GradCEMPlanner(e, 5, 3, 10, 10), ValueError, "smaller than num_candidates"),
        (lambda e: GradCEMPlanner(e, 5, 3, 10, 0), ValueError, "at least 1"),
        (lambda e: CEMPlanner(e, 0, 3, 10, 2), ValueError, "planning_horizon"),
        (lambda e: GradPlanner(e, -1, 3, 10), ValueError, "planning_horizon"),
        (lambda e: GradCEMPlanner(e, 5, 3, 10, 2, grad_steps=0), ValueError, "grad_steps"),
        (lambda e: GradCEMPlanner(e, 5, 3, 10, 2, optimizer="lbfgs"), ValueError, "optimiser"),
        (lambda e: GradCEMPlanner(e, 5, 3, 10, 2, bounds="tanh"), ValueError, "bounds"),
        (lambda e: CEMPlanner(e, 5, 3, 10, 2, init_std=0.0), ValueError, "init_std"),
        (lambda e: GradCEMPlanner(LockedEnv(), 5, 3, 10, 2), ValueError, "batch_locked"),
        # the population's own error first, not the unused K's bound computed from it
        (lambda e: GradPlanner(e, 5, 3, -3, 1), ValueError, "num_candidates must be a positive"),
    ],
)
def test_bad_arguments(build, error, message, drift_env: EnvBase):
    with pytest.raises(error, match=message):
        build(drift_env)


def test_nan_from_the_model_is_reported(direct_env):
    class Diverging(DirectDriftEnv):
        def rollout_returns(self, tensordict, actions):
            return super().rollout_returns(tensordict, actions) * torch.nan

    with pytest.raises(FloatingPointError, match="NaN"):
        CEMPlanner(Diverging(), 5, 2, 8, 2)(direct_env.reset())


def test_only_the_planning_envs_own_keys_are_expanded_over_candidates():
    seen: list[set] = []

    class Spy(DriftEnv):
        def _step(self, tensordict):
            seen.append(set(tensordict.keys(include_nested=True, leaves_only=True)))
            return super()._step(tensordict)

    env = Spy()
    td = TensorDict(
        {"position": torch.zeros(3), "pixels": torch.zeros(3, 64, 64, dtype=torch.uint8)}, []
    )
    objective = env_objective(env, td)
    objective(torch.zeros(7, 4, 3))  # G=7 candidates, H=4
    assert len(seen) == 4
    assert all("pixels" not in keys and "position" in keys for keys in seen)


class BoxEnv(DirectDriftEnv):
    """:class:`DirectDriftEnv` in 2-D with per-dimension bounds ``[-1, 1] × [0, 2]`` and a
    goal outside them, so the best plan presses on the bounds; it records every population
    the planner scores."""

    def __init__(self, dtype: torch.dtype = torch.float32) -> None:
        super().__init__(dims=2)
        from torchrl.data import Bounded, Composite, Unbounded

        low, high = torch.tensor([-1.0, 0.0], dtype=dtype), torch.tensor([1.0, 2.0], dtype=dtype)
        self.action_spec = Bounded(low, high, (2,), dtype=dtype)
        self.observation_spec = Composite(position=Unbounded((2,), dtype=dtype))
        self.state_spec = Composite(position=Unbounded((2,), dtype=dtype))
        self.scored: list[torch.Tensor] = []

    def rollout_returns(self, tensordict, actions):
        self.scored.append(actions.detach().clone())
        position = tensordict["position"].unsqueeze(-2)
        total = 0.0
        for action in actions.unbind(-2):
            position = position + 0.2 * action
            total = total - ((position - torch.tensor([5.0, -5.0])) ** 2).sum(-1)
        return total


@pytest.mark.parametrize("name", PLANNERS)
def test_every_candidate_stays_in_per_dimension_bounds_and_the_action_is_the_plans_first(name):
    env = BoxEnv()
    planner = PLANNERS[name](env, init_std=3.0)
    torch.testing.assert_close(planner._centre, torch.tensor([0.0, 1.0]))  # mid-box
    td = env.reset()
    td["position"] = torch.zeros(2)
    out = planner(td)
    population = torch.cat(env.scored)
    low, high = torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 2.0])
    assert bool((population >= low).all() and (population <= high).all())
    assert (population[..., 0] == 1.0).any() and (population[..., 1] == 0.0).any()  # pressed
    torch.testing.assert_close(out["action"], planner.last_plan["action_sequence"][0])


@pytest.mark.parametrize("name", PLANNERS)
def test_a_float64_action_spec_gives_float64_plans(name):
    env = BoxEnv(torch.float64)
    planner = PLANNERS[name](env)
    td = env.reset()
    td["position"] = torch.zeros(2, dtype=torch.float64)
    out = planner(td)
    assert out["action"].dtype == torch.float64
    for key in ("action_sequence", "mean", "std"):
        assert planner.last_plan[key].dtype == torch.float64, key


def test_a_warm_start_without_episode_starts_warns_once(direct_env):
    # TorchRL's planners keep no state between calls: a loop written for them marks no
    # episode start, and a warm start would carry the last episode's plan into the next.
    planner = GradCEMPlanner(direct_env, 5, 2, 10, 2)
    td = direct_env.reset()
    assert "is_init" not in td
    first = planner(td.clone())["action"]
    with pytest.warns(WarmStartWithoutResetWarning, match=r"no 'is_init' entry .*InitTracker"):
        second = planner(td.clone())["action"]  # shifted previous plan as the start
    assert first.shape == second.shape == (3,)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        planner(td.clone())  # once only
        managed = GradCEMPlanner(direct_env, 5, 2, 10, 2)
        managed.reset()  # the caller marks episode starts
        managed(td.clone()), managed(td.clone())
        flagged = GradCEMPlanner(direct_env, 5, 2, 10, 2)
        td["is_init"] = torch.zeros(1, dtype=torch.bool)
        flagged(td.clone()), flagged(td.clone())
        cold = GradCEMPlanner(direct_env, 5, 2, 10, 2, warm_start=False)
        cold(td.exclude("is_init")), cold(td.exclude("is_init"))


def test_a_warm_start_restarts_at_each_episode_start_inside_a_collector():
    class Recording(GradCEMPlanner):
        def _initial_distribution(self, tensordict):
            self.previous.append(self._previous_mean)
            mean, std = super()._initial_distribution(tensordict)
            self.starts.append(mean.clone())
            return mean, std

    env = TransformedEnv(DirectDriftEnv(), Compose(InitTracker(), StepCounter(max_steps=3)))
    planner = Recording(DirectDriftEnv(), 5, 2, 10, 2)
    planner.starts, planner.previous = [], []
    collector = Collector(env, planner, frames_per_batch=7, total_frames=7)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["is_init"].squeeze(-1).tolist() == [True, False, False] * 2 + [True]
    # The collector's first call is a dry run on a fake tensordict (to read the policy's
    # output keys); the 7 steps' calls follow.
    starts, previous = planner.starts[-7:], planner.previous[-7:]
    assert [bool((start == 0).all()) for start in starts] == [True, False, False] * 2 + [True]
    for step in (1, 2, 4, 5):  # the previous plan's tail, shifted one step
        torch.testing.assert_close(starts[step][:-1], previous[step][1:])


def test_a_bound_written_as_the_largest_float_counts_as_none():
    class OneSided(DirectDriftEnv):
        def __init__(self):
            super().__init__(dims=2)
            big = torch.finfo(torch.float32).max
            self.action_spec = Bounded(torch.tensor([0.0, -1.0]), torch.tensor([big, 1.0]), (2,))

    env = OneSided()
    planner = GradCEMPlanner(env, 5, 2, 10, 2)
    torch.testing.assert_close(planner._centre, torch.zeros(2))  # not 1.7e38
    torch.manual_seed(0)
    planner(env.reset())
    plan = planner.last_plan["action_sequence"]
    assert bool(torch.isfinite(planner.last_plan["return"])) and bool((plan[..., 0] >= 0).all())


def test_from_config_reads_its_methods_fields_and_passes_the_planner_keywords(direct_env):
    from gradcem_torchrl.planners import SearchConfig

    search = SearchConfig(num_candidates=20)  # top_k 100 is Grad's business: it has none
    grad = GradPlanner.from_config(direct_env, 5, search, bounds="none")
    assert grad.top_k is None and grad._low is None and grad.num_candidates == 20
    cem = CEMPlanner.from_config(direct_env, 5, SearchConfig(20, 4, 3, keep_elites=True))
    assert (cem.top_k, cem.optim_steps, cem.search.keep_elites) == (4, 3, True)


def test_make_planner_passes_the_torch_scoring_options(direct_env, monkeypatch):
    from gradcem_torchrl.planners import PlannerConfig, base, make_planner

    seen = []
    monkeypatch.setattr(base, "compiled_rollout", lambda env, mode: seen.append(mode) or None)
    config = PlannerConfig(
        planning_horizon=5, num_candidates=10, top_k=2, compile=True, compile_mode="max-autotune"
    )
    make_planner(config, direct_env)
    assert seen == ["max-autotune"]
    make_planner(PlannerConfig(planning_horizon=5, num_candidates=10, top_k=2), direct_env)
    assert seen == ["max-autotune"]  # not compiled unless asked


def test_planner_config_checks_its_own_fields():
    from gradcem_torchrl.planners import PlannerConfig

    assert PlannerConfig(planning_horizon=1).planning_horizon == 1
    with pytest.raises(ValueError, match="planning_horizon must be a positive integer, got 0"):
        PlannerConfig(planning_horizon=0)
    with pytest.raises(ValueError, match="Unknown planner 'mppi'"):
        PlannerConfig(name="mppi")
    for bad, message in [
        (dict(planning_horizon=2.5), "planning_horizon must be a positive integer, got 2.5"),
        (dict(precision="fp16"), "Unknown precision 'fp16'"),
        (dict(mppi_temperature=0.0), "mppi_temperature must be a positive number, got 0.0"),
        (dict(mppi_temperature=float("nan")), "mppi_temperature must be a positive number"),
        (dict(lr="0.1"), "lr must be a number, got '0.1'"),
        (dict(name="torchrl_cem", top_k=1), "torchrl_cem needs top_k >= 2, got 1"),
        (dict(name="torchrl_mppi", top_k=None), r"^torchrl_mppi needs top_k \(K, the elites\)"),
        (
            dict(name="torchrl_cem", precision="bfloat16"),
            r"torchrl_cem scores through env\.rollout, which computes in float32",
        ),
    ]:
        with pytest.raises(ValueError, match=message):
            PlannerConfig(**bad)
    # K is checked against G for the planners that have elites, not for Grad.
    assert PlannerConfig(name="grad", num_candidates=20).top_k == 100
    for name in ("gradcem", "cem", "torchrl_cem"):
        with pytest.raises(ValueError, match="smaller than num_candidates"):
            PlannerConfig(name=name, num_candidates=20)


def test_torchrl_mppi_through_the_factory_is_torchrls_with_the_plain_return(direct_env):
    from torchrl.modules.planners import MPPIPlanner
    from torchrl.objectives.value import TDLambdaEstimator

    from gradcem_torchrl.planners import PlannerConfig, make_planner
    from gradcem_torchrl.planners.factory import _zero_advantage

    config = PlannerConfig(
        name="torchrl_mppi", planning_horizon=4, optim_steps=2, num_candidates=16, top_k=4
    )
    td = direct_env.reset()
    td["position"] = torch.tensor([0.3, -0.2, 0.1])
    torch.manual_seed(0)
    ours = make_planner(config, direct_env)(td.clone())["action"]
    advantage = _zero_advantage(direct_env).estimator  # shifted, see the next test
    assert isinstance(advantage, TDLambdaEstimator)
    reference = TDLambdaEstimator(gamma=1.0, lmbda=1.0, value_network=advantage.value_network)
    torch.manual_seed(0)
    theirs = MPPIPlanner(direct_env, reference, 1.0, 4, 2, 16, 4)(td.clone())["action"]
    torch.testing.assert_close(ours, theirs)


@pytest.mark.parametrize("offset", [100.0, -100.0])
def test_torchrl_mppi_through_the_factory_plans_with_large_returns(direct_env, offset):
    # exp(temperature * return) overflows above ~88 and underflows for all K below ~-104:
    # TorchRL's weights are then inf/inf or 0/0. The factory's advantage is shifted per
    # entry, which leaves the normalised weights unchanged.
    from torchrl.envs import RewardScaling, TransformedEnv
    from torchrl.modules.planners import MPPIPlanner

    from gradcem_torchrl.planners import PlannerConfig, make_planner
    from gradcem_torchrl.planners.factory import _zero_advantage

    env = TransformedEnv(direct_env, RewardScaling(loc=offset, scale=1.0))
    config = PlannerConfig(
        name="torchrl_mppi", planning_horizon=4, optim_steps=2, num_candidates=16, top_k=4
    )
    td = env.reset()
    torch.manual_seed(0)
    ours = make_planner(config, env)(td.clone())["action"]
    torch.manual_seed(0)
    unshifted = _zero_advantage(env).estimator
    theirs = MPPIPlanner(env, unshifted, 1.0, 4, 2, 16, 4)(td.clone())["action"]
    assert torch.isnan(theirs).all() and torch.isfinite(ours).all()
    # The same plan as with the offset removed (a shift of every return by 4 * offset).
    torch.manual_seed(0)
    plain = make_planner(config, direct_env)(direct_env.reset())["action"]
    torch.testing.assert_close(ours, plain)


def test_the_planners_hold_no_state_dict_and_no_plan_before_the_first_call(direct_env):
    for build in PLANNERS.values():
        planner = build(direct_env)
        assert planner.state_dict() == {}  # nothing to save with a policy's checkpoint
        assert planner.last_plan is None


def test_constructor_arguments_reach_the_planner(direct_env):
    # A key the env has not only names the output, as in TorchRL's planners: said, in
    # case it is a typo.
    with pytest.warns(UserWarning, match=r"\('agent', 'action'\) is not an action of the"):
        planner = GradCEMPlanner(direct_env, 1, 7, 10, 3, action_key=("agent", "action"))
    assert (planner.planning_horizon, planner.optim_steps, planner.num_candidates) == (1, 7, 10)
    out = planner(direct_env.reset())
    assert out["agent", "action"].shape == (3,) and "action" not in out
    assert GradPlanner(direct_env, 5, 2, 10, 1).top_k == 1  # the smallest valid K
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # ("action",) is the env's "action": no warning
        assert GradCEMPlanner(direct_env, 1, 7, 10, 3, action_key=("action",)).out_keys


def test_a_batched_env_without_a_direct_rollout_is_refused_with_what_to_do():
    class Batched(_BatchedDriftEnv):
        rollout_returns = None  # the generic env.rollout path only

    # TorchRL's own CEMPlanner fails at the first call ("Expected a tensordict with
    # shape==env.batch_size"): env.rollout cannot take [*batch, candidates] inputs.
    with pytest.raises(ValueError, match=r"batch size \(2,\).*give the env batch_size \[\]"):
        CEMPlanner(Batched(), 5, 2, 10, 2)


def test_an_entry_the_rollout_reads_but_no_spec_declares_is_named():
    class GoalEnv(DriftEnv):  # reads a per-episode goal it does not declare
        def _step(self, tensordict):
            tensordict = tensordict.clone(False)
            tensordict["position"] = tensordict["position"] - tensordict["goal"]
            return super()._step(tensordict)

    env = GoalEnv()
    start = env.reset()
    start["goal"] = torch.ones(3)
    with pytest.raises(KeyError, match=r"did not pass .*'position'.*Declare the entry"):
        CEMPlanner(env, 5, 2, 10, 2)(start)


def test_constructor_errors_say_exactly_what_is_wrong(direct_env):
    with pytest.raises(TypeError) as error:
        CEMPlanner(direct_env, 5, 2, 10, 2, lr=0.1, optimizer="adam")
    assert str(error.value) == (
        "CEMPlanner has no option 'lr', 'optimizer'; its options are init_std, min_std, "
        "keep_elites, act_on, warm_start."
    )
    with pytest.raises(ValueError) as error:
        GradPlanner(direct_env, 5, 2, 10, 10)
    assert str(error.value) == (
        "top_k (10) must be None or between 1 and num_candidates - 1 (9); GradPlanner does "
        "not use it."
    )
    grad = GradPlanner(direct_env, 5, 2, 10)
    with pytest.raises(ValueError, match=r"top_k \(12\) must be None or between 1 and"):
        grad.top_k = 12  # the setter checks as the constructor does
    assert grad.top_k is None

    class MatrixActions(DirectDriftEnv):
        def __init__(self):
            super().__init__()
            from torchrl.data import Bounded

            self.action_spec = Bounded(-1.0, 1.0, (2, 3))

    with pytest.raises(ValueError) as error:
        CEMPlanner(MatrixActions(), 5, 2, 10, 2)
    assert str(error.value) == (
        "Planners expect a flat action vector, got an action spec of shape (2, 3) for env "
        "batch size ()."
    )
    env = DirectDriftEnv(differentiable=False)
    with pytest.raises(NonDifferentiableObjectiveError) as error:
        GradCEMPlanner(env, 5, 2, 8, 2)(env.reset())
    assert str(error.value).startswith(
        "The planning objective's returns do not depend differentiably on the actions: "
    )


def test_a_tiny_action_gradient_is_left_alone_by_the_clip():
    from gradcem_torchrl.planners.ascent import clip_per_step

    grad = torch.tensor([[[5e-7, 0.0], [3.0, 4.0]]])  # [G=1, H=2, A=2]: norms 5e-7 and 5
    clipped = clip_per_step(grad, 1.0)
    torch.testing.assert_close(clipped[0, 0], grad[0, 0])
    torch.testing.assert_close(clipped[0, 1], torch.tensor([0.6, 0.8]), rtol=1e-5, atol=1e-6)


def test_scatter_candidates_in_place_or_not_with_tensors_or_scalars():
    from gradcem_torchrl.planners.ascent import scatter_candidates

    population = torch.zeros(2, 4, 3, dtype=torch.float64)  # [batch, G, H]
    index = torch.tensor([[1, 3], [0, 2]])
    values = torch.arange(12, dtype=torch.float64).reshape(2, 2, 3)
    out = scatter_candidates(population, index, values)
    assert out is not population and bool((population == 0).all())  # a copy by default
    torch.testing.assert_close(out[0, [1, 3]], values[0])
    torch.testing.assert_close(out[1, [0, 2]], values[1])
    assert bool((out[0, [0, 2]] == 0).all()) and bool((out[1, [1, 3]] == 0).all())
    filled = scatter_candidates(population, index, 7.0, inplace=True)
    assert filled is population and filled.dtype == torch.float64
    assert population[0, :, 0].tolist() == [0.0, 7.0, 0.0, 7.0]
    assert population[1, :, 2].tolist() == [7.0, 0.0, 7.0, 0.0]


@pytest.mark.filterwarnings("ignore::gradcem_torchrl.planners.WarmStartWithoutResetWarning")
@pytest.mark.parametrize("bounded", [True, False], ids=["bounded", "unbounded"])
@pytest.mark.parametrize(
    "make",
    [
        lambda env: CEMPlanner(env, 4, 2, 8, 2),
        lambda env: GradCEMPlanner(env, 4, 2, 8, 2),
        lambda env: GradCEMPlanner(env, 4, 3, 8, 2, optimizer="adam", reset_redrawn=True),
        lambda env: GradPlanner(env, 4, 2, 8, optimizer="rmsprop"),
    ],
    ids=["cem", "gradcem", "gradcem-adam-reset", "grad-rmsprop"],
)
def test_planners_plan_on_the_device_of_their_env(make, bounded):
    """Every tensor a planner makes is on its env's device (a stand-in accelerator here: an
    op mixing it with a CPU tensor fails as on CUDA)."""
    from stand_in_device import MetaAccelerator
    from torchrl.data import Bounded, Unbounded

    from gradcem_torchrl.world_model import (
        LatentImaginationEnv,
        PlaNetWorldModel,
        WorldModelConfig,
    )

    with MetaAccelerator() as device:
        model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=3, action_dim=2))
        model.to(device)
        spec = (
            Bounded(-1.0, 1.0, (2,), device=device) if bounded else Unbounded((2,), device=device)
        )
        planner = make(LatentImaginationEnv(model, spec))
        latent = TensorDict(
            {
                "state": torch.zeros(5, model.config.state_size),
                "belief": torch.zeros(5, model.config.belief_size),
            },
            batch_size=[5],
        ).to(device)
        action = planner(latent)["action"]
        assert action.device == device and action.shape == (5, 2)
        assert planner.plan_spec().device == device
        plan = planner.last_plan
        assert {value.device for value in plan.values()} == {device}
        assert planner(latent)["action"].device == device  # the warm start too


class _KeyedDriftEnv(DriftEnv):
    """:class:`DriftEnv` with its action under ``"push"`` and its reward under ``"gain"``."""

    def __init__(self) -> None:
        super().__init__()
        from torchrl.data import Bounded, Composite, Unbounded

        self.full_action_spec = Composite(push=Bounded(-1.0, 1.0, (self.dims,)))
        self.full_reward_spec = Composite(gain=Unbounded((1,)))

    def _step(self, tensordict):
        out = super()._step(tensordict.set("action", tensordict["push"]))
        return out.set("gain", out.pop("reward"))


def test_a_planner_reads_the_reward_and_writes_the_action_under_its_keys():
    """An env whose action and reward live under other keys plans as the default one."""
    start = TensorDict({"position": torch.zeros(3)}, [])
    torch.manual_seed(0)
    expected = GradCEMPlanner(DriftEnv(), 5, 3, 12, 3)(start.clone())["action"]
    torch.manual_seed(0)
    planner = GradCEMPlanner(
        _KeyedDriftEnv(), 5, 3, 12, 3, reward_key=("next", "gain"), action_key="push"
    )
    out = planner(start.clone())
    torch.testing.assert_close(out["push"], expected)


@pytest.mark.parametrize("name", PLANNERS)
def test_an_output_key_that_is_not_an_env_action_plans_the_envs_action(name):
    # As TorchRL's CEMPlanner does: the imagined rollouts step the env's own action, and
    # the plan is written under the planner's key (the generic env.rollout path here).
    start = TensorDict({"position": torch.zeros(3)}, [])
    torch.manual_seed(0)
    expected = PLANNERS[name](DriftEnv())(start.clone())["action"]
    with pytest.warns(UserWarning, match=r"'my_action' is not an action of the planning env"):
        planner = PLANNERS[name](DriftEnv(), action_key="my_action")
    torch.manual_seed(0)
    out = planner(start.clone())
    torch.testing.assert_close(out["my_action"], expected)
    assert "action" not in out


def test_an_input_without_the_planning_envs_state_is_refused_by_name(drift_env):
    observation = TensorDict({"pixels": torch.zeros(3, 8, 8)}, [])  # the real env's, say
    with pytest.raises(KeyError, match=r"input lacks position, which the planning env Drift"):
        GradCEMPlanner(drift_env, 5, 3, 12, 3)(observation)


class _NestedStateDriftEnv(DriftEnv):
    """:class:`DriftEnv` with its state under ``("robot", "position")``."""

    def __init__(self) -> None:
        super().__init__()
        from torchrl.data import Composite, Unbounded

        self.observation_spec = Composite(robot=Composite(position=Unbounded((3,))))
        self.state_spec = Composite(robot=Composite(position=Unbounded((3,))))

    def _reset(self, tensordict):
        return TensorDict({("robot", "position"): torch.zeros(3)}, [])

    def _step(self, tensordict):
        out = super()._step(tensordict.set("position", tensordict["robot", "position"]))
        out["robot", "position"] = out.pop("position")
        return out


def test_a_missing_nested_state_and_an_undeclared_entry_are_told_apart():
    env = _NestedStateDriftEnv()
    assert GradCEMPlanner(env, 5, 3, 12, 3)(env.reset())["action"].shape == (3,)
    for observation in (
        TensorDict({"pixels": torch.zeros(3, 8, 8)}, []),
        TensorDict({"robot": {"speed": torch.zeros(3)}}, []),
    ):
        with pytest.raises(KeyError, match=r"input lacks \('robot', 'position'\), which the"):
            GradCEMPlanner(env, 5, 3, 12, 3)(observation)

    class ReadsMore(DriftEnv):  # its step reads an entry no spec declares
        def _step(self, tensordict):
            tensordict["undeclared"]
            return super()._step(tensordict)

    # The state is missing too, but the entry the step failed on is another one.
    with pytest.raises(KeyError, match=r"key \"undeclared\" not found.*Declare the entry in"):
        GradCEMPlanner(ReadsMore(), 5, 3, 12, 3)(TensorDict({"pixels": torch.zeros(3)}, []))


def test_a_reward_key_the_env_has_not_is_refused(drift_env, direct_env):
    # A direct rollout scores the env's reward only: another key would be ignored.
    with pytest.raises(ValueError, match=r"reward_key \('next', 'rewrd'\) is not the reward"):
        CEMPlanner(direct_env, 5, 3, 12, 3, reward_key=("next", "rewrd"))

    # The default names no choice: a direct env whose reward is called otherwise plans.
    class DirectKeyed(_KeyedDriftEnv):
        rollout_returns = DirectDriftEnv.rollout_returns

    assert CEMPlanner(DirectKeyed(), 5, 3, 12, 3, action_key="push").reward_key == (
        "next",
        "reward",
    )
    # Through env.rollout any entry of the rollout is an objective; a missing one is named.
    typo = CEMPlanner(drift_env, 5, 3, 12, 3, reward_key=("next", "rewrd"))
    with pytest.raises(ValueError, match=r"reward_key \('next', 'rewrd'\) is not an entry"):
        typo(drift_env.reset())
    nearest = CEMPlanner(drift_env, 5, 3, 12, 3, reward_key=("next", "position"))
    assert nearest(drift_env.reset())["action"].shape == (3,)  # an observation as objective


def test_an_episode_start_flag_of_another_batch_is_refused(direct_env):
    planner = GradCEMPlanner(direct_env, 5, 3, 12, 3)
    start = direct_env.reset()
    planner(start.clone().set("is_init", torch.ones(1, dtype=torch.bool)))  # [*batch, 1]
    with pytest.raises(ValueError, match=r"'is_init' has shape \[2, 1\]: it holds one flag"):
        planner(start.clone().set("is_init", torch.ones(2, 1, dtype=torch.bool)))


def test_bad_gradients_are_counted_over_every_gradient_step():
    from gradcem_torchrl.planners.scoring import Scorer

    def masked_sqrt(actions: torch.Tensor) -> torch.Tensor:  # finite returns, NaN gradients
        safe = torch.where(actions > 10, actions.sqrt(), actions)
        return safe.sum((-1, -2))

    scorer = Scorer(masked_sqrt)
    actions = -torch.ones(2, 4, 3, 1)  # sqrt(-1) in the masked branch: 24 NaN entries a call
    for _ in range(2):
        scorer.value_and_grad(actions)
    with pytest.raises(FloatingPointError, match=r"NaN or infinite in 48 of 48 entries"):
        scorer.raise_on_nan()


def test_a_wrong_shape_from_the_objective_names_the_expected_one():
    from gradcem_torchrl.planners.scoring import Scorer

    scorer = Scorer(lambda actions: actions.sum(-1))  # [*batch, G, H]: one dim too many
    with pytest.raises(ValueError) as error:
        scorer.evaluate(torch.zeros(1, 2, 5, 4, 3))
    assert str(error.value) == (
        "The objective returned shape (1, 2, 5, 4) for actions of shape (1, 2, 5, 4, 3); "
        "expected (1, 2, 5) ([*batch, G])."
    )


def test_a_traced_rollout_of_an_env_without_a_direct_one_names_the_env():
    from gradcem_torchrl.planners.objective import compiled_rollout

    with pytest.raises(ValueError, match=r"DriftEnv only has env\.rollout\. Use compile=False\."):
        compiled_rollout(DriftEnv())


@pytest.mark.parametrize("name", PLANNERS)
def test_the_plan_spec_describes_the_last_plan(name):
    """What a policy passes on of ``last_plan``: the spec's entries, shapes and dtypes."""
    planner = PLANNERS[name](DriftEnv())
    planner(TensorDict({"position": torch.zeros(2, 3)}, [2]))
    spec = planner.plan_spec()
    assert set(spec.keys()) == {
        "action_sequence",
        "return",
        "iteration_best_return",
        "iteration_mean_return",
    }
    assert spec.expand(2).is_in(planner.last_plan.select(*spec.keys()))
    assert spec["action_sequence"].shape == (5, 3) and spec["iteration_best_return"].shape == (4,)
    # The spec follows the env's action dtype (float64 here) and device.
    env = DirectDriftEnv()
    from torchrl.data import Bounded

    env.action_spec = Bounded(-1.0, 1.0, (3,), dtype=torch.float64)
    planner = PLANNERS[name](env)
    planner(TensorDict({"position": torch.zeros(2, 3, dtype=torch.float64)}, [2]))
    spec = planner.plan_spec()
    assert {leaf.dtype for leaf in spec.values()} == {torch.float64}
    assert spec.device == torch.device("cpu")
    assert spec.expand(2).is_in(planner.last_plan.select(*spec.keys()))


class _BatchedDriftEnv(DirectDriftEnv):
    """:class:`DirectDriftEnv` with a batch size of 2: its specs are ``[2, ...]``, its action
    bounds ``[-high, high]`` per row (``high`` ``[2, 3]``; ``±1`` for both rows by default)."""

    def __init__(self, high: torch.Tensor | None = None) -> None:
        EnvBase.__init__(self, batch_size=(2,))
        from torchrl.data import Bounded, Composite, Unbounded

        high = torch.ones(2, 3) if high is None else high
        self.dims, self.differentiable = 3, True
        self.observation_spec = Composite(position=Unbounded((2, 3)), shape=(2,))
        self.state_spec = Composite(position=Unbounded((2, 3)), shape=(2,))
        self.action_spec = Bounded(-high, high, (2, 3))
        self.reward_spec = Unbounded((2, 1))


def test_a_batched_env_with_one_bound_for_all_rows_plans_with_it():
    env = _BatchedDriftEnv()
    planner = GradCEMPlanner(env, 5, 3, 12, 3)
    out = planner(TensorDict({"position": torch.zeros(2, 3)}, [2]))
    assert out["action"].shape == (2, 3) and env.action_spec.is_in(out["action"])
    assert bool((planner.last_plan["action_sequence"].abs() <= 1).all())  # not only projected
    torch.testing.assert_close(planner._low, -torch.ones(3))


@pytest.mark.parametrize("cls", [GradCEMPlanner, CEMPlanner, GradPlanner])
def test_a_batched_env_plans_each_row_within_its_own_bounds(cls):
    # Row 1 may push by 0.2 at most, row 0 by 1: the goal (0.75) pulls both to their bound.
    high = torch.tensor([[1.0, 1.0, 1.0], [0.2, 0.2, 0.2]])
    planner = cls(_BatchedDriftEnv(high), 5, 10, 100, None if cls is GradPlanner else 10)
    torch.manual_seed(0)
    planner(TensorDict({"position": torch.zeros(2, 3)}, [2]))
    sequence = planner.last_plan["action_sequence"]  # [2, H, A]
    assert bool((sequence.abs() <= high.unsqueeze(-2)).all())
    assert bool((sequence[0, 0] > 0.2).all())  # row 0 is not held to row 1's bound
    assert bool((sequence[1] > 0.1).all())  # row 1 pushes towards the goal, inside its bound
    with pytest.raises(ValueError, match=r"batch size \(2,\): its input's batch size \(3,\)"):
        planner(TensorDict({"position": torch.zeros(3, 3)}, [3]))


class _NestedDriftEnv(EnvBase):
    """:class:`DriftEnv` under nested keys: state ``("agent", "position")``, action
    ``("agent", "push")``, reward ``("agent", "gain")``."""

    batch_locked = False

    def __init__(self) -> None:
        super().__init__(batch_size=())
        from torchrl.data import Bounded, Composite, Unbounded

        self.observation_spec = Composite(agent=Composite(position=Unbounded((3,))))
        self.state_spec = Composite(agent=Composite(position=Unbounded((3,))))
        self.full_action_spec = Composite(agent=Composite(push=Bounded(-1.0, 1.0, (3,))))
        self.full_reward_spec = Composite(agent=Composite(gain=Unbounded((1,))))

    def _reset(self, tensordict):
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        return TensorDict({"agent": {"position": torch.zeros(*batch, 3)}}, batch)

    def _step(self, tensordict):
        position = tensordict["agent", "position"] + 0.2 * tensordict["agent", "push"]
        reward = -((position - GOAL) ** 2).sum(-1, keepdim=True)  # DriftEnv's dynamics
        done = torch.zeros(*tensordict.batch_size, 1, dtype=torch.bool)
        out = {"agent": {"position": position, "gain": reward}, "done": done}
        return TensorDict({**out, "terminated": done.clone()}, tensordict.batch_size)

    def _set_seed(self, seed):
        torch.manual_seed(seed)


def test_a_planner_plans_under_nested_keys_as_under_flat_ones():
    flat = GradCEMPlanner(DriftEnv(), 5, 3, 12, 3)
    torch.manual_seed(0)
    expected = flat(TensorDict({"position": torch.zeros(3)}, []))["action"]
    env = _NestedDriftEnv()
    keys = {"reward_key": ("next", "agent", "gain"), "action_key": ("agent", "push")}
    planner = GradCEMPlanner(env, 5, 3, 12, 3, **keys)
    assert planner.action_spec.shape == (3,)
    torch.manual_seed(0)
    torch.testing.assert_close(planner(env.reset())["agent", "push"], expected)


@pytest.mark.filterwarnings("ignore::gradcem_torchrl.planners.WarmStartWithoutResetWarning")
def test_moving_a_planner_after_a_call_moves_its_warm_start():
    from stand_in_device import MetaAccelerator
    from torchrl.data import Bounded

    from gradcem_torchrl.world_model import (
        LatentImaginationEnv,
        PlaNetWorldModel,
        WorldModelConfig,
    )

    model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=3, action_dim=2))
    planner = GradCEMPlanner(LatentImaginationEnv(model, Bounded(-1.0, 1.0, (2,))), 4, 2, 8, 2)
    size = model.config
    latent = TensorDict(
        {"state": torch.zeros(5, size.state_size), "belief": torch.zeros(5, size.belief_size)},
        batch_size=[5],
    )
    planner(latent.clone())  # leaves a warm start on the CPU
    with MetaAccelerator() as device:
        planner.to(device)
        assert planner._previous_mean.device == device
        assert planner(latent.to(device))["action"].device == device


@pytest.mark.parametrize("name", PLANNERS)
def test_planners_plan_under_inference_mode_as_under_no_grad(name, direct_env):
    """Inference mode cannot be undone by enable_grad: the gradient planners leave it for
    their search, and act as they do under no_grad."""
    actions = []
    for mode in (torch.no_grad, torch.inference_mode):
        torch.manual_seed(0)
        with mode():
            actions.append(PLANNERS[name](direct_env)(direct_env.reset())["action"])
    torch.testing.assert_close(actions[1], actions[0], rtol=0, atol=0)


def test_the_budget_can_be_set_after_construction_and_is_checked(direct_env):
    planner = GradCEMPlanner(direct_env, 5, 2, 10, 2)
    planner.num_candidates, planner.top_k, planner.optim_steps = 16, 4, 3
    planner.planning_horizon = 6
    planner(direct_env.reset())
    assert planner.last_plan["action_sequence"].shape == (6, 3)
    assert planner.last_plan["iteration_best_return"].shape == (3,)
    assert (planner.search.num_candidates, planner.search.top_k) == (16, 4)
    with pytest.raises(ValueError, match=r"top_k \(16\) must be smaller than num_candidates"):
        planner.top_k = 16
    for horizon in (0, 2.5, True):
        with pytest.raises(ValueError, match="planning_horizon must be a positive integer"):
            planner.planning_horizon = horizon
    assert (planner.top_k, planner.planning_horizon) == (4, 6)  # unchanged by the refusals


def test_a_discrete_action_spec_is_refused_by_name():
    from torchrl.data import Categorical

    class DiscreteDrift(DirectDriftEnv):
        def __init__(self):
            super().__init__()
            self.action_spec = Categorical(4, shape=(1,))

    with pytest.raises(ValueError, match="continuous actions; the action spec Categorical"):
        CEMPlanner(DiscreteDrift(), 5, 2, 10, 2)


def test_a_copy_of_a_compiled_planner_compiles_its_own_envs_rollout(direct_env, monkeypatch):
    """The compiled rollout closes over an env: a deep copy (TorchRL's collectors copy a
    policy for another device) or a pickled planner must score with its own env's model."""
    import copy
    import pickle

    from gradcem_torchrl.planners import base

    compiled_for = []

    def fake_compiled_rollout(env, mode):
        compiled_for.append(env)
        return lambda tensordict, actions: env.rollout_returns(tensordict, actions)

    monkeypatch.setattr(base, "compiled_rollout", fake_compiled_rollout)
    planner = GradCEMPlanner(direct_env, 5, 2, 10, 2, compile=True)
    for clone in (copy.deepcopy(planner), pickle.loads(pickle.dumps(planner))):
        clone(clone.env.reset())
        assert compiled_for[-1] is clone.env and clone.env is not direct_env
    assert len(compiled_for) == 3


@pytest.mark.filterwarnings("ignore::gradcem_torchrl.planners.WarmStartWithoutResetWarning")
def test_a_low_precision_copy_built_under_inference_mode_serves_gradient_planners():
    from torchrl.data import Bounded

    from gradcem_torchrl.world_model import (
        LatentImaginationEnv,
        PlaNetWorldModel,
        WorldModelConfig,
    )

    model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=3, action_dim=1))
    env = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (1,)), precision="bfloat16")
    start = env.reset(TensorDict(batch_size=[]))
    with torch.inference_mode():  # builds the bf16 copy
        CEMPlanner(env, 3, 1, 4, 1)(start.clone())
    planner = GradCEMPlanner(env, 3, 1, 4, 1)
    assert planner(start.clone())["action"].shape == (1,)  # refreshes and uses it outside
    with torch.inference_mode():
        assert planner(start.clone())["action"].shape == (1,)


def test_make_planner_refuses_a_precision_the_planning_env_does_not_compute_in(direct_env):
    from torchrl.data import Bounded

    from gradcem_torchrl.planners import PlannerConfig, make_planner
    from gradcem_torchrl.world_model import (
        LatentImaginationEnv,
        PlaNetWorldModel,
        WorldModelConfig,
    )

    config = PlannerConfig(planning_horizon=4, num_candidates=8, top_k=2, precision="bfloat16")
    with pytest.raises(ValueError, match=r"precision is 'bfloat16' but DirectDriftEnv computes"):
        make_planner(config, direct_env)
    model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=3, action_dim=1))
    float32 = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (1,)))
    with pytest.raises(ValueError, match="build a LatentImaginationEnv with precision='bfloat16'"):
        make_planner(config, float32)
    bf16 = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (1,)), precision="bfloat16")
    assert make_planner(config, bf16).env is bf16
