"""The fast message encoders give protobuf's own bytes, one step or many steps at a time."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from tensordict import TensorDict

from gradcem_torchrl.logging import EpisodeWriter, RecorderConfig, RunInfo
from gradcem_torchrl.logging.layout import as_numpy
from gradcem_torchrl.logging.schemas import (
    DTYPES,
    ImageEncoder,
    RawImage,
    Tensor,
    TensorEncoder,
    TensorMap,
    TensorMapEncoder,
    Timestamp,
    dtype_name,
    encode_image,
)

SHAPES = [(), (3,), (2, 3), (2, 0)]


def _reference_tensor(array: np.ndarray, name: str = "") -> Tensor:
    data = np.ascontiguousarray(array, array.dtype.newbyteorder("<")).tobytes()
    return Tensor(name=name, shape=list(array.shape), dtype=dtype_name(array.dtype), data=data)


def _rows(dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    values = np.random.default_rng(0).standard_normal((5, *shape)) * 50
    if dtype == "bfloat16":  # numpy has none: its bits, as the writer's layout hands them over
        return as_numpy(torch.from_numpy(values).bfloat16())
    return values.astype(dtype)


@pytest.mark.parametrize("dtype", sorted(DTYPES))
@pytest.mark.parametrize("shape", SHAPES)
def test_tensor_rows_are_protobufs_bytes(dtype, shape):
    rows = _rows(dtype, shape)
    encoder = TensorEncoder(shape, rows.dtype, "entry")
    expected = [_reference_tensor(row, "entry").SerializeToString() for row in rows]
    assert encoder.encode_rows(rows) == expected
    assert [encoder.encode(row) for row in rows] == expected
    assert encoder.encode_rows(rows[:0]) == []


def test_tensor_rows_of_a_strided_view_are_the_rows_values():
    block = np.arange(24, dtype=np.float32).reshape(4, 6)
    rows = block[:, ::2]  # not contiguous
    encoder = TensorEncoder((3,), np.float32)
    assert encoder.encode_rows(rows) == [_reference_tensor(r).SerializeToString() for r in rows]


def test_tensor_rows_of_another_shape_are_refused_with_both_shapes():
    with pytest.raises(ValueError, match=r"shape \(3,\), got \(4,\)"):
        TensorEncoder((3,), np.float32).encode_rows(np.zeros((2, 4), np.float32))


def test_tensor_map_rows_are_protobufs_bytes():
    entries = [("a", (), np.int64), ("b", (2,), np.bool_), ("empty", (0,), np.float32)]
    rng = np.random.default_rng(1)
    rows = [rng.integers(-9, 9, 4), rng.random((4, 2)) > 0.5, np.zeros((4, 0), np.float32)]
    expected = [
        TensorMap(
            tensors=[
                _reference_tensor(r[i], name) for (name, _, _), r in zip(entries, rows, strict=True)
            ]
        ).SerializeToString()
        for i in range(4)
    ]
    encoder = TensorMapEncoder(entries)
    assert encoder.encode_rows(rows) == expected
    assert encoder.encode([r[2] for r in rows]) == expected[2]
    with pytest.raises(ValueError, match="expected 3 entries, got 2"):
        encoder.encode_rows(rows[:2])


@pytest.mark.parametrize(("channels", "encoding"), [(1, "mono8"), (3, "rgb8"), (4, "rgba8")])
def test_image_rows_are_protobufs_bytes(channels, encoding):
    frames = np.random.default_rng(2).integers(0, 256, (4, 5, 7, channels), dtype=np.uint8)
    times = [0, 999_999_999, 10**9, 1_765_000_000_123_456_789]
    expected = []
    for frame, time in zip(frames, times, strict=True):
        seconds, nanos = divmod(time, 10**9)
        expected.append(
            RawImage(
                timestamp=Timestamp(seconds=seconds, nanos=nanos),
                frame_id="cam0",
                width=7,
                height=5,
                encoding=encoding,
                step=7 * channels,
                data=frame.tobytes(),
            ).SerializeToString()
        )
    assert ImageEncoder((5, 7, channels), "cam0").encode_rows(frames, times) == expected
    assert encode_image(frames[3], times[3], "cam0") == expected[3]


def test_image_rows_of_another_shape_or_dtype_are_refused():
    encoder = ImageEncoder((4, 4, 3))
    with pytest.raises(ValueError, match=r"uint8 frames \[n, 4, 4, 3\], got uint8 \[2, 4, 5, 3\]"):
        encoder.encode_rows(np.zeros((2, 4, 5, 3), np.uint8), [0, 1])
    with pytest.raises(ValueError, match="got float32"):
        encoder.encode_rows(np.zeros((2, 4, 4, 3), np.float32), [0, 1])
    with pytest.raises(ValueError, match="2 frames but 1 times"):
        encoder.encode_rows(np.zeros((2, 4, 4, 3), np.uint8), [0])


def _episode(steps: int) -> TensorDict:
    gen = torch.Generator().manual_seed(3)
    frames = torch.randint(0, 256, (steps + 1, 3, 8, 8), generator=gen, dtype=torch.uint8)
    obs = torch.randn(steps + 1, 2, generator=gen)
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict(
        {
            "pixels": frames[:-1],
            "observation": obs[:-1],
            "action": torch.randn(steps, 1, generator=gen),
            "next": {
                "pixels": frames[1:],
                "observation": obs[1:],
                "reward": torch.randn(steps, 1, generator=gen),
                "done": done,
                "terminated": done.clone(),
                "truncated": torch.zeros_like(done),
            },
        },
        [steps],
    )


def _messages(path) -> list[tuple]:
    with open(path, "rb") as f:
        return [
            (channel.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
            for _, channel, m in make_reader(f).iter_messages(log_time_order=False)
        ]


def test_a_long_batch_and_the_same_steps_one_at_a_time_write_the_same_messages(tmp_path):
    """300 steps at once are encoded in blocks; one at a time they are buffered: the files
    hold the same messages in the same order (channels-first frames included)."""
    episode = _episode(300)
    config = RecorderConfig(folder=str(tmp_path), flush_every=40)
    paths = [tmp_path / "batch.mcap", tmp_path / "steps.mcap"]
    with EpisodeWriter(paths[0], run=RunInfo("r"), config=config, start_time=5) as writer:
        writer.write(episode)
    with EpisodeWriter(paths[1], run=RunInfo("r"), config=config, start_time=5) as writer:
        for step in episode.unbind(0):
            writer.write(step)
    batch, steps = (_messages(p) for p in paths)
    # the two first observations, then 5 messages a step: 2 observations, action, reward, done
    assert len(batch) == 2 + 300 * 5
    assert batch == steps
    last_frame = [m for m in batch if m[0] == "/observation/pixels"][-1]
    expected = episode["next", "pixels"][-1].permute(1, 2, 0).numpy()
    assert last_frame[1:4] == (5 + 300 * 50_000_000, 5 + 300 * 50_000_000, 300)
    assert RawImage.FromString(last_frame[4]).data == expected.tobytes()
