"""Which TensorDict entries become which MCAP topics, and how each step is encoded.

Topics: ``/observation/<key>`` per observation (``foxglove.RawImage`` for the pixels, a
``Tensor`` otherwise; one message per step index ``0..T``, the last being the final
observation), ``/action`` and ``/reward`` (``Tensor``), ``/done`` (a ``TensorMap`` of the
terminated / truncated / done flags) and ``/planner`` (a ``TensorMap`` of the planner
diagnostics), one message per step ``0..T-1``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import NestedKey, TensorDictBase, unravel_key

from gradcem_torchrl.logging.config import RecorderConfig
from gradcem_torchrl.logging.dtypes import BFLOAT16, DTYPES, dtype_name
from gradcem_torchrl.logging.schemas import (
    RAW_IMAGE,
    TENSOR,
    TENSOR_MAP,
    ImageEncoder,
    TensorEncoder,
    TensorMapEncoder,
)

__all__ = ["StepLayout", "Stream", "as_numpy", "as_tuple", "key_topic", "take"]

OBSERVATION = "observation"  # one message per step index 0..T (the last one is the final obs)
STEP = "step"  # one message per step index 0..T-1
_NOT_OBSERVATIONS = ("done", "terminated", "truncated", "reward")

Key = tuple[str, ...]


def as_tuple(key: NestedKey) -> Key:
    """A key as a tuple of strings.

    Examples:
        >>> as_tuple("a"), as_tuple(("next", "reward"))
        (('a',), ('next', 'reward'))
    """
    key = unravel_key(key)
    return (key,) if isinstance(key, str) else tuple(key)


def key_topic(key: NestedKey, role: str) -> str:
    """The topic of an entry: ``/observation/<key>`` or ``/<key without "next">``.

    Examples:
        >>> key_topic("pixels", "observation"), key_topic(("next", "reward"), "step")
        ('/observation/pixels', '/reward')
    """
    parts = as_tuple(key)
    if role == STEP and parts[0] == "next" and len(parts) > 1:
        parts = parts[1:]
    prefix = ("observation",) if role == OBSERVATION else ()
    return "/" + "/".join(prefix + parts)


@dataclass
class Stream:
    """One topic: the entries it logs (one, or several for a ``TensorMap``) and its role."""

    topic: str
    role: str
    keys: tuple[Key, ...]
    names: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]
    dtypes: tuple[np.dtype, ...]
    schema: str
    channels_first: bool = False
    """Images only: the data are ``[C, H, W]`` (as image encoders read them); the message
    is ``[H, W, C]`` as ``foxglove.RawImage`` requires, and the reader transposes back."""

    def __post_init__(self) -> None:
        entries = list(zip(self.names, self.shapes, self.dtypes, strict=True))
        self._map = TensorMapEncoder(entries) if self.schema == TENSOR_MAP else None
        self._single = (
            TensorEncoder(self.shapes[0], self.dtypes[0]) if self.schema == TENSOR else None
        )
        self._image: ImageEncoder | None = None  # built at the first frames, for their frame id

    def channel_metadata(self) -> dict[str, str]:
        """Channel metadata: what the reader needs to rebuild the TensorDict entries."""
        return {
            "role": self.role,
            "keys": json.dumps([list(k) for k in self.keys]),
            "names": json.dumps(list(self.names)),
            "shapes": json.dumps([list(s) for s in self.shapes]),
            "dtypes": json.dumps([dtype_name(d) for d in self.dtypes]),
            "channels_first": json.dumps(self.channels_first),
        }

    def encode(self, values: Sequence[np.ndarray], log_time: int, frame_id: str) -> bytes:
        """Serializes one step: ``values`` holds one array per entry."""
        return self.encode_rows([np.asarray(v)[None] for v in values], [log_time], frame_id)[0]

    def encode_rows(
        self, values: Sequence[np.ndarray], log_times: Sequence[int], frame_id: str
    ) -> list[bytes]:
        """Serializes ``n`` steps: ``values`` holds one ``[n, ...]`` array per entry, and
        ``log_times`` the steps' times (ns; images carry them); one message per step."""
        try:
            if self._single is not None:
                return self._single.encode_rows(values[0])
            if self._map is not None:
                return self._map.encode_rows(list(values))
        except ValueError as err:  # another shape or dtype: say which topic
            raise ValueError(f"{self.topic}: {err}") from err
        if values[0].shape[1:] != self.shapes[0]:
            raise ValueError(
                f"{self.topic}: expected {self.shapes[0]} frames, got {values[0].shape[1:]}"
            )
        frames = values[0].transpose(0, 2, 3, 1) if self.channels_first else values[0]
        if self._image is None or self._image.frame_id != frame_id:
            self._image = ImageEncoder(frames.shape[1:], frame_id)
        return self._image.encode_rows(frames, log_times)


