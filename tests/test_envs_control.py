"""Tests of the DMC / Gymnasium control envs: keys, specs, action repeat, rendering, limits."""
# MUJOCO_GL must be set before dm_control is imported.

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import collections
import dataclasses
import subprocess
import sys
import zlib
from typing import ClassVar

import gymnasium
import numpy as np
import pytest
import torch
from dm_control import suite
from dm_env import StepType, TimeStep, specs
from torchrl.envs.utils import check_env_specs

from gradcem_torchrl.envs import (
    DMC_TASKS,
    GYMNASIUM_TASKS,
    KNOWN_TASKS,
    EnvConfig,
    check_task,
    make_env,
)
from gradcem_torchrl.envs.dmc import ActionRepeatRenderOnce
from gradcem_torchrl.envs.gymnasium_envs import ActionRepeatPixels, frame_to_chw

PLANET_DMC = {  # task -> (PlaNet action repeat, state dimension)
    "cartpole-swingup": (8, 5),
    "cartpole-balance": (8, 5),
    "reacher-easy": (4, 6),
    "finger-spin": (2, 9),
    "cheetah-run": (4, 17),
    "ball_in_cup-catch": (4, 8),
    "walker-walk": (2, 24),
}
STATE_DIMS = {"pendulum": 3, "halfcheetah": 17, **{k: v[1] for k, v in PLANET_DMC.items()}}
ACTION_DIMS = {"cartpole-swingup": 1, "walker-walk": 6, "pendulum": 1, "halfcheetah": 6}
PIXEL_TASKS = ["cartpole-swingup", "walker-walk", "pendulum", "halfcheetah"]


