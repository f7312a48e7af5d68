"""The planners as TorchRL modules: contract, warm start, paths and errors."""

from __future__ import annotations

import pytest
import torch
from conftest import DirectDriftEnv, DriftEnv
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, InitTracker, TransformedEnv
from torchrl.modules.planners import MPCPlannerBase

from gradcem_torchrl import CEMPlanner, GradCEMPlanner, GradPlanner
from gradcem_torchrl.planners import NonDifferentiableObjectiveError, env_objective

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
    assert env.action_spec.is_in(out["action"])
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