def _channels_first(shape: tuple[int, ...]) -> bool:
    """``[C, H, W]`` frames: few leading channels and a trailing size that is no channel count."""
    return len(shape) == 3 and shape[0] in (1, 3, 4) and shape[-1] not in (1, 3, 4)


def as_numpy(tensor: torch.Tensor) -> np.ndarray:
    """A numpy view of a tensor (copied to the CPU where needed); ``bfloat16`` as its bits
    (:data:`~gradcem_torchrl.logging.dtypes.BFLOAT16`).

    Examples:
        >>> as_numpy(torch.tensor([1.5], dtype=torch.bfloat16))["bfloat16"].tolist()
        [16320]
    """
    if tensor.dtype == torch.bfloat16:
        return tensor.view(torch.int16).numpy(force=True).view(BFLOAT16)
    return tensor.numpy(force=True)


def _entry_dtype(key: Key, value: torch.Tensor) -> np.dtype:
    """The numpy dtype ``key``'s arrays travel as, or an error naming the entry."""
    try:
        dtype = as_numpy(value.reshape(-1)[:0]).dtype
        dtype_name(dtype)
    except TypeError:
        raise TypeError(
            f"cannot log {key} of dtype {value.dtype}: supported dtypes are "
            f"{', '.join(sorted(DTYPES))}; cast it to one of them"
        ) from None
    return dtype


