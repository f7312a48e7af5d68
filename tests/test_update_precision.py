"""The world-model updates' precision (``optim.precision``): bf16 autocast where asked, float32
weights, gradients and Adam moments either way, and ``auto`` judged per model kind."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from gradcem_torchrl import precision as precision_module
from gradcem_torchrl.training import PRESETS, TrainState
from gradcem_torchrl.training.agent import loop_settings, update_dtype
from gradcem_torchrl.training.builders import TRAJ_KEY, build_replay_buffer
from gradcem_torchrl.training.config import OptimConfig, ReplayConfig
from gradcem_torchrl.training.loop import LoopSettings, Trainer
from gradcem_torchrl.world_model import PlaNetLoss, PlaNetWorldModel, WorldModelConfig
from pipelines import train as train_cli


class SpyLoss(nn.Module):
    """PlaNet's loss, noting the autocast state and the dtype of a matmul inside it."""

    def __init__(self, model: PlaNetWorldModel) -> None:
        super().__init__()
        self.inner = PlaNetLoss(model)
        self.seen: list[tuple[bool, torch.dtype]] = []

    def forward(self, batch: TensorDictBase) -> TensorDict:
        probe = torch.ones(2, 2) @ torch.ones(2, 2)
        self.seen.append((torch.is_autocast_enabled("cpu"), probe.dtype))
        return self.inner(batch)


def _episodes(episodes: int, length: int, observation_dim: int) -> TensorDict:
    generator = torch.Generator().manual_seed(0)
    total = episodes * length
    step = torch.arange(length).repeat(episodes)
    return TensorDict(
        {
            "action": torch.rand(total, 1, generator=generator) * 2 - 1,
            ("next", "observation"): torch.randn(total, observation_dim, generator=generator),
            ("next", "reward"): torch.randn(total, 1, generator=generator),
            ("next", "done"): (step == length - 1).unsqueeze(-1),
            TRAJ_KEY: torch.arange(episodes).repeat_interleave(length),
        },
        [total],
    )


def _trainer(tmp_path, dtype: torch.dtype) -> tuple[Trainer, SpyLoss]:
    torch.manual_seed(0)  # the initial weights and, after them, the sampler's draws
    config = WorldModelConfig(
        "vector", observation_dim=3, action_dim=1, belief_size=16, state_size=4, hidden_size=16
    )
    model = PlaNetWorldModel(config)
    replay = ReplayConfig(capacity=200, batch_sequences=4, sequence_length=6, memmap=False)
    buffer = build_replay_buffer(replay, tmp_path)
    buffer.extend(_episodes(4, 10, 3))
    loss = SpyLoss(model)
    settings = LoopSettings(
        updates_per_batch=1,
        seed_episodes=1,
        episodes_per_batch=1,
        sequences=4,
        grad_clip=1000.0,
        update_dtype=dtype,
    )
    trainer = Trainer(
        collector=[],
        buffer=buffer,
        model=model,
        loss=loss,
        optimizer=torch.optim.Adam(model.parameters(), lr=1e-3),
        loggers=[],
        settings=settings,
        state=TrainState(),
        store_keys=[],
    )
    return trainer, loss


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_updates_run_under_autocast_only_when_asked_and_keep_float32_state(tmp_path, dtype):
    trainer, loss = _trainer(tmp_path, dtype)
    before = [p.detach().clone() for p in trainer.model.parameters()]
    trainer.update(3)
    assert loss.seen == [(dtype != torch.float32, dtype)] * 3
    assert not torch.is_autocast_enabled("cpu")  # only around the loss
    assert all(p.dtype == torch.float32 for p in trainer.model.parameters())
    assert all(p.grad is None or p.grad.dtype == torch.float32 for p in trainer.model.parameters())
    moments = [s["exp_avg"] for s in trainer.optimizer.state.values()]
    assert moments and all(m.dtype == torch.float32 for m in moments)
    moved = [not torch.equal(a, p) for a, p in zip(before, trainer.model.parameters(), strict=True)]
    assert sum(moved) > len(moved) // 2
    assert all(torch.isfinite(torch.tensor(list(h.values()))).all() for h in trainer.history)


def test_bf16_updates_follow_the_float32_losses(tmp_path):
    """Same samples, same start: the bf16 losses stay within a few percent of float32's."""
    histories = {}
    for dtype in (torch.float32, torch.bfloat16):
        trainer, _ = _trainer(tmp_path / str(dtype), dtype)
        trainer.update(5)
        histories[dtype] = torch.tensor([h["loss"] for h in trainer.history])
    full, half = histories[torch.float32], histories[torch.bfloat16]
    assert not torch.equal(full, half)  # bf16 did compute something else
    torch.testing.assert_close(half, full, rtol=0.05, atol=0.05)


def test_auto_picks_bf16_for_pixel_models_on_fast_bf16_hardware(monkeypatch):
    pixels, state = PRESETS["pixels-cpu"], PRESETS["cpu"]

    def with_precision(config, precision):
        optim = dataclasses.replace(config.optim, precision=precision)
        return dataclasses.replace(config, optim=optim)

    # On the CPU, whatever GPU the machine has (the presets' device is CUDA where there is one).
    pixels, state = (dataclasses.replace(c, device="cpu") for c in (pixels, state))
    monkeypatch.setattr(precision_module, "_cpu_flags", lambda: frozenset({"amx_bf16"}))
    assert update_dtype(with_precision(pixels, "auto")) == torch.bfloat16
    assert update_dtype(with_precision(state, "auto")) == torch.float32  # 64 units: too narrow
    assert loop_settings(with_precision(pixels, "auto")).update_dtype == torch.bfloat16
    monkeypatch.setattr(precision_module, "_cpu_flags", lambda: frozenset({"avx2"}))
    assert update_dtype(with_precision(pixels, "auto")) == torch.float32
    assert update_dtype(with_precision(pixels, "bfloat16")) == torch.bfloat16  # asked: always
    assert pixels.optim.precision == "auto" and OptimConfig().precision == "float32"
    assert update_dtype(pixels) == torch.float32  # the preset's auto, without AMX


def test_update_precision_from_the_command_line_and_bad_values():
    args = train_cli.parse_args(["--run-dir", "r", "--update-precision", "bfloat16"])
    config = train_cli.build_config(PRESETS["debug"], args)
    assert config.optim.precision == "bfloat16"
    assert config.planner.precision == PRESETS["debug"].planner.precision  # a separate choice
    assert config.optim.updates_per_iteration == PRESETS["debug"].optim.updates_per_iteration
    args = train_cli.parse_args(["--run-dir", "r", "--updates-per-iteration", "7"])
    optim = train_cli.build_config(PRESETS["pixels-cpu"], args).optim
    assert optim == dataclasses.replace(PRESETS["pixels-cpu"].optim, updates_per_iteration=7)
    with pytest.raises(SystemExit):
        train_cli.parse_args(["--run-dir", "r", "--updates-per-iteration", "0"])
    with pytest.raises(ValueError, match=r"optim\.precision must be one of"):
        OptimConfig(precision="half")
    with pytest.raises(SystemExit):
        train_cli.parse_args(["--run-dir", "r", "--update-precision", "half"])