def random_actions(n: int, dim: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, dim, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def rollout_actions(env, actions: torch.Tensor):
    """Rollout with the given actions (no early stop: a reset follows a done)."""
    it = iter(actions)
    return env.rollout(
        len(actions), policy=lambda td: td.set("action", next(it)), break_when_any_done=False
    )


class CountCalls:
    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.fn(*args, **kwargs)


@pytest.fixture(scope="module")
def pixel_envs():
    envs = {task: make_env(EnvConfig(task)) for task in PIXEL_TASKS}
    yield envs
    for env in envs.values():
        env.close()


# ----------------------------------------------------------------------------- config


def test_unknown_task_lists_known_tasks():
    with pytest.raises(ValueError, match="unknown task 'cartpole-spin'") as info:
        EnvConfig("cartpole-spin")
    for task in ("cartpole-swingup", "walker-walk", "pendulum", "halfcheetah"):
        assert task in str(info.value)


def test_every_dmc_task_and_gymnasium_id_is_a_task():
    assert check_task("acrobot-swingup") == "acrobot-swingup"  # outside PlaNet's domains
    assert check_task("MountainCarContinuous-v0") == "MountainCarContinuous-v0"
    with pytest.raises(ValueError, match="'Foo-v0': not a registered Gymnasium id"):
        check_task("Foo-v0")
    # Outside PlaNet's table: Dreamer's repeat of 2 for DMC, none for a Gymnasium id, whose
    # limit is Gymnasium's; an alias's id keeps the alias's repeat.
    acrobot = EnvConfig("acrobot-swingup").resolved()
    assert (acrobot.backend, acrobot.action_repeat, acrobot.max_episode_steps) == ("dmc", 2, 500)
    car = EnvConfig("MountainCarContinuous-v0").resolved()
    assert (car.backend, car.action_repeat, car.max_episode_steps) == ("gymnasium", 1, 999)
    assert EnvConfig("Pendulum-v1").resolved().action_repeat == 2
    name = "GradCEMTestNoLimit-v0"
    if name not in gymnasium.registry:
        entry = "gymnasium.envs.classic_control:Continuous_MountainCarEnv"
        gymnasium.register(name, entry_point=entry)
    with pytest.raises(ValueError, match=f"Gymnasium's {name} has no step limit"):
        EnvConfig(name).resolved()
    assert EnvConfig(name, max_episode_steps=7).resolved().max_episode_steps == 7


def test_other_tasks_build_and_step_and_discrete_actions_are_refused():
    for task, (observation, action) in {
        "acrobot-swingup": (6, 1),
        "MountainCarContinuous-v0": (2, 1),
    }.items():
        env = make_env(EnvConfig(task, from_pixels=False, max_episode_steps=4))
        check_env_specs(env)
        td = env.rollout(10)
        assert td["observation"].shape == (4, observation) and td["action"].shape == (4, action)
        env.close()
    with pytest.raises(ValueError, match="CartPole-v1 has Discrete actions; the planners"):
        make_env(EnvConfig("CartPole-v1", from_pixels=False))


class _StandIn(gymnasium.Env):
    """A Gymnasium env of the given observation and action spaces (never ends)."""

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, *, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


class _Recording(_StandIn):
    """:class:`_StandIn` that keeps the last action it was given; every one made is listed
    in :attr:`made`."""

    made: ClassVar[list[_Recording]] = []

    def __init__(self, observation_space, action_space):
        super().__init__(observation_space, action_space)
        self.made.append(self)

    def step(self, action):
        self.last_action = action
        return super().step(action)


def test_a_gymnasium_env_of_float64_actions_takes_float32_actions_in_minus_one_one():
    from gradcem_torchrl.envs.gymnasium_envs import make_gymnasium_env

    name = "GradCEMFloat64Actions-v0"
    if name not in gymnasium.registry:
        observation = gymnasium.spaces.Box(-1.0, 1.0, (3,), np.float32)
        action = gymnasium.spaces.Box(-2.0, 2.0, (2,), np.float64)
        gymnasium.register(name, entry_point=lambda: _Recording(observation, action))
    env = make_gymnasium_env(name, action_repeat=1, max_episode_steps=5, from_pixels=False)
    assert env.action_spec.dtype == torch.float32
    assert env.action_spec.space.low.tolist() == [-1.0, -1.0]
    env.reset()
    env.step(env.reset().set("action", torch.tensor([0.5, -1.0])))
    given = _Recording.made[-1].last_action
    assert given.dtype == np.float64 and given.tolist() == [1.0, -2.0]  # rescaled onto [-2, 2]
    env.close()


@pytest.mark.parametrize(
    ("observation", "action", "message"),
    [
        (
            gymnasium.spaces.Box(0, 255, (8, 8, 3), np.uint8),
            gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32),
            r"observes images \(8, 8, 3\); the world model reads a float state vector",
        ),
        (
            gymnasium.spaces.Box(-1.0, 1.0, (3,), np.float32),
            gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float32),
            "has unbounded actions",
        ),
        (
            gymnasium.spaces.Box(0, 10, (4,), np.int64),
            gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32),
            r"observes a Box of int64 \(4,\), not floats; the world model reads a float state",
        ),
    ],
    ids=["image-observations", "unbounded-actions", "integer-vector-observations"],
)
def test_gymnasium_envs_the_world_model_cannot_use_are_refused(observation, action, message):
    from gradcem_torchrl.envs.gymnasium_envs import make_gymnasium_env

    name = f"GradCEMStandIn{zlib.crc32(message.encode())}-v0"  # the same in every process
    if name not in gymnasium.registry:
        gymnasium.register(name, entry_point=lambda: _StandIn(observation, action))
    with pytest.raises(ValueError, match=message):
        make_gymnasium_env(name, action_repeat=1, max_episode_steps=5, from_pixels=False)


def test_a_dmc_task_without_actuator_limits_is_refused():
    with pytest.raises(ValueError, match="lqr-lqr_2_1 has actuators without control limits"):
        make_env(EnvConfig("lqr-lqr_2_1", from_pixels=False))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("image_size", 0),
        ("image_size", 64.0),
        ("image_size", True),
        ("action_repeat", 0),
        ("action_repeat", 2.5),
        ("max_episode_steps", 0),
        ("seed", -1),
        ("from_pixels", 1),
    ],
)
def test_bad_fields_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        EnvConfig("cartpole-swingup", **{field: value})


@pytest.mark.parametrize(
    ("pairs", "message"),
    [
        ((("render_mode", "human"),), "'render_mode' is set from the config's from_pixels"),
        ((("max_episode_steps", 5),), "'max_episode_steps' is set from the config's"),
        ((("a", 1), ("a", 2)), "'a' is given more than once"),
        ((("a", [1]),), r"a=\[1\] is not a JSON scalar"),
        ((("not a name", 1),), "'not a name' is not an argument name"),
        ([("a", 1)], "must be a tuple of"),
    ],
)
def test_bad_gymnasium_kwargs_are_named(pairs, message):
    with pytest.raises(ValueError, match=message):
        EnvConfig("Hopper-v5", gymnasium_kwargs=pairs)


