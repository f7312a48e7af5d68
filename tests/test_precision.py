"""Planning precision: bf16 imagination agrees with float32, follows the model's weights,
and is chosen where the hardware has bf16 matrix units."""

from __future__ import annotations

import argparse

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from gradcem_torchrl import precision as precision_module
from gradcem_torchrl.planners import PlannerConfig
from gradcem_torchrl.planners.settings import add_planner_arguments, planner_from_args
from gradcem_torchrl.precision import has_fast_bfloat16, planning_dtype
from gradcem_torchrl.training.builders import build_planner
from gradcem_torchrl.world_model import LatentImaginationEnv, PlaNetWorldModel, WorldModelConfig


def _model() -> PlaNetWorldModel:
    torch.manual_seed(0)
    config = WorldModelConfig(
        "vector",
        observation_dim=3,
        action_dim=2,
        belief_size=32,
        state_size=8,
        hidden_size=32,
        embedding_size=32,
    )
    return PlaNetWorldModel(config)


def _start(model: PlaNetWorldModel, batch: int = 3) -> TensorDict:
    generator = torch.Generator().manual_seed(1)
    config = model.config
    return TensorDict(
        {
            "state": torch.randn(batch, config.state_size, generator=generator),
            "belief": torch.rand(batch, config.belief_size, generator=generator) * 2 - 1,
        },
        batch_size=[batch],
    )


def test_bf16_imagination_agrees_with_float32_and_returns_float32_gradients():
    model = _model()
    spec = Bounded(-1.0, 1.0, (2,))
    exact = LatentImaginationEnv(model, spec)
    fast = LatentImaginationEnv(model, spec, precision="bfloat16")
    assert exact.planning_dtype == torch.float32 and fast.planning_dtype == torch.bfloat16
    start = _start(model)
    actions = (torch.rand(3, 50, 6, 2) * 2 - 1).requires_grad_(True)
    reference = exact.rollout_returns(start, actions)
    returns = fast.rollout_returns(start, actions)
    assert returns.dtype == torch.float32 and returns.shape == (3, 50)
    assert not torch.equal(returns, reference)  # computed in bf16 indeed
    scale = reference.abs().mean()
    assert (returns - reference).abs().max() < 0.05 * scale  # bf16: ~3 significant digits
    (grad,) = torch.autograd.grad(returns.sum(), actions)
    (exact_grad,) = torch.autograd.grad(reference.sum(), actions)
    assert grad.dtype == torch.float32
    cosine = torch.nn.functional.cosine_similarity(grad.flatten(), exact_grad.flatten(), dim=0)
    assert cosine > 0.95
    # The model's parameters get no gradient from planning, in either precision.
    assert all(p.grad is None for p in model.parameters())


def test_the_bf16_copy_follows_the_model_after_every_update():
    model = _model()
    spec = Bounded(-1.0, 1.0, (2,))
    fast = LatentImaginationEnv(model, spec, precision="bfloat16")
    start, actions = _start(model), torch.rand(3, 20, 6, 2) * 2 - 1
    before = fast.rollout_returns(start, actions)
    with torch.no_grad():
        model.reward_head.mlp[-1].bias.add_(1.0)  # every step's reward up by 1
    after = fast.rollout_returns(start, actions)
    torch.testing.assert_close(after - before, torch.full_like(before, 6.0), rtol=0, atol=0.1)


@pytest.mark.parametrize("sample", [False, True])
def test_bf16_returns_keep_the_ranking_of_a_converged_population_whatever_their_size(sample):
    # A converged population's returns differ by far less than bf16's step at their size
    # (0.25 at 38): summed in bf16 they collapse onto a few values, and the ranking the
    # refit reads is noise. Summed in float32, adding a constant reward keeps the ranking.
    model = _model()
    spec = Bounded(-1.0, 1.0, (2,))
    fast = LatentImaginationEnv(model, spec, precision="bfloat16", sample=sample)
    start = _start(model, batch=1)
    generator = torch.Generator().manual_seed(2)
    actions = 0.3 + 0.1 * torch.randn(1, 200, 6, 2, generator=generator)  # [1, G, H, A]
    torch.manual_seed(0)  # the same sampled prior states in both calls (sample=True)
    small = fast.rollout_returns(start, actions)[0]
    with torch.no_grad():
        model.reward_head.mlp[-1].bias.add_(30.0)  # every step's reward up by 30
    torch.manual_seed(0)
    large = fast.rollout_returns(start, actions)[0]
    assert small.unique().numel() > 150  # apart (bf16 sums: 58 of 1000 seen)
    shift = large - small  # the same for every candidate: 6 steps of the bias change
    assert (shift - shift.mean()).abs().max() < 0.05 * small.std()  # bf16 sums: > 1 std
    kept = set(large.topk(20).indices.tolist()) & set(small.topk(20).indices.tolist())
    assert len(kept) >= 18  # bf16 sums: a random pick's 2


def test_building_the_bf16_copy_draws_nothing_from_the_global_rng():
    # The copy is built at the first planning call: a resumed run would otherwise draw at a
    # point where the uninterrupted one did not.
    model = _model()
    fast = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (2,)), precision="bfloat16")
    start, actions = _start(model), torch.zeros(3, 5, 6, 2)
    torch.manual_seed(0)
    expected = torch.rand(4)
    torch.manual_seed(0)
    fast.rollout_returns(start, actions)  # builds the copy
    assert torch.equal(torch.rand(4), expected)


def test_auto_is_bf16_only_where_the_hardware_multiplies_it(monkeypatch):
    monkeypatch.setattr(precision_module, "_cpu_flags", lambda: frozenset({"avx2", "amx_bf16"}))
    assert has_fast_bfloat16(torch.device("cpu"))
    assert planning_dtype("auto", "cpu") == torch.bfloat16
    monkeypatch.setattr(precision_module, "_cpu_flags", lambda: frozenset({"avx2", "avx512f"}))
    assert planning_dtype("auto", "cpu") == torch.float32
    assert planning_dtype("bfloat16", "cpu") == torch.bfloat16  # asked for: always
    monkeypatch.setattr(precision_module, "_cpu_flags", lambda: frozenset({"amx_bf16"}))
    assert planning_dtype("auto", "cpu", width=128) == torch.bfloat16
    assert planning_dtype("auto", "cpu", width=64) == torch.float32  # AMX, but too narrow
    model = _model()  # 32 units wide: auto stays in float32 even with AMX
    assert (
        LatentImaginationEnv(model, Bounded(-1.0, 1.0, (2,)), precision="auto").planning_dtype
        == torch.float32
    )
    assert not has_fast_bfloat16(torch.device("meta"))
    with pytest.raises(ValueError, match="Unknown precision 'half'"):
        planning_dtype("half", "cpu")


def test_the_precision_goes_from_the_command_line_to_the_imagination_env():
    parser = argparse.ArgumentParser()
    add_planner_arguments(parser)
    args = parser.parse_args(["--precision", "bfloat16"])
    config = planner_from_args(PlannerConfig(num_candidates=20, top_k=4), args)
    assert config.precision == "bfloat16"
    planner = build_planner(config, _model(), Bounded(-1.0, 1.0, (2,)))
    assert planner.env.planning_dtype == torch.bfloat16
    with pytest.raises(SystemExit):
        parser.parse_args(["--precision", "half"])
