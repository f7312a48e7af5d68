"""Tests of the point-mass toy environment (paper Section 4.1) and its rendering."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from gradcem_torchrl.envs import PointMassConfig, PointMassEnv, render_point_mass, save_figure

SETTINGS = [
    ("reference", "single"),
    ("reference", "grid"),
    ("paper", "single"),
    ("paper", "grid"),
]
LEAK = 1e-16**0.3  # the released code's force factor outside an obstacle


def make_env(variant: str, obstacles: str, dims: int = 2, **kwargs) -> PointMassEnv:
    if obstacles == "single":
        return PointMassEnv.single_obstacle(dims, variant=variant, **kwargs)
    return PointMassEnv.obstacle_grid(3, variant=variant, dims=dims, **kwargs)


def start_state(batch: tuple[int, ...], dims: int, dtype=torch.float32) -> TensorDict:
    return TensorDict(
        position=torch.zeros(*batch, dims, dtype=dtype),
        velocity=torch.zeros(*batch, dims, dtype=dtype),
        step_count=torch.zeros(*batch, 1, dtype=torch.int64),
        batch_size=batch,
    )


def through_obstacle_actions(g: int, h: int, dims: int, dtype=torch.float64) -> torch.Tensor:
    """Diagonal pushes from the origin (straight through (0.5, 0.5) / (0.3, 0.3)), jittered."""
    gen = torch.Generator().manual_seed(0)
    noise = 0.3 * torch.randn(g, h, dims, generator=gen, dtype=dtype)
    return 0.6 + noise


@pytest.mark.parametrize(("variant", "obstacles"), SETTINGS)
def test_check_env_specs(variant: str, obstacles: str) -> None:
    env = make_env(variant, obstacles, dims=3)
    check_env_specs(env)
    check_env_specs(env, tensordict=env.reset(TensorDict(batch_size=[4])))
    assert set(env.full_state_spec.keys()) == {"position", "velocity", "step_count"}
    assert env.observation_spec["step_count"].dtype == torch.int64
    assert env.action_spec.shape == (3,)


@pytest.mark.parametrize("variant", ["reference", "paper"])
@pytest.mark.parametrize("batch", [(), (3,)])
def test_env_rollout_matches_rollout_returns(variant: str, batch: tuple[int, ...]) -> None:
    env = PointMassEnv.single_obstacle(2, variant=variant)
    actions = through_obstacle_actions(2, env.horizon, 2, torch.float32)
    actions = actions.expand(*batch, *actions.shape).clone()  # [*batch, G, H, D]
    returns = env.rollout_returns(start_state(batch, 2), actions)
    assert returns.shape == (*batch, 2)
    for g in range(2):
        per_step = actions[..., g, :, :].movedim(-2, 0)  # [H, *batch, D]
        td = env.rollout(env.horizon, actions=per_step, tensordict=TensorDict(batch_size=batch))
        total = td["next", "reward"].sum(td.ndim - 1).squeeze(-1)
        torch.testing.assert_close(total, returns[..., g], rtol=1e-5, atol=1e-5)
        states = env.rollout_states(start_state(batch, 2), actions)[..., g, 1:, :]
        torch.testing.assert_close(td["next", "position"], states.movedim(-2, len(batch)))


def test_rollout_from_given_state_auto_reset_false() -> None:
    env = PointMassEnv.obstacle_grid(3, variant="paper", dims=3)
    gen = torch.Generator().manual_seed(1)
    td0 = TensorDict(
        position=torch.rand(4, 3, generator=gen),
        velocity=torch.randn(4, 3, generator=gen),
        step_count=torch.full((4, 1), 30),
        batch_size=[4],
    )
    actions = torch.randn(4, 1, 25, 3, generator=gen)
    out = env.rollout(
        25, actions=actions[:, 0].movedim(1, 0), tensordict=td0.clone(), auto_reset=False
    )
    assert out.shape == (4, 20)  # stops when done at step_count == H == 50
    total = out["next", "reward"].sum(1).squeeze(-1)
    torch.testing.assert_close(total, env.rollout_returns(td0, actions)[:, 0])
    final = env.rollout_states(td0, actions)[:, 0, 20]
    torch.testing.assert_close(out["next", "position"][:, -1], final)


def test_reset_set_state_honours_state() -> None:
    env = PointMassEnv.single_obstacle(2)
    td = start_state((2,), 2)
    td["position"] += 0.25
    td["step_count"] += 7
    out = env.reset(td.clone(), set_state=True)
    torch.testing.assert_close(out["position"], td["position"])
    assert (out["step_count"] == 7).all()
    fresh = env.reset(td.clone(), set_state=False)
    assert (fresh["position"] == 0).all() and (fresh["step_count"] == 0).all()


@pytest.mark.parametrize(("variant", "obstacles"), SETTINGS)
def test_gradients_match_finite_differences(variant: str, obstacles: str) -> None:
    dims = 3 if variant == "reference" else 2
    env = make_env(variant, obstacles, dims=dims, horizon=20)
    actions = through_obstacle_actions(2, env.horizon, dims).requires_grad_(True)
    td = start_state((), dims, torch.float64)

    # Every sequence really enters an obstacle (penetration > 5 % of the radius).
    paths = env.rollout_states(td, actions.detach())[..., :-1, :2]
    dist = (paths[..., None, :] - env.centres.double()).norm(dim=-1).min(-1).values
    assert (dist.min(-1).values < 0.95 * env.radius).all()

    grad = torch.autograd.grad(env.rollout_returns(td, actions).sum(), actions)[0]
    eps, fd = 1e-6, torch.zeros_like(actions)
    flat, fd_flat = actions.detach().clone().view(-1), fd.view(-1)
    for i in range(flat.numel()):
        plus, minus = flat.clone(), flat.clone()
        plus[i] += eps
        minus[i] -= eps
        diff = env.rollout_returns(td, plus.view_as(actions)) - env.rollout_returns(
            td, minus.view_as(actions)
        )
        fd_flat[i] = diff.sum() / (2 * eps)
    torch.testing.assert_close(grad, fd, rtol=1e-4, atol=1e-6)

    # ... and the obstacle term matters for the gradient.
    free = make_env(variant, obstacles, dims=dims, horizon=20)
    free.obstacle_force = torch.zeros_like
    grad_free = torch.autograd.grad(free.rollout_returns(td, actions).sum(), actions)[0]
    assert (grad - grad_free).abs().max() > 1e-2 * grad.abs().max()


@pytest.mark.parametrize(("variant", "obstacles"), SETTINGS)
def test_obstacle_force_zero_outside_outward_inside(variant: str, obstacles: str) -> None:
    env = make_env(variant, obstacles, dims=2)
    points = torch.rand(4000, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    points = points * 3.0 - 1.0
    offsets = points[:, None, :] - env.centres.double()  # [P, M, 2]
    dist = offsets.norm(dim=-1)
    inside = (dist < env.radius).any(-1)
    force = env.obstacle_force(points)
    assert inside.sum() > 50 and (~inside).sum() > 50
    if variant == "paper":
        assert (force[~inside] == 0).all()
    else:  # the released code's ``+1e-16`` leaves a tiny force outside: k·1e-16^0.3·Σc
        leak = env.stiffness * LEAK * offsets[~inside].sum(1)
        torch.testing.assert_close(force[~inside], leak)
    # Inside a single obstacle the force points away from its centre.
    single_inside = inside & ((dist < env.radius).sum(-1) == 1)
    nearest = offsets[single_inside, dist[single_inside].argmin(-1)]
    f_in = force[single_inside]
    cosine = (f_in * nearest).sum(-1) / (f_in.norm(dim=-1) * nearest.norm(dim=-1))
    assert single_inside.sum() > 50
    assert cosine.min() > (1 - 1e-9 if variant == "paper" else 0.99)
    if variant == "reference":  # the leak is tiny next to the contact force
        assert force[~inside].norm(dim=-1).max() < 0.01 * f_in.norm(dim=-1).median()


def test_force_formulas_single_obstacle() -> None:
    p = torch.tensor([[0.4, 0.3], [0.7, 0.6], [0.5, 0.9]], dtype=torch.float64)
    c = p - 0.5
    d = c.norm(dim=-1, keepdim=True)
    pen = (0.5 - d).clamp(0, 0.5)
    ref = PointMassEnv.single_obstacle(2).obstacle_force(p)
    torch.testing.assert_close(ref, 40 * c * (pen / (d + 1e-6) + 1e-16) ** 0.3)
    soft = PointMassEnv.single_obstacle(2, variant="paper").obstacle_force(p)
    torch.testing.assert_close(soft, 40 * pen * c / (d + 1e-6))
    hard = PointMassEnv.single_obstacle(2, variant="paper", hard_contact=True).obstacle_force(p)
    torch.testing.assert_close(hard, 10 * soft)


def test_hard_contact_grid_is_ten_times_soft() -> None:
    soft = PointMassEnv.obstacle_grid(4, variant="paper", hard_contact=False)
    hard = PointMassEnv.obstacle_grid(4, variant="paper")  # paper default: hard
    assert (soft.stiffness, hard.stiffness) == (40.0, 400.0)
    p = torch.rand(500, 2, generator=torch.Generator().manual_seed(3)) * 2 - 0.7
    f_soft, f_hard = soft.obstacle_force(p), hard.obstacle_force(p)
    assert f_soft.abs().max() > 0
    torch.testing.assert_close(f_hard, 10 * f_soft)


@pytest.mark.parametrize("variant", ["reference", "paper"])
def test_single_obstacle_acts_only_on_dims_0_1(variant: str) -> None:
    env = PointMassEnv.single_obstacle(5, variant=variant)
    p = torch.tensor([0.4, 0.45, 0.0, 0.0, 0.0])
    force = env.obstacle_force(p)
    assert force[:2].abs().min() > 1.0 and (force[2:] == 0).all()
    shifted = p.clone()
    shifted[2:] = torch.tensor([3.0, -2.0, 7.0])  # a cylinder: other dims do not matter
    torch.testing.assert_close(env.obstacle_force(shifted), force)


def test_grid_layout_and_seeding() -> None:
    n = 4
    rng_before, np_before = torch.get_rng_state(), np.random.get_state()[1].copy()
    env = PointMassEnv.obstacle_grid(n, seed=3)
    assert torch.equal(torch.get_rng_state(), rng_before)
    assert np.array_equal(np.random.get_state()[1], np_before)
    assert env.centres.shape == (n * n, 2) and env.radius == pytest.approx(0.8 / n)
    assert env.stiffness == 300.0
    axis = torch.linspace(-0.7, 1.3, n)
    grid = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    jitter = env.centres - grid
    assert jitter.abs().max() <= 0.1 / n + 1e-6 and jitter.abs().max() > 0.05 / n
    assert torch.equal(PointMassEnv.obstacle_grid(n, seed=3).centres, env.centres)
    assert not torch.equal(PointMassEnv.obstacle_grid(n, seed=4).centres, env.centres)
    paper = PointMassEnv.obstacle_grid(n, seed=3, variant="paper")
    assert torch.equal(paper.centres, env.centres)


def test_sparse_reward_and_done() -> None:
    env = PointMassEnv.obstacle_grid(3, dims=3)
    h = env.horizon
    actions = torch.randn(h + 5, 3, generator=torch.Generator().manual_seed(4))
    td = env.rollout(h + 5, actions=actions)
    assert td.shape == (h,)  # stops at done
    reward = td["next", "reward"].squeeze(-1)
    expected = -(td["next", "position"][h - 2] - 1).pow(2).sum()
    assert (reward[: h - 2] == 0).all() and reward[h - 1] == 0
    torch.testing.assert_close(reward[h - 2], expected)
    assert expected < 0
    done = td["next", "done"].squeeze(-1)
    assert not done[: h - 1].any() and done[h - 1]
    assert torch.equal(td["next", "truncated"], td["next", "done"])
    assert not td["next", "terminated"].any()
    assert td["next", "step_count"][-1].item() == h


@pytest.mark.parametrize(
    "env_fn",
    [
        lambda: PointMassEnv.single_obstacle(4, variant="paper"),
        lambda: PointMassEnv.obstacle_grid(5, variant="paper"),
    ],
)
def test_zero_actions_keep_mass_at_origin(env_fn) -> None:
    env = env_fn()
    td = env.rollout(env.horizon, actions=torch.zeros(env.horizon, env.dims))
    assert (td["next", "position"] == 0).all() and (td["next", "velocity"] == 0).all()


def test_zero_actions_reference_drift_is_the_tiny_leak() -> None:
    env = PointMassEnv.single_obstacle(2)
    states = env.rollout_states(env.reset(), torch.zeros(1, env.horizon, 2))
    drift = states[0, -1]
    assert (drift < 0).all() and drift.abs().max() < 2e-3  # pushed away from (0.5, 0.5)


def test_rollout_returns_pure_and_connected() -> None:
    env = PointMassEnv.single_obstacle(2)
    td = start_state((2,), 2)
    snapshot = td.clone()
    actions = torch.randn(2, 6, 5, 2, requires_grad=True)  # H=5: the sparse reward never fires
    returns = env.rollout_returns(td, actions)
    assert returns.shape == (2, 6) and (returns == 0).all() and returns.requires_grad
    returns.sum().backward()
    assert torch.equal(actions.grad, torch.zeros_like(actions))
    assert (td == snapshot).all()
    late = start_state((2,), 2)
    late["step_count"] += env.horizon  # after the episode end every reward is 0
    long_actions = torch.randn(2, 6, 60, 2)
    assert (env.rollout_returns(late, long_actions) == 0).all()


def test_float64_step_and_device() -> None:
    env = PointMassEnv.single_obstacle(2, device="cpu")
    assert env.device == torch.device("cpu") and env.centres.device == torch.device("cpu")
    td = start_state((3,), 2, torch.float64)
    td["action"] = torch.randn(3, 2, dtype=torch.float64)
    out = env.step(td)["next"]
    assert out["position"].dtype == torch.float64 and out.device == torch.device("cpu")
    pos, *_ = env.step_dynamics(td["position"], td["velocity"], td["step_count"], td["action"])
    torch.testing.assert_close(out["position"], pos)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"dims": 1}, "dims"),
        ({"obstacles": "grid", "grid_size": 0}, "grid_size"),
        ({"variant": "simulated"}, "variant"),
        ({"horizon": 1}, "horizon"),
        ({"obstacles": "ring"}, "obstacles"),
        ({"mass": 0.0}, "mass"),
        ({"hard_contact": True}, "hard_contact"),
        ({"dims": 2.5}, "dims"),
    ],
)
def test_bad_config_raises(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PointMassConfig(**kwargs)
    with pytest.raises(ValueError, match=match):
        PointMassEnv(**kwargs)


def test_bad_action_shapes_raise() -> None:
    env = PointMassEnv.single_obstacle(3)
    with pytest.raises(ValueError, match="dims=3"):
        env.rollout_returns(env.reset(), torch.zeros(4, 10, 2))
    with pytest.raises(ValueError, match=r"\[\*batch, G, H, D\]"):
        env.rollout_returns(start_state((2,), 3), torch.zeros(4, 10, 3))
    with pytest.raises(ValueError, match="N, T, D"):
        render_point_mass(env, torch.zeros(3, 4, 5, 6))


@pytest.mark.parametrize(("batch", "shape"), [((), (4, 3)), ((3,), (3, 1, 3)), ((3,), (3, 2))])
def test_a_step_refuses_an_action_of_another_shape_than_batch_and_dims(batch, shape) -> None:
    # Extra leading dims used to broadcast into the state, and TorchRL failed further on.
    env = PointMassEnv.single_obstacle(3)
    state = env.reset(TensorDict(batch_size=batch))
    state["action"] = torch.zeros(shape)
    with pytest.raises(ValueError, match=rf"shape \[{', '.join(map(str, (*batch, 3)))}\]"):
        env.step(state)
    state["action"] = torch.zeros(*batch, 3)
    assert env.step(state)["next", "position"].shape == (*batch, 3)


@pytest.mark.parametrize("dims", [2, 5])
def test_render_writes_png(tmp_path, dims: int) -> None:
    env = (
        PointMassEnv.single_obstacle(dims)
        if dims == 2
        else PointMassEnv.obstacle_grid(4, dims=dims)
    )
    actions = torch.randn(4, env.horizon, dims, generator=torch.Generator().manual_seed(5))
    paths = env.rollout_states(env.reset(), actions)
    fig, ax = render_point_mass(env, paths, title="random")
    assert len(ax.patches) == env.centres.shape[0]
    assert len(ax.lines) == 1 + 4  # goal marker + 4 trajectories
    out = save_figure(fig, tmp_path / "sub" / "env.png")
    data = out.read_bytes()
    assert data.startswith(b"\x89PNG") and len(data) > 5000

    groups = {"cem": paths[:2], "grad": paths[2:].numpy()}
    fig, ax = render_point_mass(env, groups)
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["cem", "grad"]
    assert save_figure(fig, tmp_path / "groups.png").stat().st_size > 5000


def test_a_bad_state_is_an_error_naming_the_key():

    env = PointMassEnv.single_obstacle(dims=3)
    state = env.reset(TensorDict(batch_size=[2]))
    actions = torch.zeros(2, 4, 5, 3)
    with pytest.raises(KeyError, match="lacks 'velocity'"):
        env.rollout_returns(state.exclude("velocity"), actions)
    wrong = TensorDict(
        {
            "position": torch.zeros(2, 2),
            "velocity": state["velocity"],
            "step_count": state["step_count"],
        },
        [2],
    )
    with pytest.raises(ValueError, match=r"'position' must have shape \[2, 3\]"):
        env.rollout_returns(wrong, actions)
    with pytest.raises(ValueError, match=r"'position' must have shape \[2, 3\]"):
        env.step(wrong.set("action", torch.zeros(2, 3)))


def test_semi_implicit_euler_in_closed_form():
    # Dims >= 2 feel no obstacle: with a constant action the velocity after n steps is
    # n·dt·tanh(a) and the position dt²·tanh(a)·n(n+1)/2 (explicit Euler: n(n-1)/2).
    env = PointMassEnv.single_obstacle(dims=3, horizon=50)
    state = env.reset(TensorDict(batch_size=[1]))
    action = torch.tensor([[0.0, 0.0, 0.7]])
    steps = 20
    rollout = env.rollout(steps, actions=[action] * steps, auto_reset=False, tensordict=state)
    dt, force = 2.5 / 50, torch.tanh(torch.tensor(0.7))
    n = torch.arange(1, steps + 1, dtype=torch.float32)
    torch.testing.assert_close(rollout["next", "velocity"][0, :, 2], n * dt * force)
    torch.testing.assert_close(
        rollout["next", "position"][0, :, 2], dt**2 * force * n * (n + 1) / 2
    )