def test_gymnasium_kwargs_reach_gymnasium_make():
    # Hopper ends an episode when it falls; training needs fixed-length episodes.
    fixed = (("terminate_when_unhealthy", False),)
    config = EnvConfig("Hopper-v5", from_pixels=False, max_episode_steps=200)
    env = make_env(dataclasses.replace(config, gymnasium_kwargs=fixed))
    torch.manual_seed(0)
    rollout = env.rollout(200, break_when_any_done=False)
    assert not rollout["next", "terminated"].any() and bool(rollout["next", "truncated"][-1])
    falls = make_env(config).rollout(200, break_when_any_done=False)
    assert falls["next", "terminated"].any()  # random actions topple it within 200 steps
    with pytest.raises(ValueError, match=r"Hopper-v5 does not take the gymnasium kwargs \{'x'"):
        make_env(dataclasses.replace(config, gymnasium_kwargs=(("x", 1),)))
    with pytest.raises(ValueError, match="a DMC task takes none"):
        EnvConfig("cartpole-swingup", gymnasium_kwargs=fixed)


def test_defaults_follow_planet_and_gymnasium_limits():
    for task, (repeat, _) in PLANET_DMC.items():
        cfg = EnvConfig(task).resolved()
        assert (cfg.action_repeat, cfg.max_episode_steps) == (repeat, 1000 // repeat)
    assert set(PLANET_DMC) <= set(DMC_TASKS) and set(KNOWN_TASKS) >= set(GYMNASIUM_TASKS)
    for task, (env_id, repeat, limit) in GYMNASIUM_TASKS.items():
        assert gymnasium.spec(env_id).max_episode_steps == limit
        cfg = EnvConfig(task).resolved()
        assert (cfg.action_repeat, cfg.max_episode_steps) == (repeat, limit // repeat)
    cfg = EnvConfig("cheetah-run", action_repeat=3, max_episode_steps=7).resolved()
    assert (cfg.action_repeat, cfg.max_episode_steps) == (3, 7)


# ----------------------------------------------------------------------------- pixels


@pytest.mark.parametrize("task", PIXEL_TASKS)
def test_pixel_env_keys_specs_and_bounds(pixel_envs, task):
    env = pixel_envs[task]
    check_env_specs(env)
    assert env.batch_size == torch.Size([])
    n, a = STATE_DIMS[task], ACTION_DIMS[task]
    obs_spec, act_spec = env.observation_spec, env.action_spec
    assert obs_spec["pixels"].shape == (3, 64, 64) and obs_spec["pixels"].dtype == torch.uint8
    assert obs_spec["observation"].shape == (n,)
    assert obs_spec["observation"].dtype == torch.float32
    assert act_spec.shape == (a,) and act_spec.dtype == torch.float32
    assert torch.equal(act_spec.space.low, -torch.ones(a))
    assert torch.equal(act_spec.space.high, torch.ones(a))
    assert env.reward_spec.shape == (1,) and env.reward_spec.dtype == torch.float32
    td = env.reset()
    assert td["is_init"].all() and td["pixels"].shape == (3, 64, 64)
    assert td["pixels"].float().std() > 1.0  # a real picture, not a blank buffer
    td = env.rand_step(td)
    assert not td["next", "is_init"].any()
    assert td["next", "reward"].dtype == torch.float32


@pytest.mark.parametrize("task", PIXEL_TASKS)
def test_one_render_per_env_step(pixel_envs, task, monkeypatch):
    env = pixel_envs[task]
    repeat = EnvConfig(task).resolved().action_repeat
    assert repeat > 1
    inner = env.base_env._env
    if task in GYMNASIUM_TASKS:
        target = inner.env.unwrapped.mujoco_renderer if task == "halfcheetah" else inner.env
    else:
        target = inner.physics
    counter = CountCalls(target.render)
    monkeypatch.setattr(target, "render", counter)
    td = env.reset()
    assert counter.calls == 1
    for step in range(3):
        td = env.step(env.rand_action(td))["next"]
        assert counter.calls == 2 + step


def test_pixel_reward_is_sum_over_substeps_and_frames_match_raw():
    env = make_env(EnvConfig("cartpole-swingup", seed=1))
    raw = suite.load("cartpole", "swingup", task_kwargs={"random": 1})
    raw.reset()
    actions = random_actions(3, 1)
    td = rollout_actions(env, actions)
    for t, action in enumerate(actions):
        total = sum(raw.step(action.numpy()).reward for _ in range(8))
        assert td["next", "reward"][t].item() == pytest.approx(total, abs=1e-5)
    frame = raw.physics.render(height=64, width=64, camera_id=0)
    expected = torch.from_numpy(np.ascontiguousarray(frame.transpose(2, 0, 1)))
    assert torch.equal(td["next", "pixels"][-1], expected)
    env.close()
    raw.close()


def test_dmc_and_gymnasium_mujoco_renderers_do_not_interfere():
    """Each renderer switches to its own EGL context; without that dm_control draws
    HalfCheetah's textures (or garbage once HalfCheetah's context is released)."""
    dmc = make_env(EnvConfig("cartpole-swingup"))
    first = dmc.reset()["pixels"].permute(1, 2, 0).numpy()
    cheetah = make_env(EnvConfig("halfcheetah"))
    cheetah_first = cheetah.reset()["pixels"]
    assert np.array_equal(dmc.base_env._env.render(), first)
    again = cheetah.base_env._env.render_frame()
    assert torch.equal(torch.from_numpy(again), cheetah_first)
    cheetah.close()  # releases its EGL context on this thread
    assert np.array_equal(dmc.base_env._env.render(), first)
    dmc.close()


# ----------------------------------------------------------------------------- states


@pytest.mark.parametrize("task", list(PLANET_DMC))
def test_planet_dmc_tasks_from_states(task):
    env = make_env(EnvConfig(task, from_pixels=False, max_episode_steps=2))
    assert "pixels" not in env.observation_spec
    td = env.rollout(5)
    assert td["observation"].shape == (2, STATE_DIMS[task])
    assert td["observation"].dtype == torch.float32
    assert td["next", "truncated"][-1].item()
    env.close()


@pytest.mark.parametrize("task", list(PLANET_DMC))
def test_planet_dmc_tasks_render_64x64(task):
    env = make_env(EnvConfig(task, max_episode_steps=1), device="cpu")
    assert env.device == torch.device("cpu")
    td = env.rollout(3)
    assert td["next", "pixels"].shape == (1, 3, 64, 64)
    assert td["next", "pixels"].float().std() > 1.0
    env.close()


@pytest.mark.parametrize("task", ["cartpole-swingup", "walker-walk"])
def test_dmc_reward_summed_over_substeps_like_raw_env(task):
    domain, name = task.split("-")
    repeat = PLANET_DMC[task][0]
    env = make_env(EnvConfig(task, from_pixels=False, seed=3))
    check_env_specs(env)
    env = make_env(EnvConfig(task, from_pixels=False, seed=3))  # fresh: first reset below
    raw = suite.load(domain, name, task_kwargs={"random": 3})
    ts = raw.reset()
    actions = random_actions(4, ACTION_DIMS[task])
    td = rollout_actions(env, actions)
    state = np.concatenate([np.ravel(v) for v in ts.observation.values()])
    np.testing.assert_allclose(td["observation"][0].numpy(), state, rtol=1e-6, atol=1e-6)
    for t, action in enumerate(actions):
        total = 0.0
        for _ in range(repeat):
            ts = raw.step(action.numpy())
            total += ts.reward
        assert td["next", "reward"][t].item() == pytest.approx(total, abs=1e-5)
        state = np.concatenate([np.ravel(v) for v in ts.observation.values()])
        np.testing.assert_allclose(td["next", "observation"][t].numpy(), state, atol=1e-5)


@pytest.mark.parametrize(("task", "scale"), [("pendulum", 2.0), ("halfcheetah", 1.0)])
def test_gymnasium_reward_summed_and_actions_rescaled_like_raw_env(task, scale):
    env_id, repeat, _ = GYMNASIUM_TASKS[task]
    env = make_env(EnvConfig(task, from_pixels=False, seed=5))
    check_env_specs(env)
    env = make_env(EnvConfig(task, from_pixels=False, seed=5))
    raw = gymnasium.make(env_id)
    obs, _ = raw.reset(seed=5)
    actions = random_actions(4, ACTION_DIMS[task])
    td = rollout_actions(env, actions)
    np.testing.assert_allclose(td["observation"][0].numpy(), obs, atol=1e-6)
    for t, action in enumerate(actions):
        total = 0.0
        for _ in range(repeat):
            obs, reward, *_ = raw.step(scale * action.numpy())
            total += reward
        assert td["next", "reward"][t].item() == pytest.approx(total, rel=1e-5, abs=1e-5)
        np.testing.assert_allclose(td["next", "observation"][t].numpy(), obs, atol=1e-5)


@pytest.mark.parametrize("task", ["cartpole-swingup", "pendulum"])
def test_truncation_at_max_episode_steps_and_is_init(task):
    env = make_env(EnvConfig(task, from_pixels=False, max_episode_steps=4))
    td = env.rollout(10, break_when_any_done=False)
    truncated = td["next", "truncated"].squeeze(-1)
    assert truncated.tolist() == [t % 4 == 3 for t in range(10)]
    assert torch.equal(td["next", "done"].squeeze(-1), truncated)
    assert not td["next", "terminated"].any()
    assert td["is_init"].squeeze(-1).tolist() == [t % 4 == 0 for t in range(10)]
    assert td["next", "step_count"].squeeze(-1).tolist() == [t % 4 + 1 for t in range(10)]
    if task == "pendulum":  # Gymnasium's own TimeLimit agrees, in sub-steps
        assert env.base_env._env.spec.max_episode_steps == 4 * 2


@pytest.mark.parametrize("task", ["reacher-easy", "pendulum"])
def test_seeding_is_reproducible(task):
    def run(seed: int, reseed: int | None = None):
        env = make_env(EnvConfig(task, from_pixels=False, seed=seed))
        if reseed is not None:
            env.set_seed(reseed)
        return rollout_actions(env, random_actions(3, 2 if task == "reacher-easy" else 1))

    a, b, c = run(7), run(7), run(8)
    assert torch.equal(a["observation"], b["observation"])
    assert torch.equal(a["next", "reward"], b["next", "reward"])
    assert not torch.equal(a["observation"][0], c["observation"][0])
    d, e = run(0, reseed=11), run(1, reseed=11)
    assert torch.equal(d["observation"], e["observation"])


def test_pixels_reproducible_with_seed():
    envs = [make_env(EnvConfig("reacher-easy", seed=2)) for _ in range(2)]
    assert torch.equal(*(env.reset()["pixels"] for env in envs))
    for env in envs:
        env.close()


# ----------------------------------------------------------------------------- wrappers


class FakeControlEnv:
    """dm_env-style env with action bounds ±2, reward = action, LAST after ``length`` steps."""

    def __init__(self, length: int) -> None:
        self.length, self.steps = length, 0

    def action_spec(self):
        return specs.BoundedArray((1,), np.float64, -2.0, 2.0)

    def observation_spec(self):
        return collections.OrderedDict(t=specs.Array((), np.float64))

    def reset(self):
        self.steps = 0
        return TimeStep(StepType.FIRST, None, None, collections.OrderedDict(t=0.0))

    def step(self, action):
        self.steps += 1
        kind = StepType.LAST if self.steps >= self.length else StepType.MID
        obs = collections.OrderedDict(t=float(self.steps))
        return TimeStep(kind, float(action[0]), 1.0, obs)


def test_dmc_repeat_rescales_actions_and_stops_at_episode_end():
    env = ActionRepeatRenderOnce(FakeControlEnv(length=5), repeat=3, from_pixels=False)
    assert env.action_spec().minimum == -1.0 and env.action_spec().maximum == 1.0
    env.reset()
    ts = env.step(np.array([0.5], dtype=np.float32))  # 3 sub-steps of reward 1.0
    assert ts.reward == pytest.approx(3.0) and ts.observation["observation"].tolist() == [3.0]
    ts = env.step(np.array([2.0], dtype=np.float32))  # clipped to 1 -> 2; LAST after 2
    assert ts.last() and ts.reward == pytest.approx(4.0)
    assert ts.observation["observation"].tolist() == [5.0]
    assert ts.reward.dtype == np.float32


@pytest.mark.parametrize("name", ["frame_skip", "from_pixels"])
def test_dmc_repeat_env_refuses_what_its_repeating_env_does(name):
    # TorchRL would repeat each already repeated step frame_skip times more.
    from gradcem_torchrl.envs.dmc import DMControlRepeatEnv

    inner = ActionRepeatRenderOnce(FakeControlEnv(length=5), repeat=2, from_pixels=False)
    with pytest.raises(TypeError, match=f"{name} is handled by ActionRepeatRenderOnce"):
        DMControlRepeatEnv(inner, **{name: 4 if name == "frame_skip" else True})


def test_gymnasium_repeat_stops_at_episode_end():
    inner = gymnasium.make("Pendulum-v1", max_episode_steps=3)
    env = ActionRepeatPixels(inner, repeat=2, from_pixels=False, seed=0)
    env.reset()
    step = CountCalls(inner.step)
    inner.step = step
    *_, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
    assert step.calls == 2 and not truncated
    *_, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
    assert step.calls == 3 and truncated


class _EndsAt(_StandIn):
    """:class:`_StandIn` that pays 1 a step and terminates at its ``end``-th step."""

    def __init__(self, end):
        super().__init__(
            gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32),
            gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32),
        )
        self.end, self.steps = end, 0

    def step(self, action):
        self.steps += 1
        return self.observation_space.sample(), 1.0, self.steps >= self.end, False, {}