class StepLayout:
    """The streams of one episode, resolved once from the first data and then fixed.

    Args:
        config (RecorderConfig): the keys to record.
        data (TensorDictBase): data in TorchRL layout with ``batch_dims`` leading dimensions.
        batch_dims (int): how many leading dimensions index steps (and environments).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"obs": torch.zeros(4, 2), "action": torch.zeros(4, 1),
        ...     "next": {"obs": torch.zeros(4, 2), "reward": torch.zeros(4, 1),
        ...              "done": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
        >>> [s.topic for s in StepLayout(RecorderConfig(), td, 1).streams]
        ['/observation/obs', '/action', '/reward', '/done']
    """

    def __init__(self, config: RecorderConfig, data: TensorDictBase, batch_dims: int) -> None:
        self.config = config
        self._data, self._dims = data, batch_dims
        keys = {as_tuple(k) for k in data.keys(include_nested=True, leaves_only=True)}
        pixels = as_tuple(config.pixels_key) if config.pixels_key is not None else None
        self.streams = [
            self._stream(key_topic(k, OBSERVATION), OBSERVATION, [k], image=k == pixels)
            for k in self._obs_keys(keys, pixels)
        ]
        for key in (config.action_key, config.reward_key):
            if as_tuple(key) not in keys:
                raise KeyError(f"key {as_tuple(key)} to record is missing; have {sorted(keys)}")
            self.streams.append(self._stream(key_topic(key, STEP), STEP, [as_tuple(key)]))
        flags = [config.terminated_key, config.truncated_key, config.done_key]
        flags = [as_tuple(k) for k in flags if k is not None and as_tuple(k) in keys]
        if flags:
            self.streams.append(self._stream("/done", STEP, flags, group=True))
        if config.diagnostics_key is not None:
            root = as_tuple(config.diagnostics_key)
            found = sorted(k for k in keys if k[: len(root)] == root and len(k) > len(root))
            if found:
                topic = key_topic(root, STEP)
                self.streams.append(self._stream(topic, STEP, found, group=True, root=root))
        topics = [s.topic for s in self.streams]
        if len(set(topics)) != len(topics):
            raise ValueError(f"two recorded entries map to the same topic: {topics}")
        del self._data
        self.specs = {
            full: (shape, dtype)
            for stream in self.streams
            for key, shape, dtype in zip(stream.keys, stream.shapes, stream.dtypes, strict=True)
            for full in ((key, ("next", *key)) if stream.role == OBSERVATION else (key,))
        }
        """Every logged entry's shape and numpy dtype (keyed like :meth:`arrays`): those of
        the first data, which every later step must have."""
        self.signature = tuple(
            (s.topic, s.role, s.keys, s.names, s.shapes, s.dtypes, s.schema, s.channels_first)
            for s in self.streams
        )
        """Equal for two layouts that write the same streams (one may serve both)."""
        self.observations = [s for s in self.streams if s.role == OBSERVATION]
        """The observation streams (one message per step index ``0..T``)."""
        self.step_streams = [s for s in self.streams if s.role != OBSERVATION]
        """The other streams (one message per step ``0..T-1``)."""
        self._reads = [_read(key) for key in self.keys()]

    def keys(self) -> list[Key]:
        """Every logged entry, observations twice: at the root and under ``"next"``."""
        keys = []
        for stream in self.streams:
            for key in stream.keys:
                keys.append(key)
                if stream.role == OBSERVATION:
                    keys.append(("next", *key))
        return keys

    def _obs_keys(self, keys: set[Key], pixels: Key | None) -> list[Key]:
        config = self.config
        if config.observation_keys is not None:
            chosen = [as_tuple(k) for k in config.observation_keys]
        else:
            skip = {("collector",), ("next",)}
            if config.diagnostics_key is not None:
                skip.add(as_tuple(config.diagnostics_key))
            chosen = sorted(
                k
                for k in keys
                if ("next", *k) in keys
                and k[-1] not in _NOT_OBSERVATIONS
                and not any(k[: len(s)] == s for s in skip)
            )
        if pixels is not None and pixels in chosen and pixels not in keys:
            # Asked for by name (observation_keys), not only as pixels_key, which a run
            # without frames leaves unrecorded: missing, as any other observation asked for.
            raise KeyError(f"observation {pixels} is missing; have {sorted(keys)}")
        chosen = [k for k in chosen if k != pixels]
        if pixels is not None and pixels in keys:
            chosen.insert(0, pixels)
        for key in chosen:
            for full in (key, ("next", *key)):
                if full not in keys:
                    raise KeyError(f"observation {full} is missing; have {sorted(keys)}")
        return chosen

    def _stream(
        self,
        topic: str,
        role: str,
        keys: list[Key],
        *,
        image: bool = False,
        group: bool = False,
        root: Key = ("next",),
    ) -> Stream:
        shapes, dtypes = [], []
        for key in keys:
            value = self._data.get(key)
            shapes.append(tuple(value.shape[self._dims :]))
            dtypes.append(_entry_dtype(key, value))
        channels_first = image and _channels_first(shapes[0])
        if image and (
            dtypes[0] != np.uint8
            or len(shapes[0]) != 3
            or (shapes[0][-1] not in (1, 3, 4) and not channels_first)
        ):
            raise ValueError(
                f"pixels {keys[0]} must be uint8 [H, W, C] or [C, H, W] with C in (1, 3, 4), "
                f"got {dtypes[0]} {shapes[0]}: set pixels_key=None and list the key in "
                "observation_keys to log it as a tensor"
            )
        names = ["/".join(k[len(root) :] if k[: len(root)] == root else k) for k in keys]
        schema = RAW_IMAGE if image else TENSOR_MAP if group else TENSOR
        names = names if group else [""]
        entries = (tuple(keys), tuple(names), tuple(shapes), tuple(dtypes))
        return Stream(topic, role, *entries, schema, channels_first=channels_first)

    def arrays(
        self, data: TensorDictBase, next_data: TensorDictBase | None = None, *, where: object = ""
    ) -> dict[Key, np.ndarray]:
        """Numpy views (no copy, no mutation) of every logged entry, observations twice: at
        the root and under ``"next"``.

        Args:
            data (TensorDictBase): the steps, with their ``"next"`` entries.
            next_data (TensorDictBase, optional): the ``"next"`` entries given apart (an
                env transform's two tensordicts); ``data``'s own ``"next"`` is then unused.
            where (object): the episode file(s), for the error message of a missing entry.

        Raises:
            KeyError: an entry the episode records is missing.
        """
        # Called at every step by the per-step recorder: keys resolved once, one conversion
        # per entry (``numpy(force=True)``: detach and copy to the CPU only where needed).
        out = {}
        for key, full, inner in self._reads:
            source = data if inner is None or next_data is None else next_data
            value = source.get(full if source is data else inner, None)
            if value is None:
                raise KeyError(self._missing(key, where))
            out[key] = as_numpy(value)
        return out

    def _missing(self, key: Key, where: object) -> str:
        prefix = f"{where}: " if where else ""
        return (
            f"{prefix}the step has no {key}, which the episode records (its first step had "
            f"it); every step of an episode must hold the entries of its first: "
            f"{sorted(self.specs)}"
        )


def _read(key: Key) -> tuple[Key, NestedKey, NestedKey | None]:
    """How :meth:`StepLayout.arrays` reads ``key``: the key itself, as the cheapest
    tensordict key (a string where one suffices), and the same inside ``"next"`` (or ``None``)."""
    full = key[0] if len(key) == 1 else key
    inner = None
    if key[0] == "next" and len(key) > 1:
        inner = key[1] if len(key) == 2 else key[1:]
    return key, full, inner


def take(arrays: Mapping[Key, np.ndarray], index: int | slice | tuple) -> dict[Key, np.ndarray]:
    """Indexes every array the same way (e.g. one environment's row, a range of steps)."""
    return {k: v[index] for k, v in arrays.items()}
