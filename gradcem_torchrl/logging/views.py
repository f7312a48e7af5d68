"""Looking at an episode: a frame strip (PNG) or animation (GIF), and reward/action plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure
from PIL import Image
from tensordict import NestedKey, TensorDictBase

from gradcem_torchrl.logging.layout import as_tuple
from gradcem_torchrl.logging.reader import read_episode

__all__ = ["frame_strip", "plot_episode", "save_frames"]


def _episode(episode: TensorDictBase | str | Path) -> tuple[TensorDictBase, str]:
    """The episode's data, and what to call it in messages (its file, where it has one)."""
    if isinstance(episode, (str, Path)):
        return read_episode(episode), str(episode)
    return episode, "the episode"


def _entry(data: TensorDictBase, key: NestedKey, where: str, what: str) -> torch.Tensor:
    """``data[key]``, or an error naming the episode and what it lacks.

    Raises:
        ValueError: the episode has no complete step (e.g. its writer crashed before the
            first flush).
        KeyError: it has steps, but no ``key``.
    """
    if data.batch_dims != 1 or data.batch_size[0] == 0:
        raise ValueError(
            f"{where}: no complete step (batch {list(data.batch_size)}; a writer that crashed "
            f"before its first flush leaves none): no {what} to show"
        )
    value = data.get(key, None)
    if value is None:
        entries = ", ".join(sorted(str(as_tuple(k)) for k in data.keys(True, True)))
        hint = (
            " (a state-based run logs camera frames with record.render_frames=True: "
            "train --record-frames)"
            if what == "frames"
            else ""
        )
        raise KeyError(f"{where}: no {what} under {key!r}{hint}; entries: {entries}")
    return value


def _frames(data: TensorDictBase, key: NestedKey, where: str) -> np.ndarray:
    """All frames ``0..T`` (the last one from ``"next"``) as uint8 ``[T + 1, H, W, C]``."""
    first = _entry(data, key, where, "frames")
    last = _entry(data, ("next", *((key,) if isinstance(key, str) else key)), where, "frames")
    frames = torch.cat([first, last[-1:]]).numpy()
    if frames.ndim == 4 and frames.shape[1] in (1, 3, 4) and frames.shape[-1] not in (1, 3, 4):
        frames = frames.transpose(0, 2, 3, 1)  # [T, C, H, W] -> [T, H, W, C]
    if frames.dtype != np.uint8 or frames.ndim != 4:
        raise ValueError(
            f"{where}: {key!r} is not uint8 [T, H, W, C] frames: {frames.dtype} {frames.shape}"
        )
    return frames


def frame_strip(frames: np.ndarray, count: int = 8, columns: int = 8) -> np.ndarray:
    """``count`` evenly spaced frames tiled in a grid of ``columns`` (1-pixel white gaps).

    Examples:
        >>> frame_strip(np.zeros((20, 4, 4, 3), np.uint8), count=4, columns=2).shape
        (9, 9, 3)
    """
    index = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int))
    chosen = frames[index]
    rows = -(-len(chosen) // columns)
    columns = min(columns, len(chosen))
    h, w, c = chosen.shape[1:]
    grid = np.full((rows * (h + 1) - 1, columns * (w + 1) - 1, c), 255, np.uint8)
    for i, frame in enumerate(chosen):
        r, col = divmod(i, columns)
        grid[r * (h + 1) : r * (h + 1) + h, col * (w + 1) : col * (w + 1) + w] = frame
    return grid


def save_frames(
    episode: TensorDictBase | str | Path,
    out: str | Path,
    *,
    key: NestedKey = "pixels",
    count: int = 8,
    columns: int = 8,
    scale: int = 2,
    fps: float = 20.0,
) -> Path:
    """Writes the pixels of an episode as a frame strip (``.png``) or an animation (``.gif``).

    Args:
        episode (TensorDictBase or path): an episode ``[T]`` or its file.
        out (str or Path): ``*.png`` (strip of ``count`` frames) or ``*.gif`` (every frame).
        key (NestedKey): the pixels entry.
        count, columns (int): frames in the strip, and per row.
        scale (int): integer upscaling (nearest neighbour).
        fps (float): GIF frame rate.

    Examples:
        >>> import tempfile
        >>> from tensordict import TensorDict
        >>> pixels = torch.randint(0, 255, (5, 8, 8, 3), dtype=torch.uint8)
        >>> episode = TensorDict({"pixels": pixels, "next": {"pixels": pixels}}, [5])
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     Image.open(save_frames(episode, f"{tmp}/strip.png", count=3)).size
        (52, 16)
    """
    out = Path(out)
    data, where = _episode(episode)
    frames = _frames(data, key, where)
    if frames.shape[-1] == 1:
        frames = frames.repeat(3, axis=-1)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        images = [_scaled(Image.fromarray(f), scale) for f in frames]
        duration = round(1000 / fps)
        images[0].save(out, save_all=True, append_images=images[1:], duration=duration, loop=0)
    elif out.suffix.lower() == ".png":
        _scaled(Image.fromarray(frame_strip(frames, count, columns)), scale).save(out)
    else:
        raise ValueError(f"{out}: choose a .png (frame strip) or .gif (animation) file")
    return out


def _scaled(image: Image.Image, scale: int) -> Image.Image:
    if scale == 1:
        return image
    return image.resize((image.width * scale, image.height * scale), Image.Resampling.NEAREST)


def plot_episode(
    episode: TensorDictBase | str | Path,
    out: str | Path | None = None,
    *,
    action_key: NestedKey = "action",
    reward_key: NestedKey = ("next", "reward"),
) -> Figure:
    """Reward (and cumulative return) and every action dimension over time.

    Args:
        episode (TensorDictBase or path): an episode ``[T]`` or its file.
        out (str or Path, optional): where to save the figure (format from the suffix).
        action_key, reward_key (NestedKey): the entries to plot.

    Examples:
        >>> from tensordict import TensorDict
        >>> episode = TensorDict({"action": torch.randn(10, 2),
        ...                       "next": {"reward": torch.randn(10, 1)}}, [10])
        >>> len(plot_episode(episode).axes)  # reward, its cumulative twin, actions
        3
    """
    data, where = _episode(episode)
    reward, action = (
        _entry(data, k, where, w).double().reshape(data.batch_size[0], -1)
        for k, w in ((reward_key, "reward"), (action_key, "actions"))
    )
    reward, action = reward.sum(-1).numpy(), action.numpy()
    steps = np.arange(len(reward))
    fig = Figure(figsize=(8, 5), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.plot(steps, reward, label="reward")
    twin = top.twinx()
    twin.plot(steps, np.cumsum(reward), color="tab:gray", linestyle="--", label="return")
    top.set_ylabel("reward")
    twin.set_ylabel("cumulative return")
    top.set_title(f"{len(reward)} steps, return {reward.sum():.3f}")
    for dim in range(action.shape[1]):
        bottom.plot(steps, action[:, dim], label=f"action[{dim}]")
    bottom.set_xlabel("step")
    bottom.set_ylabel("action")
    if action.shape[1] <= 8:
        bottom.legend(loc="upper right", fontsize="small")
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=100)
    return fig