def test_gymnasium_repeat_stops_at_a_termination_inside_it():
    inner = _EndsAt(end=2)
    env = ActionRepeatPixels(inner, repeat=4, from_pixels=False, seed=0)
    env.reset()
    _, reward, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
    # Two steps of the four: the termination ends the repeat, with the reward up to it.
    assert inner.steps == 2 and reward == 2.0 and terminated and not truncated


def test_gymnasium_pixels_are_the_frame_after_the_last_repeated_step():
    config = EnvConfig("pendulum", seed=5).resolved()
    assert config.action_repeat > 1 and config.from_pixels
    env = make_env(config)
    actions = iter(torch.tensor([[0.5], [-0.75], [1.0]]))
    rollout = env.rollout(3, policy=lambda td: td.set("action", next(actions)))
    raw = gymnasium.make("Pendulum-v1", render_mode="rgb_array")
    raw.reset(seed=5)
    space = raw.action_space
    for step, action in enumerate(torch.tensor([[0.5], [-0.75], [1.0]])):
        action = space.low + (action.numpy() + 1) / 2 * (space.high - space.low)
        for _ in range(config.action_repeat):
            raw.step(action)
            if _ == 0:
                first = frame_to_chw(raw.render(), config.image_size)
        last = frame_to_chw(raw.render(), config.image_size)
        assert np.array_equal(rollout["next", "pixels"][step].numpy(), last), step
        assert not np.array_equal(first, last)  # the check can tell the two apart
    env.close()
    raw.close()


