"""What to record and where: :class:`RecorderConfig` (switch, keys) and :class:`RunInfo`."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import platform
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Literal

from tensordict import NestedKey

__all__ = ["RecorderConfig", "RunInfo", "package_versions"]


@dataclass(frozen=True)
class RecorderConfig:
    """How episodes are recorded to MCAP; one file per episode.

    Examples:
        >>> config = RecorderConfig(folder="runs/episodes", flush_every=20)
        >>> config.enabled, config.pixels_key, config.reward_key
        (True, 'pixels', ('next', 'reward'))
    """

    enabled: bool = True
    """Record episodes at all; with ``False`` every recorder is a no-op."""
    folder: str = "episodes"
    """Root folder; episode ``i`` of run ``r`` goes to ``{folder}/{r}/{prefix}_{i:06d}.mcap``."""
    flush_every: int = 50
    """Close a chunk and flush the file every this many steps: a crash loses at most as many."""
    control_period: float = 0.05
    """Seconds between steps: message ``log_time`` = episode start + step × period."""
    pixels_key: NestedKey | None = "pixels"
    """Camera frames (``uint8 [H, W, C]``), logged as ``foxglove.RawImage``; ``None``: none."""
    render_frames: bool = False
    """Training pipelines, state-based runs: render the camera at every step anyway and log
    the frames, so the episodes can be watched (the model still reads the state vector;
    collection is slower by the render time). Pixel runs always log their frames."""
    observation_keys: tuple[NestedKey, ...] | None = None
    """Observation entries logged as tensors; ``None``: every root entry that is also under
    ``"next"`` (except the pixels, done flags and reward)."""
    action_key: NestedKey = "action"
    """The action taken at each step."""
    reward_key: NestedKey = ("next", "reward")
    """The reward received after each action."""
    terminated_key: NestedKey | None = ("next", "terminated")
    """Termination flag; ``None`` or absent from the data: not logged."""
    truncated_key: NestedKey | None = ("next", "truncated")
    """Truncation flag; ``None`` or absent from the data: not logged."""
    done_key: NestedKey = ("next", "done")
    """Where an episode ends (used to split collector batches; also logged when present)."""
    diagnostics_key: NestedKey | None = "planner"
    """Sub-tensordict of planner diagnostics (planned sequence, predicted return, per-iteration
    best/mean returns): each entry becomes a topic ``/planner/...``; ignored when absent."""
    traj_key: NestedKey = ("collector", "traj_ids")
    """Trajectory ids of collector batches: steps with the same id belong to the same episode."""
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    """Chunk compression."""
    frame_id: str = "camera"
    """``frame_id`` of the images (what Foxglove shows as their coordinate frame)."""

    def __post_init__(self) -> None:
        if self.flush_every < 1:
            raise ValueError(f"flush_every must be a positive integer, got {self.flush_every}")
        if self.control_period <= 0:
            raise ValueError(f"control_period must be positive, got {self.control_period}")
        if self.compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"unknown compression {self.compression!r}")


@dataclass(frozen=True)
class RunInfo:
    """What is written into every episode's start metadata, and the run's config attachment.

    Examples:
        >>> run = RunInfo("cartpole-s0", env="dm_control", task="cartpole-swingup", seed=0)
        >>> run.start_metadata(episode=3)["episode"]
        '3'
    """

    run_id: str
    """Names the run's folder; episodes of one run share it."""
    env: str = ""
    """Environment (library or class)."""
    task: str = ""
    """Task within the environment."""
    planner: str = ""
    """Planner name, e.g. ``"gradcem"``."""
    planner_settings: Mapping[str, Any] = field(default_factory=dict)
    """Planner hyper-parameters (JSON-serialisable, or a dataclass)."""
    seed: int | None = None
    """The run's seed."""
    config: Any = None
    """The run's whole config (a dataclass, a mapping or a string), attached to every episode."""
    extra: Mapping[str, Any] = field(default_factory=dict)
    """Further start-metadata entries."""

    def __post_init__(self) -> None:
        if not self.run_id or "/" in self.run_id or self.run_id in (".", ".."):
            raise ValueError(f"run_id must be a non-empty folder name, got {self.run_id!r}")

    def start_metadata(self, **entries: Any) -> dict[str, str]:
        """The ``episode_start`` metadata record: every value JSON-encoded."""
        record = {
            "run_id": self.run_id,
            "env": self.env,
            "task": self.task,
            "planner": self.planner,
            "planner_settings": _plain(self.planner_settings),
            "seed": self.seed,
            "versions": package_versions(),
            **{k: _plain(v) for k, v in self.extra.items()},
            **entries,
        }
        return {k: to_json(v) for k, v in record.items()}

    def config_attachment(self) -> tuple[str, str, bytes] | None:
        """``(name, media type, data)`` of the config attachment, or ``None`` without config."""
        if self.config is None:
            return None
        if isinstance(self.config, bytes):
            return "config.txt", "text/plain", self.config
        if isinstance(self.config, str):
            return "config.txt", "text/plain", self.config.encode()
        try:
            text = json.dumps(_plain(self.config), indent=2, sort_keys=True, default=str)
        except (TypeError, ValueError, RecursionError) as error:
            raise TypeError(
                f"RunInfo.config ({type(self.config).__name__}) cannot be written as the "
                f"episode's config attachment: {error}. Give a dataclass or mapping of plain "
                "values, or the config as a str."
            ) from error
        return "config.json", "application/json", text.encode()


def to_json(value: Any) -> str:
    """Compact JSON; non-JSON values (paths, dtypes) as their ``str``."""
    return json.dumps(value, separators=(",", ":"), default=str)


def json_float(value: float) -> float | str:
    """A float for strict JSON: non-finite values as strings (``"inf"``, ``"nan"``)."""
    return value if math.isfinite(value) else str(value)


def from_json(record: Mapping[str, str]) -> dict[str, Any]:
    """Decodes a metadata record written with :func:`to_json` (other values stay strings)."""
    out: dict[str, Any] = {}
    for key, value in record.items():
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def package_versions() -> dict[str, str]:
    """Versions of Python and of the packages that shape the data (looked up once).

    Examples:
        >>> sorted(package_versions())[:3]
        ['gradcem-torchrl', 'mcap', 'numpy']
    """
    return dict(_versions())


@functools.cache
def _versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("gradcem-torchrl", "torch", "torchrl", "tensordict", "mcap", "numpy"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions
