"""World-model update time (loss, backward, Adam) on synthetic sequences, and our layout of
the pixel networks against TorchRL's own.

The pixel encoder and decoder are TorchRL's ``ObsEncoder`` and ``ObsDecoder``; ours holds
their weights channels-last and runs the decoder's first (``1×1``-input) transposed
convolution as a matrix product
(:class:`~gradcem_torchrl.world_model.networks.LatentConvTranspose2d`).
:func:`torchrl_layout` rebuilds a model as TorchRL lays them out, with the same weights, so
both are timed in one process on the same batch.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict

from gradcem_torchrl.benchmarks.timing import median_ms, time_interleaved
from gradcem_torchrl.precision import update_autocast
from gradcem_torchrl.training.config import TrainConfig
from gradcem_torchrl.world_model import PlaNetLoss, PlaNetWorldModel
from gradcem_torchrl.world_model.networks import LatentConvTranspose2d

__all__ = ["measure_updates", "synthetic_batch", "torchrl_layout", "update_step"]


def synthetic_batch(
    config: TrainConfig, model: PlaNetWorldModel, shape: tuple[int, ...] | None = None
) -> TensorDict:
    """A replay sample of ``config``'s shape ``[B, T]``, or of ``shape`` (random frames or
    vectors): an update's cost does not depend on the data."""
    if shape is None:
        shape = (config.replay.batch_sequences, config.replay.sequence_length)
    model_config = model.config
    device = model.device
    if model_config.observation == "pixels":
        size = config.env.resolved().image_size
        obs = torch.randint(0, 256, (*shape, 3, size, size), dtype=torch.uint8, device=device)
    else:
        obs = torch.randn(*shape, model_config.observation_dim, device=device)
    return TensorDict(
        {
            "action": torch.rand(*shape, model_config.action_dim, device=device) * 2 - 1,
            "next": {
                model_config.observation_key: obs,
                "reward": torch.randn(*shape, 1, device=device),
                "done": torch.zeros(*shape, 1, dtype=torch.bool, device=device),
            },
        },
        list(shape),
        device=device,
    )


def update_step(
    model: PlaNetWorldModel, batch: TensorDict, *, lr: float, dtype: torch.dtype
) -> Callable[[], None]:
    """One training update of ``model`` on ``batch``, as the trainer makes it: the loss
    under autocast to ``dtype`` (none for float32), backward, Adam."""
    loss = PlaNetLoss(model).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    device = model.device

    def step() -> None:
        with update_autocast(device, dtype):
            total = loss(batch)["loss"]
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()

    return step


def torchrl_layout(model: PlaNetWorldModel) -> PlaNetWorldModel:
    """A copy of ``model`` with its pixel networks laid out as TorchRL builds them: weights
    contiguous (NCHW) and the decoder's first layer a plain ``ConvTranspose2d``."""
    twin = copy.deepcopy(model)
    if model.config.observation != "pixels":
        return twin
    layers = twin.decoder.decoder
    for index, layer in enumerate(layers):
        if isinstance(layer, LatentConvTranspose2d):
            layers[index] = layer.plain()
    for module in (twin.encoder, twin.decoder):
        module.to(memory_format=torch.contiguous_format)
    return twin


def measure_updates(
    config: TrainConfig,
    model: PlaNetWorldModel,
    *,
    dtypes: Sequence[torch.dtype],
    repeats: int,
) -> list[dict[str, Any]]:
    """Median ms per update of ``model`` (ours) and its :func:`torchrl_layout` twin at each
    dtype, all cases interleaved round by round; one row per dtype."""
    batch = synthetic_batch(config, model)
    layouts = {"ours": model, "torchrl": torchrl_layout(model)}
    calls = {
        (layout, dtype): update_step(copy.deepcopy(net), batch, lr=config.optim.lr, dtype=dtype)
        for dtype in dtypes
        for layout, net in layouts.items()
    }
    names = {key: f"{key[0]} {key[1]}" for key in calls}
    seconds = time_interleaved(
        {names[key]: call for key, call in calls.items()},
        repeats=repeats,
        warmup=2,
        device=model.device,
    )
    rows = []
    for dtype in dtypes:
        ours = median_ms(seconds[names["ours", dtype]])
        theirs = median_ms(seconds[names["torchrl", dtype]])
        rows.append(
            {
                "dtype": str(dtype).removeprefix("torch."),
                "ours_ms": ours,
                "torchrl_layout_ms": theirs,
                "ratio": ours / theirs,
            }
        )
    return rows
