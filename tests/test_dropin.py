"""TorchRL's own planner-test bodies, with our planners substituted for its CEMPlanner."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.modules.planners import CEMPlanner as TorchRLCEMPlanner

from gradcem_torchrl.planners import CEMPlanner, GradCEMPlanner, GradPlanner

PLANNERS = [TorchRLCEMPlanner, CEMPlanner, GradCEMPlanner, GradPlanner]


class NestedDoneEnv(EnvBase):
    """A drift env whose only done flags are nested under ``"agent"``; done past 0.5."""

    batch_locked = False

    def __init__(self) -> None:
        super().__init__(batch_size=())
        self.observation_spec = Composite(position=Unbounded((2,)))
        self.action_spec = Bounded(-1.0, 1.0, (2,))
        self.reward_spec = Unbounded((1,))
        flag = Categorical(2, shape=(1,), dtype=torch.bool)
        self.done_spec = Composite(agent=Composite(done=flag, terminated=flag.clone()))

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        done = torch.zeros(*batch, 1, dtype=torch.bool)
        return TensorDict(
            {"position": torch.zeros(*batch, 2), "agent": {"done": done, "terminated": done}},
            batch_size=batch,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        position = tensordict["position"] + 0.3 * tensordict["action"]
        done = position[..., :1] > 0.5
        return TensorDict(
            {
                "position": position,
                "reward": -(position - 1.0).pow(2).sum(-1, keepdim=True),
                "agent": {"done": done, "terminated": done.clone()},
            },
            batch_size=tensordict.batch_size,
        )

    def _set_seed(self, seed: int | None) -> None:
        torch.manual_seed(seed)


@pytest.mark.parametrize("planner_class", PLANNERS)
def test_torchrl_positional_signature(planner_class):
    env = NestedDoneEnv()
    planner = planner_class(env, 5, 2, 10, 2, ("next", "reward"), "action")
    td = planner(env.reset())
    assert td["action"].shape == (2,)
    assert planner.action_key == "action"


@pytest.mark.parametrize("planner_class", PLANNERS)
def test_an_env_whose_only_done_key_is_nested_plans(planner_class):
    env = NestedDoneEnv()
    torch.manual_seed(0)
    planner = planner_class(env, 4, 3, 16, 4)
    action = planner(env.reset().expand(3).clone())["action"]
    assert action.shape == (3, 2) and bool(action.isfinite().all())


def test_nested_done_masks_the_rewards_after_it():
    from gradcem_torchrl.planners import env_objective

    env = NestedDoneEnv()
    objective = env_objective(env, env.reset())
    actions = torch.ones(1, 4, 2)  # positions 0.3, 0.6 (done), 0.9, 1.2
    per_step = [-((0.3 * k - 1.0) ** 2) * 2 for k in (1, 2, 3, 4)]
    assert float(objective(actions)[0]) == pytest.approx(sum(per_step[:2]), rel=1e-5)


@pytest.mark.parametrize(
    "top_k, message",
    [
        (0, r"top_k must be at least 1, got 0"),
        (10, r"top_k \(10\) must be None or between 1 and num_candidates - 1 \(9\)"),
        (11, r"top_k \(11\) must be None or between 1"),
    ],
)
def test_grad_planner_rejects_nonsense_top_k(top_k, message):
    with pytest.raises(ValueError, match=message):
        GradPlanner(NestedDoneEnv(), 5, 2, 10, top_k)


class TwoDoneEnv(EnvBase):
    """``p' = p + a`` on one number; the reward is ``[p', 2p']``. The flat ``done`` goes up
    past ``p' > 1``, the nested ``("agent", "done")`` below ``p' < -1``; ``terminated``
    never does. Each step reads the nested observation ``("agent", "offset")``."""

    batch_locked = False

    def __init__(self) -> None:
        super().__init__(batch_size=())
        self.observation_spec = Composite(
            position=Unbounded((1,)), agent=Composite(offset=Unbounded((1,)))
        )
        self.action_spec = Bounded(-2.0, 2.0, (1,))
        self.reward_spec = Unbounded((2,))
        flag = Categorical(2, shape=(1,), dtype=torch.bool)
        self.done_spec = Composite(
            done=flag,
            terminated=flag.clone(),
            agent=Composite(done=flag.clone(), terminated=flag.clone()),
        )

    def _flags(self, up: torch.Tensor, down: torch.Tensor) -> dict:
        never = torch.zeros_like(up)
        return {"done": up, "terminated": never, "agent": {"done": down, "terminated": never}}

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        zero = torch.zeros(*batch, 1)
        flags = self._flags(zero.bool(), zero.bool())
        return TensorDict(
            {"position": zero, "agent": {"offset": zero.clone(), **flags.pop("agent")}, **flags},
            batch_size=batch,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        offset = tensordict["agent", "offset"]
        position = tensordict["position"] + tensordict["action"] + offset
        flags = self._flags(position > 1.0, position < -1.0)
        return TensorDict(
            {
                "position": position,
                "agent": {"offset": offset, **flags.pop("agent")},
                "reward": torch.cat([position, 2 * position], -1),
                **flags,
            },
            batch_size=tensordict.batch_size,
        )

    def _set_seed(self, seed: int | None) -> None:
        torch.manual_seed(seed)


def test_the_root_done_takes_precedence_over_a_nested_one_as_in_torchrl():
    from gradcem_torchrl.planners import env_objective, planning_done_keys

    env = TwoDoneEnv()
    # As TorchRL: the ancestor group's done ends a rollout, a finished agent does not.
    assert planning_done_keys(env) == [("next", "done")]
    start = env.reset(TensorDict(batch_size=[2]))  # a batch of two starts
    start["position"] = torch.tensor([[0.0], [0.5]])
    objective = env_objective(env, start, reward_key=("next", "reward"), action_key="action")
    # Per start, 3 candidates of 3 steps: stays in (-1, 1); crosses 1 (flat done) at step
    # 2; crosses -1 (only the nested done) at step 1. Rewards after the flat done are dropped.
    steps = torch.tensor([[0.1, 0.1, 0.1], [0.6, 0.6, 0.6], [-1.6, 0.0, 0.0]])
    actions = steps.expand(2, 3, 3).unsqueeze(-1)  # [batch, G, H, A]
    returns = objective(actions)
    expected = []
    for p0 in (0.0, 0.5):
        row = []
        for candidate in steps.tolist():
            position, total = p0, 0.0
            for action in candidate:
                position += action
                total += 3 * position  # the reward's two entries: p' + 2p'
                if position > 1.0:
                    break
            row.append(total)
        expected.append(row)
    torch.testing.assert_close(returns, torch.tensor(expected))
    # The flat done comes at step 2 from 0.0 (0.6, 1.2) and at step 1 from 0.5 (1.1).
    assert returns[0, 1] != returns[1, 1]


class AgentsEnv(EnvBase):
    """Two agents on a line, ``p_i' = p_i + a_i``, each with its own reward (1 a step) and
    done flag (``p_i' > 1``), under ``"agents"``; no root done."""

    batch_locked = False

    def __init__(self) -> None:
        super().__init__(batch_size=())
        self.observation_spec = Composite(agents=Composite(position=Unbounded((2, 1))))
        self.action_spec = Bounded(-2.0, 2.0, (2,))
        self.reward_spec = Composite(agents=Composite(reward=Unbounded((2, 1))))
        flag = Categorical(2, shape=(2, 1), dtype=torch.bool)
        self.done_spec = Composite(agents=Composite(done=flag, terminated=flag.clone()))

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        done = torch.zeros(*batch, 2, 1, dtype=torch.bool)
        agents = {"position": torch.zeros(*batch, 2, 1), "done": done, "terminated": done}
        return TensorDict({"agents": agents}, batch_size=batch)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        position = tensordict["agents", "position"] + tensordict["action"].unsqueeze(-1)
        done = position > 1.0
        reward = torch.ones_like(position)
        agents = {"position": position, "reward": reward, "done": done, "terminated": done}
        return TensorDict({"agents": agents}, batch_size=tensordict.batch_size)

    def _set_seed(self, seed: int | None) -> None:
        torch.manual_seed(seed)


def test_per_agent_done_flags_mask_only_their_own_agents_rewards():
    from gradcem_torchrl.planners import env_objective

    env = AgentsEnv()
    objective = env_objective(env, env.reset(), reward_key=("next", "agents", "reward"))
    # Agent 0 crosses 1 at step 2 (0.6, 1.2: its step 3 is dropped); agent 1 never does.
    actions = torch.tensor([[[0.6, 0.1], [0.6, 0.1], [0.6, 0.1]]])  # [G=1, H=3, A=2]
    torch.testing.assert_close(objective(actions), torch.tensor([2.0 + 3.0]))


@pytest.mark.parametrize("planner_class", [CEMPlanner, GradCEMPlanner])
def test_a_wrapped_direct_rollout_env_plans_through_its_transforms(planner_class):
    from torchrl.envs import Transform, TransformedEnv

    from gradcem_torchrl.envs import PointMassEnv
    from gradcem_torchrl.planners import env_objective

    class NegateReward(Transform):
        def __init__(self) -> None:
            super().__init__(in_keys=["reward"], out_keys=["reward"])

        def _apply_transform(self, reward: torch.Tensor) -> torch.Tensor:
            return -reward

    base = PointMassEnv.single_obstacle(dims=2)
    env = TransformedEnv(base, NegateReward())
    start, actions = env.reset(), torch.rand(3, 20, 2) * 2 - 1
    direct = base.rollout_returns(base.reset(), actions)
    # The wrapper's rollout, not the base env's direct one that would skip the transform.
    torch.testing.assert_close(env_objective(env, start)(actions), -direct)
    torch.manual_seed(0)
    planner = planner_class(env, 20, 2, 16, 4)
    planner(env.reset())
    plan = planner.last_plan
    scored = env_objective(env, env.reset())(plan["action_sequence"].unsqueeze(0))
    torch.testing.assert_close(plan["return"].reshape(1), scored)


@pytest.mark.parametrize("planner_class", [CEMPlanner, GradCEMPlanner, GradPlanner])
def test_one_sided_action_bounds_give_finite_actions_within_them(planner_class):
    env = NestedDoneEnv()
    inf = float("inf")
    env.action_spec = Bounded(torch.tensor([0.0, -inf]), torch.tensor([inf, inf]), (2,))
    torch.manual_seed(0)
    planner = planner_class(env, 3, 2, 8, 2)
    action = planner(env.reset())["action"]
    assert action.isfinite().all() and action[0] >= 0, action
    plan = planner.last_plan["action_sequence"]  # the returned action is projected anyway
    assert plan.isfinite().all() and (plan[..., 0] >= 0).all(), plan
