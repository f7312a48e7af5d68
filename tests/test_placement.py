"""Device placement without a GPU: every pipeline runs with the model on a stand-in device.

The model goes on ``meta`` (:mod:`stand_in_device`), the environments stay on the CPU, as
with CUDA: any op that mixes the two fails as it would on a GPU machine, so a missing move
is caught here. The values computed on the stand-in mean nothing; these tests check where
things are and that the runs' files and counters come out whole.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from stand_in_device import MetaAccelerator
from torchrl.data import Bounded

from gradcem_torchrl import CEMPlanner, GradCEMPlanner, GradPlanner
from gradcem_torchrl.logging import read_episode
from gradcem_torchrl.training import PRESETS, RunCheckpointer, evaluate, train
from gradcem_torchrl.training.builders import build_env, build_replay_buffer, resolve_device
from gradcem_torchrl.training.inference import load_agent
from gradcem_torchrl.world_model import (
    LatentImaginationEnv,
    PlaNetPolicy,
    PlaNetWorldModel,
    WorldModelConfig,
)

DEBUG = PRESETS["debug"]
SHIPPED = Path(__file__).parents[1] / "checkpoints" / "cartpole-swingup"


STEPS = 10
"""Steps per episode on the stand-in (every op there goes through a Python mode: slow)."""


def _debug_on(device: str, *, memmap: bool, episodes: int = 3):
    """The debug preset, shortened: 2 random episodes, then planned ones, of 10 steps."""
    env = dataclasses.replace(DEBUG.env, max_episode_steps=STEPS)
    replay = dataclasses.replace(DEBUG.replay, memmap=memmap)
    collect = dataclasses.replace(DEBUG.collect, total_episodes=episodes)
    return dataclasses.replace(DEBUG, env=env, device=device, replay=replay, collect=collect)


@pytest.mark.parametrize("memmap", [True, False], ids=["memmap-storage", "ram-storage"])
def test_the_debug_preset_trains_and_resumes_with_the_model_on_an_accelerator(tmp_path, memmap):
    run = tmp_path / "run"
    updates = DEBUG.optim.updates_per_iteration
    with MetaAccelerator() as device:
        first = train(_debug_on(device.type, memmap=memmap), run)
        assert first.model.device == device and first.state.updates == 2 * updates
        assert first.state.evaluations == 1
        # The buffer lives on the model's device unless it is memory-mapped (on disk).
        storage = first.buffer.storage
        assert storage.device == (torch.device("cpu") if memmap else device)
        resumed = train(_debug_on(device.type, memmap=memmap, episodes=4), run, resume=True)
    assert resumed.state.episodes == 4 and resumed.state.updates == 3 * updates
    assert resumed.state.evaluations == 2
    # Adam's step counters stay on the host, as torch keeps them (else a sync per parameter).
    steps = [state["step"] for state in resumed.optimizer.state.values()]
    assert steps and {step.device.type for step in steps} == {"cpu"}
    config = _debug_on("meta", memmap=memmap, episodes=4).to_dict()
    assert RunCheckpointer(run / "checkpoints", config).read_state().episodes == 4
    # The policy's outputs crossed back to the env: the planned episodes carry the plans.
    logged = sorted((run / "episodes").rglob("episode_*.mcap"))
    assert len(logged) == 4
    planned = read_episode(logged[-1])
    horizon = DEBUG.planner.planning_horizon
    assert planned["planner", "action_sequence"].shape == (STEPS, horizon, 1)
    assert planned["action"].device == torch.device("cpu")


def test_a_checkpoint_loads_and_evaluates_with_the_model_on_an_accelerator():
    with MetaAccelerator() as device:
        config, agent = load_agent(SHIPPED, device=device.type)
        assert agent.model.device == device
        assert {p.device for p in agent.policy.planner.parameters()} <= {device}
        env = build_env(config.env, agent.policy, seed=0)
        try:
            metrics, rollouts = evaluate(agent.policy, env, episodes=1, max_steps=3)
        finally:
            env.close()
    rollout = rollouts[0]
    assert rollout.batch_size == (3,) and rollout.device == torch.device("cpu")
    assert rollout["planner", "action_sequence"].shape == (3, config.planner.planning_horizon, 1)
    assert metrics["planning_ms"] > 0


def test_offline_training_moves_the_logged_steps_to_the_model(tmp_path):
    from gradcem_torchrl.training.offline import train_offline

    train(DEBUG, tmp_path / "online")  # on the CPU: the logs to learn from
    with MetaAccelerator() as device:
        config = dataclasses.replace(DEBUG, device=device.type)
        logs = tmp_path / "online" / "episodes"
        trainer = train_offline(config, logs, tmp_path / "offline", updates=3)
    assert trainer.model.device == device and trainer.state.updates == 3
    assert trainer.buffer.storage.device == torch.device("cpu")


@pytest.mark.parametrize("planner", [CEMPlanner, GradCEMPlanner, GradPlanner])
def test_a_policy_on_an_accelerator_plans_from_its_inputs_on_it(planner):
    with MetaAccelerator() as device:
        model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=3, action_dim=2))
        model.to(device)
        env = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (2,)))
        policy = PlaNetPolicy(model, planner(env, 4, 2, 8, 2))
        td = _policy_input(model).to(device)
        out = policy(td)
        assert out["action"].device == device and out["action"].shape == (5, 2)
        assert out["planner", "action_sequence"].shape == (5, 4, 2)
        # Inputs left on the CPU are a clear device error, as on a GPU.
        with pytest.raises(RuntimeError, match="device"):
            policy(_policy_input(model))


@pytest.mark.parametrize("name", ["torchrl_cem", "gradcem"])
def test_torchrl_planners_plan_on_the_device_of_a_model_moved_after_its_env(name):
    from gradcem_torchrl.planners import PlannerConfig, make_planner

    with MetaAccelerator() as device:
        model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=3, action_dim=2))
        env = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (2,)))  # built on the CPU
        config = PlannerConfig(
            name=name, planning_horizon=4, optim_steps=2, num_candidates=8, top_k=2
        )
        policy = PlaNetPolicy(model, make_planner(config, env))
        policy.to(device)  # moves the model, and with it the planning env
        assert env.device == device and env.action_spec.device == device
        out = policy(_policy_input(model).to(device))
        assert out["action"].device == device and out["action"].shape == (5, 2)


def _policy_input(model: PlaNetWorldModel):
    from tensordict import TensorDict

    config = model.config
    return TensorDict(
        {
            "observation": torch.zeros(5, config.observation_dim),
            "belief": torch.zeros(5, config.belief_size),
            "is_init": torch.ones(5, 1, dtype=torch.bool),
        },
        batch_size=[5],
    )


def test_planner_diagnostics_match_their_spec():
    model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=3, action_dim=2))
    env = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (2,)))
    for planner in (CEMPlanner(env, 4, 3, 8, 2), GradCEMPlanner(env, 4, 3, 8, 2)):
        policy = PlaNetPolicy(model, planner)
        out = policy(_policy_input(model))
        spec = planner.plan_spec().expand(5)
        assert spec.is_in(out["planner"]), type(planner).__name__
        assert set(out["planner"].keys()) == set(spec.keys())
        assert ("planner", "return") in policy.out_keys


def test_a_cuda_device_on_a_machine_without_one_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match=r"no CUDA device.*--device cpu"):
        resolve_device("cuda")
    assert resolve_device(None) == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match=r"'cuda:7' was asked for, but this machine has 1 CUDA"):
        resolve_device("cuda:7")


def test_a_device_whose_backend_is_missing_is_a_clear_error(monkeypatch):
    def missing(*args, device=None, **kwargs):
        raise AssertionError("Torch not compiled with XPU enabled")

    monkeypatch.setattr(torch, "empty", missing)
    with pytest.raises(ValueError, match=r"'xpu' is not usable on this machine \(Torch not comp"):
        resolve_device("xpu")

    def no_module(*args, device=None, **kwargs):
        raise ModuleNotFoundError("No module named 'torch.hpu'")  # torch's word for hpu

    monkeypatch.setattr(torch, "empty", no_module)
    with pytest.raises(ValueError, match=r"'hpu' is not usable on this machine \(No module"):
        resolve_device("hpu")


def test_a_run_trained_on_a_gpu_exports_on_a_cpu_machine(tmp_path, monkeypatch):
    # load_agent would take the run's device, cuda, which this machine lacks.
    import json

    from test_training import _as_if_written_on_cuda

    from gradcem_torchrl.training.checkpointing import write_checksums
    from gradcem_torchrl.training.inference import load_config
    from pipelines import export

    train(DEBUG, tmp_path / "run")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for checkpoint in (tmp_path / "run" / "checkpoints").iterdir():
        _as_if_written_on_cuda(checkpoint)
        for value in checkpoint.glob("components/*-config/value.json"):
            config = json.loads(value.read_text())
            value.write_text(json.dumps({**config, "device": "cuda"}))
        write_checksums(checkpoint)
    out = export.main([str(tmp_path / "run"), str(tmp_path / "shipped"), "--device", "cpu"])
    assert load_config(out).device == "cuda"  # the run's, kept
    _, agent = load_agent(out, device="cpu")
    assert agent.model.device == torch.device("cpu")


def test_a_ram_buffer_is_on_the_given_device_and_a_memmap_one_on_disk(tmp_path):
    ram = dataclasses.replace(DEBUG.replay, memmap=False)
    assert build_replay_buffer(ram, None, "meta").storage.device == torch.device("meta")
    disk = build_replay_buffer(DEBUG.replay, tmp_path, "meta").storage.device
    assert disk == torch.device("cpu")


def test_a_checkpoint_written_on_a_gpu_loads_on_a_cpu_machine(tmp_path, monkeypatch):
    """The tensors of a GPU run's checkpoint say cuda:0: loading maps them to the model."""
    from test_training import _as_if_written_on_cuda

    from gradcem_torchrl.training.inference import export_checkpoint

    train(DEBUG, tmp_path / "run")
    exported = export_checkpoint(tmp_path / "run", tmp_path / "shipped")
    _as_if_written_on_cuda(exported)
    _, agent = load_agent(exported, device="cpu")
    assert agent.model.device == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="no CUDA device"):
        load_agent(exported, device="cuda")
