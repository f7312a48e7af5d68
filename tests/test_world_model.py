"""PlaNet world model: shapes, loss, latent imagination and the acting policy."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import DriftEnv
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs import CatTensors, Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from gradcem_torchrl import CEMPlanner, GradCEMPlanner
from gradcem_torchrl.planners import env_objective
from gradcem_torchrl.world_model import (
    LatentImaginationEnv,
    PlaNetLoss,
    PlaNetPolicy,
    PlaNetWorldModel,
    WorldModelConfig,
    preprocess_pixels,
)

SMALL = dict(belief_size=16, state_size=6, hidden_size=24)


def vector_model(obs_dim: int = 3, action_dim: int = 3, **kw) -> PlaNetWorldModel:
    torch.manual_seed(0)
    return PlaNetWorldModel(
        WorldModelConfig("vector", observation_dim=obs_dim, action_dim=action_dim, **SMALL, **kw)
    )


def sequences(batch: int, time: int, obs_dim: int = 3, action_dim: int = 3) -> TensorDict:
    torch.manual_seed(1)
    obs = torch.randn(batch, time, obs_dim).cumsum(1) * 0.1
    return TensorDict(
        {
            "action": torch.rand(batch, time, action_dim) * 2 - 1,
            ("next", "observation"): obs,
            ("next", "reward"): -obs.pow(2).sum(-1, keepdim=True),
        },
        [batch, time],
    )


def test_pixel_model_shapes_and_keys():
    torch.manual_seed(0)
    model = PlaNetWorldModel(WorldModelConfig(action_dim=2))
    pixels = torch.randint(0, 256, (2, 4, 3, 64, 64), dtype=torch.uint8)
    batch = TensorDict(
        {"action": torch.zeros(2, 4, 2), ("next", "pixels"): pixels},
        [2, 4],
    )
    batch["next", "reward"] = torch.zeros(2, 4, 1)
    out = model.observe(batch)
    shapes = {
        "encoded_latents": (2, 4, 1024),
        "belief": (2, 4, 200),
        "state": (2, 4, 30),
        "prior_std": (2, 4, 30),
        "posterior_mean": (2, 4, 30),
        "reco_pixels": (2, 4, 3, 64, 64),
        "reward_prediction": (2, 4, 1),
    }
    for key, shape in shapes.items():
        assert out["next", key].shape == shape, key
    assert (out["next", "prior_std"] >= 0.1).all() and (out["next", "posterior_std"] >= 0.1).all()
    assert torch.equal(batch["next", "pixels"], pixels)  # the input batch is left untouched


def test_pixel_preprocessing_quantises_and_dequantises():
    pixels = torch.arange(256, dtype=torch.uint8)
    clean = preprocess_pixels(pixels, 5)  # the bins' centres
    assert clean.min() == -0.5 + 1 / 64 and clean.max() == 0.5 - 1 / 64
    assert len(clean.unique()) == 32
    noisy = preprocess_pixels(pixels, 5, noise=True)
    offset = noisy - (clean - 1 / 64)  # from the bin's bottom: one step of uniform noise
    assert (offset >= 0).all() and (offset < 1 / 32).all()
    # Without noise, a pixel is fed the mean of what it trains on.
    torch.manual_seed(0)
    draws = torch.stack([preprocess_pixels(pixels, 5, noise=True) for _ in range(2000)])
    torch.testing.assert_close(draws.mean(0), clean, atol=2e-3, rtol=0)


def test_loss_is_finite_and_decreases_on_a_fixed_batch():
    model = vector_model()
    loss_fn = PlaNetLoss(model)
    batch = sequences(8, 10)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3, eps=1e-4)
    history = []
    for _ in range(30):
        losses = loss_fn(batch)
        assert all(torch.isfinite(v) for v in losses.values())
        optimiser.zero_grad()
        losses["loss"].backward()
        optimiser.step()
        history.append(float((losses["loss_reconstruction"] + losses["loss_reward"]).detach()))
    assert history[-1] < 0.7 * history[0]
    assert float(losses["loss_kl"].detach()) >= model.config.free_nats  # free nats floor the KL


def test_direct_rollout_agrees_with_env_rollout_and_carries_gradients():
    model = vector_model()
    env = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (3,)))
    check_env_specs(env)
    start = TensorDict({"state": torch.randn(2, 6), "belief": torch.randn(2, 16)}, [2])
    actions = (torch.rand(2, 5, 4, 3) * 2 - 1).requires_grad_(True)
    direct = env.rollout_returns(start, actions)
    (grad_direct,) = torch.autograd.grad(direct.sum(), actions)
    rollout = env.rollout(
        4, actions=list(actions.detach()[:, 0].unbind(-2)), auto_reset=False, tensordict=start
    )
    torch.testing.assert_close(direct[:, 0], rollout["next", "reward"].sum((-2, -1)))
    assert grad_direct.abs().sum() > 0
    # The generic objective (env.rollout) agrees in returns and gradients with the direct one.
    from gradcem_torchrl.planners.objective import _RolloutObjective

    generic = _RolloutObjective(env, start, ("next", "reward"), "action")(actions)
    (grad_generic,) = torch.autograd.grad(generic.sum(), actions)
    torch.testing.assert_close(direct, generic)
    torch.testing.assert_close(grad_direct, grad_generic)
    assert env_objective(env, start)(actions.detach()).shape == (2, 5)


def test_planning_from_an_observation_instead_of_a_latent_is_refused_by_name():
    env = LatentImaginationEnv(vector_model(), Bounded(-1.0, 1.0, (3,)))
    observation = TensorDict({"observation": torch.randn(4), "belief": torch.randn(16)}, [])
    with pytest.raises(ValueError, match=r"plans from a latent 'state' and 'belief'; the input "):
        GradCEMPlanner(env, 5, 3, 10, 2)(observation)
    with pytest.raises(ValueError, match=r"lacks 'state' and 'belief' \(its entries: \[\]\)"):
        env.rollout_returns(TensorDict({}, []), torch.zeros(5, 4, 3))


def test_planning_gives_model_parameters_no_grad():
    model = vector_model()
    planner = GradCEMPlanner(LatentImaginationEnv(model, Bounded(-1.0, 1.0, (3,))), 5, 3, 10, 2)
    start = TensorDict({"state": torch.randn(6), "belief": torch.randn(16)}, [])
    planner(start)
    assert all(p.grad is None for p in model.parameters())


def real_env() -> TransformedEnv:
    env = TransformedEnv(DriftEnv(), Compose(InitTracker()))
    env.append_transform(CatTensors(["position"], "observation", del_keys=False))
    return env


def _collected(model: PlaNetWorldModel, planner_cls: type) -> TensorDict:
    """Five steps of ``real_env`` collected by a :class:`PlaNetPolicy` over ``model``."""
    planner = planner_cls(LatentImaginationEnv(model, Bounded(-1.0, 1.0, (3,))), 4, 2, 8, 2)
    policy = PlaNetPolicy(model, planner)
    env = real_env()
    env.append_transform(policy.make_tensordict_primer())
    collector = Collector(env, policy, frames_per_batch=5, total_frames=5)
    batch = next(iter(collector))
    collector.shutdown()
    return batch


@pytest.mark.parametrize("planner_cls", [GradCEMPlanner, CEMPlanner])
def test_policy_runs_inside_a_collector_and_carries_the_belief(planner_cls):
    model = vector_model()
    batch = _collected(model, planner_cls)
    assert batch["action"].shape == (5, 3) and (batch["action"].abs() <= 1).all()
    assert batch["state"].shape == (5, 6)
    # The belief of step t + 1 is the one the policy predicted at step t ...
    torch.testing.assert_close(batch["belief"][1:], batch["next", "belief"][:-1])
    # ... which is the model's filter: the posterior on o_t from b_t (the initial belief at
    # the episode's start), then the transition with a_t.
    assert batch["is_init"][0].item() and not batch["is_init"][1:].any()
    with torch.no_grad():
        belief = torch.where(batch["is_init"], model.initial_belief([5]), batch["belief"])
        state, _ = model.posterior(belief, model.encode(model.preprocess(batch["observation"])))
        expected = model.transition(state, belief, batch["action"])[2]
    torch.testing.assert_close(batch["next", "belief"], expected)
    torch.testing.assert_close(batch["state"], state)
    assert not torch.allclose(batch["next", "belief"], belief)  # the belief moves


def test_training_pairs_each_action_with_the_observation_it_leads_to():
    # What the policy filters at act time, training's RSSM rollout computes: from the latent
    # (s_t, b_t) the policy held, the action a_t gives b_{t+1}, and o_{t+1} the posterior.
    model = vector_model()
    batch = _collected(model, CEMPlanner)
    start = torch.where(batch["is_init"], model.initial_belief([5]), batch["belief"])
    steps = TensorDict(
        {
            "action": batch["action"][:-1],
            ("next", "observation"): batch["next", "observation"][:-1],
            "state": batch["state"][:-1],
            "belief": start[:-1],
        },
        [4],
    ).unsqueeze(-1)  # four one-step sequences [4, 1], each from the policy's latent
    with torch.no_grad():
        out = model.sequence_model(steps)
    torch.testing.assert_close(out["next", "belief"][:, 0], batch["next", "belief"][:-1])
    torch.testing.assert_close(out["next", "posterior_mean"][:, 0], batch["state"][1:])
    # observe runs that rollout on the recorded steps as they are, from the zero latent.
    sequence = batch.select("action", ("next", "observation")).unsqueeze(0)  # [1, 5]
    zeros = sequence.clone()
    zeros["state"], zeros["belief"] = torch.zeros(1, 5, 6), torch.zeros(1, 5, 16)
    with torch.no_grad():
        torch.manual_seed(3)
        observed = model.observe(sequence)
        torch.manual_seed(3)
        direct = model.sequence_model(zeros)
    for key in (("next", "belief"), ("next", "posterior_mean"), ("next", "reward_prediction")):
        torch.testing.assert_close(observed[key], direct[key])


def test_exploration_noise_only_under_random_exploration():
    model = vector_model()
    env = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (3,)))
    planner = CEMPlanner(env, 4, 2, 8, 2, warm_start=False)  # each call independent
    policy = PlaNetPolicy(model, planner, exploration_noise=0.3)
    td = TensorDict({"observation": torch.zeros(3), "belief": torch.zeros(16)}, [])
    actions = {}
    for kind in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
        with set_exploration_type(kind):
            torch.manual_seed(0)
            actions[kind] = policy(td.clone())["action"]
    torch.manual_seed(0)
    planned = planner(
        TensorDict(
            {
                "state": model.posterior(torch.zeros(16), model.encode(torch.zeros(3)))[0],
                "belief": torch.zeros(16),
            },
            [],
        )
    )["action"]
    torch.testing.assert_close(actions[ExplorationType.DETERMINISTIC], planned)
    assert not torch.equal(actions[ExplorationType.RANDOM], planned)


def test_exploration_noise_has_the_configured_scale():
    model = vector_model()
    # Wide bounds: the policy's clamp never cuts the noise, so its whole distribution shows.
    env = LatentImaginationEnv(model, Bounded(-10.0, 10.0, (3,)))
    planner = CEMPlanner(env, 4, 2, 8, 2, warm_start=False)
    policy = PlaNetPolicy(model, planner, exploration_noise=0.3)
    td = TensorDict({"observation": torch.zeros(3), "belief": torch.zeros(16)}, [])
    noise = []
    for seed in range(150):
        actions = {}
        for kind in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
            torch.manual_seed(seed)  # the same plan both times: the difference is the noise
            with set_exploration_type(kind):
                actions[kind] = policy(td.clone())["action"]
        noise.append(actions[ExplorationType.RANDOM] - actions[ExplorationType.DETERMINISTIC])
    noise = torch.cat(noise)  # 450 draws
    assert abs(float(noise.std()) - 0.3) < 0.04 and abs(float(noise.mean())) < 0.04


def test_gradient_planning_through_the_world_model_leaves_its_parameters_untouched():
    from gradcem_torchrl import GradCEMPlanner

    model = vector_model()
    before = [p.detach().clone() for p in model.parameters()]
    planner = GradCEMPlanner(LatentImaginationEnv(model, Bounded(-1.0, 1.0, (3,))), 4, 3, 8, 2)
    latent = TensorDict({"state": torch.zeros(2, 6), "belief": torch.zeros(2, 16)}, [2])
    with torch.no_grad():  # as in a collector
        planner(latent)
    parameters = list(model.parameters())
    assert parameters and all(p.grad is None for p in parameters)
    assert all(torch.equal(a, b) for a, b in zip(before, parameters, strict=True))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(observation="depth"), "Unknown observation kind"),
        (dict(observation_dim=-1), "observation_dim"),
        (dict(embedding_size=0), "embedding_size"),
        (dict(bit_depth=9), "bit_depth"),
        (dict(belief_size=2.5), "belief_size must be an integer, got 2.5"),
        (dict(action_dim=True), "action_dim must be an integer, got True"),
        (dict(min_std=float("nan")), "min_std must be a finite number, got nan"),
        (dict(free_nats=float("inf")), "free_nats must be a finite number"),
        (dict(reward_weight="1"), "reward_weight must be a finite number, got '1'"),
        (dict(kl_weight=-1.0), "kl_weight must be non-negative, got -1.0"),
        (dict(min_std=0.0), "min_std must be positive, got 0.0"),
        (dict(kl_balance=1.0), r"kl_balance must be None or in \(0, 1\), got 1.0"),
        (dict(kl_balance=0), r"kl_balance must be None or in \(0, 1\), got 0"),
        (dict(kl_balance="0.8"), "kl_balance must be None or in"),
    ],
)
def test_bad_world_model_configs(kwargs, message):
    with pytest.raises(ValueError, match=message):
        WorldModelConfig(**kwargs)


def test_vector_model_needs_its_observation_size():
    with pytest.raises(ValueError, match="observation_dim"):
        PlaNetWorldModel(WorldModelConfig("vector"))


def _observed(obs_key: str, observation, reconstruction) -> TensorDict:
    """What ``observe`` returns, with a KL of μ²/2 per step (μ = 3, 4) and reward errors ±1."""
    batch = observation.shape[:2]
    return TensorDict(
        {
            "next": {
                "posterior_mean": torch.zeros(*batch, 1),
                "posterior_std": torch.ones(*batch, 1),
                "prior_mean": torch.tensor([[[3.0], [4.0]]]),
                "prior_std": torch.ones(*batch, 1),
                obs_key: observation,
                f"reco_{obs_key}": reconstruction,
                "reward": torch.tensor([[[2.0], [1.0]]]),
                "reward_prediction": torch.tensor([[[3.0], [0.0]]]),
            }
        },
        batch,
    )


def test_planet_loss_against_a_hand_computed_value(monkeypatch):
    model = vector_model(obs_dim=3, action_dim=1)
    config = model.config
    # Batch 1, time 2, 3 observation dims; errors summed over the 3 dims: 1 + 4 + 0 = 5 and
    # 0 + 9 + 1 = 10, then averaged over batch and time: 7.5. Targets are not zero, so a
    # sum in place of the difference, or a sum over time, gives another value.
    target = torch.tensor([[[1.0, -2.0, 0.5], [3.0, 1.0, -1.0]]])
    delta = torch.tensor([[[1.0, 2.0, 0.0], [0.0, -3.0, 1.0]]])
    monkeypatch.setattr(
        model, "observe", lambda batch: _observed("observation", target, target + delta)
    )
    losses = PlaNetLoss(model)(TensorDict({}, [1, 2]))
    assert config.free_nats < 4.5
    # KL(N(0, 1) ‖ N(μ, 1)) = μ²/2: 4.5 and 8 (above the free nats), averaged: 6.25.
    assert float(losses["loss_kl"]) == pytest.approx((4.5 + 8.0) / 2)
    assert float(losses["loss_reconstruction"]) == pytest.approx((5.0 + 10.0) / 2)
    assert float(losses["loss_reward"]) == pytest.approx(1.0)
    expected = config.kl_weight * 6.25 + 7.5 + config.reward_weight * 1.0
    assert float(losses["loss"]) == pytest.approx(expected)
    assert losses.batch_size == torch.Size([])


def test_the_kl_runs_from_the_posterior_to_the_prior(monkeypatch):
    # With equal stds KL is symmetric: unequal ones tell KL(q ‖ p) from KL(p ‖ q).
    # q = N(0, 1), p = N(0, 2): KL(q ‖ p) = log 2 + 1/8 − 1/2 ≈ 0.318 a state dim, while
    # KL(p ‖ q) = −log 2 + 2 − 1/2 ≈ 0.807. Free nats 0 to see it unclamped.
    model = vector_model(obs_dim=3, action_dim=1, free_nats=0.0)
    target = torch.zeros(1, 2, 3)
    observed = _observed("observation", target, target)
    step = observed["next"]
    step["prior_mean"] = torch.zeros(1, 2, 1)
    step["prior_std"] = torch.full((1, 2, 1), 2.0, requires_grad=True)
    monkeypatch.setattr(model, "observe", lambda batch: observed)
    kl = PlaNetLoss(model)(TensorDict({}, [1, 2]))["loss_kl"]
    assert float(kl.detach()) == pytest.approx(math.log(2) + 1 / 8 - 1 / 2)
    kl.backward()
    # d/dσ_p of log σ_p + σ_q²/(2σ_p²) − 1/2 = 1/σ_p − σ_q²/σ_p³ = 1/2 − 1/8, over 2 steps
    torch.testing.assert_close(step["prior_std"].grad, torch.full((1, 2, 1), 3 / 8 / 2))


@pytest.mark.parametrize("kl_balance", [None, 0.8, 0.3])
def test_kl_balancing_keeps_the_value_and_splits_the_gradient(monkeypatch, kl_balance):
    model = vector_model(obs_dim=3, action_dim=1, kl_balance=kl_balance)
    target = torch.zeros(1, 2, 3)
    observed = _observed("observation", target, target)
    step = observed["next"]
    for key in ("posterior_mean", "prior_mean", "posterior_std", "prior_std"):
        step[key] = step[key].clone().requires_grad_()
    monkeypatch.setattr(model, "observe", lambda batch: observed)
    kl = PlaNetLoss(model)(TensorDict({}, [1, 2]))["loss_kl"]
    assert float(kl.detach()) == pytest.approx((4.5 + 8.0) / 2)  # balancing keeps the value
    kl.backward()
    # d/dμ_prior of the mean of (μ_q − μ_p)²/2 over 2 steps: (μ_p − μ_q)/2 = 1.5 and 2; for the
    # posterior the opposite sign. Balancing scales the prior's by α, the posterior's by 1 − α.
    full = torch.tensor([[[1.5], [2.0]]])
    to_prior, to_posterior = (1.0, 1.0) if kl_balance is None else (kl_balance, 1 - kl_balance)
    torch.testing.assert_close(step["prior_mean"].grad, to_prior * full)
    torch.testing.assert_close(step["posterior_mean"].grad, -to_posterior * full)


def test_the_free_nats_floor_each_time_step_not_the_mean(monkeypatch):
    # PlaNet's rule: a step whose KL is under the free nats gives no gradient, the others
    # keep theirs. KLs of 4.5 and 8 nats floored at 6 a step average to 7; flooring their
    # mean (6.25) instead, Dreamer's rule, would give 6.25 and move both steps.
    model = vector_model(obs_dim=3, action_dim=1, free_nats=6.0)
    target = torch.zeros(1, 2, 3)
    step = _observed("observation", target, target)
    step["next", "prior_mean"] = step["next", "prior_mean"].clone().requires_grad_()
    monkeypatch.setattr(model, "observe", lambda batch: step)
    kl = PlaNetLoss(model)(TensorDict({}, [1, 2]))["loss_kl"]
    assert float(kl.detach()) == pytest.approx((6.0 + 8.0) / 2)
    kl.backward()  # d/dμ of μ²/2 = μ = 4, averaged over 2 steps: 2; the floored step: 0
    torch.testing.assert_close(step["next", "prior_mean"].grad, torch.tensor([[[0.0], [2.0]]]))


def test_balanced_kl_terms_each_keep_the_free_nats(monkeypatch):
    model = vector_model(obs_dim=3, action_dim=1, kl_balance=0.8, free_nats=6.0)
    target = torch.zeros(1, 2, 3)
    step = _observed("observation", target, target)
    step["next", "prior_mean"] = step["next", "prior_mean"].clone().requires_grad_()
    monkeypatch.setattr(model, "observe", lambda batch: step)
    kl = PlaNetLoss(model)(TensorDict({}, [1, 2]))["loss_kl"]
    assert float(kl.detach()) == pytest.approx((6.0 + 8.0) / 2)  # 4.5 floored at 6 in both
    kl.backward()  # only the second step's (8 nats) moves the prior: 0.8 × (4 − 0) / 2
    torch.testing.assert_close(step["next", "prior_mean"].grad, torch.tensor([[[0.0], [1.6]]]))


def test_the_loss_terms_are_float32_from_bf16_network_outputs(monkeypatch):
    # Under CPU autocast the heads give bf16: the KL's log and quotients, and the reward
    # targets (7.3 is 7.3125 in bf16), must not be rounded to bf16 too.
    model = vector_model(obs_dim=3, action_dim=1, free_nats=0.0)
    target = torch.zeros(1, 2, 3)
    observed = _observed("observation", target, target)
    step = observed["next"]
    step["prior_std"] = torch.full((1, 2, 1), 1.5)
    step["reward"] = torch.tensor([[[7.3], [1.7]]])
    for key in ("posterior_mean", "posterior_std", "prior_mean", "prior_std", "reward_prediction"):
        step[key] = step[key].bfloat16()  # all exact in bf16: 0, 1, 3, 4, 1.5
    monkeypatch.setattr(model, "observe", lambda batch: observed)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        losses = PlaNetLoss(model)(TensorDict({}, [1, 2]))
    assert losses["loss_kl"].dtype == losses["loss_reward"].dtype == torch.float32
    # KL(N(0, 1) ‖ N(μ, 1.5²)) = log 1.5 + (1 + μ²) / (2 · 1.5²) − 1/2, for μ = 3 and 4.
    kl = [math.log(1.5) + (1 + mu**2) / 4.5 - 0.5 for mu in (3.0, 4.0)]
    assert float(losses["loss_kl"]) == pytest.approx(sum(kl) / 2, rel=1e-6)
    assert float(losses["loss_reward"]) == pytest.approx(((3 - 7.3) ** 2 + 1.7**2) / 2, rel=1e-6)


def test_planet_loss_sums_a_pixel_error_over_channels_height_and_width(monkeypatch):
    model = PlaNetWorldModel(WorldModelConfig(action_dim=1, **SMALL))
    target = torch.rand(1, 2, 3, 2, 2)
    delta = torch.zeros(1, 2, 3, 2, 2)
    delta[0, 0, 2, 1, 0] = 2.0  # 4 at step 0, in the last channel
    delta[0, 1, 0, 0, 1] = -1.0  # 1 at step 1
    delta[0, 1, 1, 1, 1] = 1.0  # and 1 more
    observed = _observed("pixels", target, target + delta)
    monkeypatch.setattr(model, "observe", lambda batch: observed)
    losses = PlaNetLoss(model)(TensorDict({}, [1, 2]))
    assert float(losses["loss_reconstruction"]) == pytest.approx((4.0 + 2.0) / 2)


def test_the_state_dict_holds_each_tensor_once_and_old_ones_with_aliases_load():
    model = vector_model()
    state = model.state_dict()
    assert len({value.data_ptr() for value in state.values()}) == len(state)
    assert not any(key.startswith("sequence_model.") for key in state)
    assert len(state) == len(list(model.parameters())) + len(list(model.buffers()))
    written_before = dict(state)  # what checkpoints held before: every tensor under both names
    for alias, key in model._aliases.items():
        written_before[alias] = state[key].clone()
    assert len(written_before) == 2 * len(state)
    batch = sequences(2, 5)

    def reconstruct(m: PlaNetWorldModel) -> torch.Tensor:
        torch.manual_seed(5)  # the posterior's samples
        return m.observe(batch)["next", "reco_observation"]

    expected = reconstruct(model)
    for saved in (state, written_before):
        torch.manual_seed(3)  # other initial weights
        loaded = PlaNetWorldModel(model.config)
        loaded.load_state_dict(saved)  # strict
        # The sequence model (what observe runs) reads the loaded weights.
        torch.testing.assert_close(reconstruct(loaded), expected)
        assert not torch.equal(reconstruct(PlaNetWorldModel(model.config)), expected)


@pytest.mark.parametrize("planner", ["gradcem", "torchrl_cem"])
def test_a_float64_action_spec_and_observation_plan_with_a_float32_model(planner):
    from tensordict import TensorDict
    from torchrl.data import Bounded

    from gradcem_torchrl.planners import PlannerConfig, make_planner
    from gradcem_torchrl.world_model import LatentImaginationEnv, PlaNetPolicy

    torch.manual_seed(0)
    model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=3, action_dim=2))
    spec = Bounded(-1.0, 1.0, (2,), dtype=torch.float64)  # a DMC env without DoubleToFloat
    config = PlannerConfig(
        name=planner, planning_horizon=4, optim_steps=2, num_candidates=8, top_k=2
    )
    policy = PlaNetPolicy(model, make_planner(config, LatentImaginationEnv(model, spec)))
    td = TensorDict(
        {
            "observation": torch.rand(5, 3, dtype=torch.float64),  # float64 too
            "belief": torch.zeros(5, model.config.belief_size),
            "is_init": torch.ones(5, 1, dtype=torch.bool),
        },
        [5],
    )
    out = policy(td)
    assert out["action"].dtype == torch.float64 and out["action"].abs().max() <= 1
    assert out["next", "belief"].dtype == torch.float32


def test_a_float64_model_keeps_its_loss_terms_in_float64():
    model = vector_model().double()
    batch = sequences(4, 6).apply(lambda x: x.double() if x.is_floating_point() else x)
    losses = PlaNetLoss(model)(batch)
    assert {value.dtype for value in losses.values()} == {torch.float64}


def test_a_float64_replay_batch_trains_a_float32_model_as_its_float32_copy():
    # What a float64 action or observation spec (a DMC env without DoubleToFloat) stores.
    model = vector_model()
    batch = sequences(4, 6)
    torch.manual_seed(0)
    expected = PlaNetLoss(model)(batch)
    torch.manual_seed(0)
    losses = PlaNetLoss(model)(batch.apply(lambda x: x.double() if x.is_floating_point() else x))
    for name in ("loss", "loss_kl", "loss_reconstruction", "loss_reward"):
        assert losses[name].dtype == torch.float32
        torch.testing.assert_close(losses[name], expected[name])


def test_a_pixel_model_refuses_frames_it_cannot_take():
    from gradcem_torchrl.envs import EnvConfig
    from gradcem_torchrl.training.builders import model_config_for

    class Actions:  # model_config_for reads only the env's action spec for pixels
        action_spec = torch.zeros(1)

    env = EnvConfig("cartpole-swingup", from_pixels=True, image_size=32)
    with pytest.raises(ValueError, match="take 64×64 frames; got image_size=32"):
        model_config_for(WorldModelConfig(), env, Actions())


def test_float_pixels_outside_the_preprocessed_range_are_refused():
    preprocessed = preprocess_pixels(torch.randint(0, 256, (2, 3, 4, 4), dtype=torch.uint8))
    assert preprocess_pixels(preprocessed) is preprocessed  # taken as they are
    with pytest.raises(ValueError, match=r"these span \[0, 1\] \(ToTensorImage gives"):
        preprocess_pixels(torch.tensor([0.0, 0.25, 1.0]))


def test_a_reward_without_its_trailing_dimension_is_refused_not_broadcast():
    model = vector_model(obs_dim=3, action_dim=3)
    batch = sequences(4, 4)  # B == T: [4, 4] against [4, 4, 1] would broadcast silently
    batch["next", "reward"] = batch["next", "reward"].squeeze(-1)
    with pytest.raises(ValueError, match=r"\('next', 'reward'\) has shape \(4, 4\); the model"):
        PlaNetLoss(model)(batch)


def test_the_policy_names_a_missing_belief_and_the_primer():
    model = vector_model(obs_dim=3, action_dim=3)
    planner = CEMPlanner(LatentImaginationEnv(model, Bounded(-1.0, 1.0, (3,))), 4, 2, 8, 2)
    policy = PlaNetPolicy(model, planner)
    with pytest.raises(KeyError, match="make_tensordict_primer"):
        policy(TensorDict({"observation": torch.zeros(3)}))
    with pytest.raises(ValueError, match="exploration_noise must be a non-negative number"):
        PlaNetPolicy(model, planner, exploration_noise=float("nan"))


def test_an_action_spec_of_another_size_than_the_models_is_refused():
    model = vector_model(obs_dim=3, action_dim=2)
    with pytest.raises(ValueError, match=r"shape \(3,\); the model takes actions of 2"):
        LatentImaginationEnv(model, Bounded(-1.0, 1.0, (3,)))


def test_a_model_made_float64_still_plans_in_the_planning_precision():
    # model.double() changes the weights, not the env's float32 specs or planning dtype:
    # the imagination runs in a float32 copy instead of mixing dtypes in one product.
    model = vector_model(obs_dim=3, action_dim=2)
    env = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (2,)))
    start = env.reset(TensorDict(batch_size=[2]))
    actions = torch.rand(2, 5, 4, 2) * 2 - 1
    expected = env.rollout_returns(start, actions)
    model.double()
    for latent in (start, start.apply(lambda t: t.double())):
        returns = env.rollout_returns(latent, actions)
        assert returns.dtype == torch.float32
        torch.testing.assert_close(returns, expected, rtol=1e-4, atol=1e-4)
    planner = GradCEMPlanner(env, 4, 2, 8, 2)
    assert planner(start)["action"].shape == (2, 2)


def test_the_policy_reads_the_action_where_a_torchrl_planner_writes_it():
    from tensordict import TensorDict
    from torchrl.data import Bounded
    from torchrl.modules.planners import CEMPlanner as TorchRLCEMPlanner

    from gradcem_torchrl.world_model import LatentImaginationEnv, PlaNetPolicy

    torch.manual_seed(0)
    model = vector_model(obs_dim=3, action_dim=1)
    env = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (1,)))
    policy = PlaNetPolicy(model, TorchRLCEMPlanner(env, 3, 2, 8, 2, action_key="push"))
    td = TensorDict(
        {
            "observation": torch.zeros(3),
            "belief": torch.zeros(model.config.belief_size),
            "is_init": torch.ones(1, dtype=torch.bool),
        }
    )
    action = policy(td)["action"]  # the policy's key; the planner's is its own
    assert action.shape == (1,) and action.abs().max() <= 1
