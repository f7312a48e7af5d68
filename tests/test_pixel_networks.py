"""The pixel networks' fast layout: the decoder's first layer as a matrix product,
channels-last weights, the exact pixel preprocessing, and the update benchmark's twin."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from gradcem_torchrl.benchmarks.updates import measure_updates, synthetic_batch, torchrl_layout
from gradcem_torchrl.training import PRESETS
from gradcem_torchrl.world_model import (
    PlaNetLoss,
    PlaNetWorldModel,
    WorldModelConfig,
    preprocess_pixels,
)
from gradcem_torchrl.world_model.networks import LatentConvTranspose2d
from pipelines import bench_updates

SMALL_PIXELS = dict(belief_size=16, state_size=6, hidden_size=24, cnn_channels=4)


@pytest.mark.parametrize(
    ("kernel", "stride"), [(5, 2), ((3, 4), 1), (6, 3)], ids=["k5s2", "k3x4s1", "k6s3"]
)
def test_latent_layer_matches_the_transposed_convolution_and_its_gradients(kernel, stride):
    torch.manual_seed(0)
    layer = nn.ConvTranspose2d(7, 5, kernel, stride=stride).double()
    fast = LatentConvTranspose2d.from_layer(layer)
    assert fast.weight is layer.weight and fast.bias is layer.bias  # shared, not copied
    x = torch.randn(3, 7, 1, 1, dtype=torch.double, requires_grad=True)
    upstream = torch.randn_like(layer(x))
    grads = []
    for module in (layer, fast):
        out = module(x)
        grads.append(torch.autograd.grad(out, [x, layer.weight, layer.bias], upstream))
        assert out.shape == upstream.shape
    torch.testing.assert_close(fast(x), layer(x))
    for ours, theirs in zip(*grads[::-1], strict=True):
        torch.testing.assert_close(ours, theirs)


def test_latent_layer_takes_the_convolution_for_other_inputs():
    torch.manual_seed(0)
    layer = nn.ConvTranspose2d(4, 3, 5, stride=2)
    fast = LatentConvTranspose2d.from_layer(layer)
    for x in (torch.randn(2, 4, 3, 3), torch.randn(4, 1, 1)):  # larger; unbatched
        torch.testing.assert_close(fast(x), layer(x))


@pytest.mark.parametrize(
    "options", [dict(padding=1), dict(output_padding=1, stride=2), dict(bias=False)]
)
def test_latent_layer_refuses_layers_it_does_not_compute(options):
    with pytest.raises(ValueError, match="no padding, output padding, dilation or groups"):
        LatentConvTranspose2d.from_layer(nn.ConvTranspose2d(4, 3, 5, **options))


def test_pixel_model_is_torchrl_layout_in_its_state_dict_and_outputs():
    torch.manual_seed(0)
    model = PlaNetWorldModel(WorldModelConfig(action_dim=1, **SMALL_PIXELS))
    assert isinstance(model.decoder.decoder[0], LatentConvTranspose2d)
    conv = model.encoder.encoder[0].weight
    assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
    twin = torchrl_layout(model)
    assert type(twin.decoder.decoder[0]) is nn.ConvTranspose2d
    assert twin.encoder.encoder[0].weight.is_contiguous()
    # Same keys and values both ways: a checkpoint of either loads into the other.
    ours, theirs = model.state_dict(), twin.state_dict()
    assert ours.keys() == theirs.keys()
    assert all(torch.equal(ours[key], theirs[key]) for key in ours)
    twin.load_state_dict(ours)
    batch = synthetic_batch(PRESETS["pixels-cpu"], model)[:2, :3]
    model.eval(), twin.eval()
    with torch.no_grad():
        torch.manual_seed(1)
        out = PlaNetLoss(model)(batch)
        torch.manual_seed(1)
        reference = PlaNetLoss(twin)(batch)
    for key in ("loss", "loss_kl", "loss_reconstruction", "loss_reward"):
        torch.testing.assert_close(out[key], reference[key], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("bit_depth", [1, 3, 5, 8])
def test_pixel_preprocessing_equals_the_float_formula_for_every_value(bit_depth):
    pixels = torch.arange(256, dtype=torch.uint8).reshape(4, 64)
    expected = torch.floor(pixels.float() / 2 ** (8 - bit_depth)) / 2**bit_depth - 0.5
    assert torch.equal(preprocess_pixels(pixels, bit_depth), expected + 0.5 / 2**bit_depth)
    torch.manual_seed(3)
    noise = torch.rand(4, 64) / 2**bit_depth
    torch.manual_seed(3)
    assert torch.equal(preprocess_pixels(pixels, bit_depth, noise=True), expected + noise)
    assert torch.equal(pixels, torch.arange(256, dtype=torch.uint8).reshape(4, 64))


def test_noisy_preprocessing_stays_below_one_half_and_reads_back(monkeypatch):
    # A white pixel's bin (31/32 - 0.5) plus a draw within 2^-21 of 1 rounded to 0.5 in
    # float32, which the float-input check then refused as out of range.
    largest = torch.tensor(1.0 - 2**-24)  # the largest float32 torch.rand can draw
    monkeypatch.setattr(torch, "rand_like", lambda x: torch.full_like(x, float(largest)))
    out = preprocess_pixels(torch.full((2, 3), 255, dtype=torch.uint8), 5, noise=True)
    assert float(out.max()) < 0.5
    assert torch.equal(preprocess_pixels(out, 5), out)  # a preprocessed frame reads back


def test_measure_updates_times_both_layouts_at_each_dtype():
    torch.manual_seed(0)
    model = PlaNetWorldModel(WorldModelConfig(action_dim=1, **SMALL_PIXELS))
    before = {key: value.clone() for key, value in model.state_dict().items()}
    rows = measure_updates(
        PRESETS["debug"], model, dtypes=[torch.float32, torch.bfloat16], repeats=1
    )
    assert [row["dtype"] for row in rows] == ["float32", "bfloat16"]
    for row in rows:
        assert row["ours_ms"] > 0 and row["torchrl_layout_ms"] > 0
        assert row["ratio"] == pytest.approx(row["ours_ms"] / row["torchrl_layout_ms"])
    # The timed updates train copies: the model handed in is left as it was.
    assert all(torch.equal(before[key], value) for key, value in model.state_dict().items())


def test_bench_updates_writes_its_table_and_refuses_bad_counts(tmp_path, capsys):
    for bad in (["--repeats", "0"], ["--threads", "-1"]):
        with pytest.raises(SystemExit):
            bench_updates.parse_args(bad)
    assert "expected a positive integer" in capsys.readouterr().err
    out = tmp_path / "updates"
    bench_updates.main(
        ["--presets", "debug", "--dtypes", "float32", "--repeats", "1", "--out", str(out)]
    )
    table = (out / "table.md").read_text()
    assert table.startswith("Measured on ") and "bf16 matrix units" in table
    assert "| debug | float32 |" in table
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [(row["preset"], row["dtype"]) for row in rows] == [("debug", "float32")]