def test_a_gymnasium_id_with_its_module_and_a_seed_numpy_cannot_take(tmp_path, monkeypatch):
    (tmp_path / "gradcem_review_module.py").write_text(
        "import gymnasium\n"
        "for name in ('GradCEMModuleEnv-v0', 'GradCEMReview/Namespaced-v0'):\n"
        "    gymnasium.register(name, entry_point='gymnasium.envs.classic_control"
        ".pendulum:PendulumEnv', max_episode_steps=20)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    config = EnvConfig("gradcem_review_module:GradCEMModuleEnv-v0", from_pixels=False)
    assert config.backend == "gymnasium" and config.resolved().max_episode_steps == 20
    env = make_env(config)
    assert env.rollout(2)["next", "reward"].shape == (2, 1)
    env.close()
    namespaced = EnvConfig("gradcem_review_module:GradCEMReview/Namespaced-v0")
    assert namespaced.backend == "gymnasium"
    for unknown in ("no_such_module_here:Nothing-v0", ".relative_module:Nothing-v0"):
        with pytest.raises(ValueError, match="not a registered Gymnasium id"):
            EnvConfig(unknown)
    with pytest.raises(ValueError, match=r"seed must be below 2\*\*32"):
        EnvConfig("cartpole-swingup", seed=2**32)


def test_frame_to_chw():
    frame = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    assert np.array_equal(frame_to_chw(frame, 64), frame.transpose(2, 0, 1))
    flat = np.full((500, 500, 4), 200, dtype=np.uint8)  # RGBA is cut to RGB
    out = frame_to_chw(flat, 64)
    assert out.shape == (3, 64, 64) and out.dtype == np.uint8 and (out == 200).all()


EXIT_SCRIPT = """
from gradcem_torchrl.envs import EnvConfig, make_env
dmc, cheetah = make_env(EnvConfig("cartpole-swingup")), make_env(EnvConfig("halfcheetah"))
dmc.rollout(2), cheetah.rollout(2), dmc.rollout(2)
dmc.close(), cheetah.close()
"""


def test_mixed_renderers_exit_cleanly_after_close():
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}  # the package sets it
    out = subprocess.run(
        [sys.executable, "-c", EXIT_SCRIPT], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "Exception ignored" not in out.stderr and "EGLError" not in out.stderr


def test_frames_larger_than_the_default_framebuffer_render():
    from gradcem_torchrl.envs import EnvConfig, make_env

    env = make_env(EnvConfig("cartpole-swingup", image_size=500, max_episode_steps=1))
    try:
        frames = env.rollout(1)["pixels"]
    finally:
        env.close()
    assert frames.shape == (1, 3, 500, 500) and frames.float().std() > 0
