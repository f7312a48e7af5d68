"""The message schemas of the episode logs, built at run time from ``FileDescriptorProto``s.

Two protobuf schemas, each stored in the MCAP file as a self-contained ``FileDescriptorSet``
(dependencies included), so that any MCAP reader decodes the messages without this package:

* ``foxglove.RawImage``: camera frames, ``rgb8`` (or ``mono8`` / ``rgba8``), exactly as Foxglove
  defines it, so Foxglove shows the pixels topic as video.
* ``gradcem_torchrl.logging.Tensor``: any array, bit-exact: ``name`` (empty, or the entry's
  name inside a ``TensorMap``), ``shape`` (repeated uint32), ``dtype`` (a numpy name:
  ``float32``, ``int64``, ``bool``, ...) and ``data`` (the elements in C order, little-endian).
* ``gradcem_torchrl.logging.TensorMap``: several named ``Tensor``s logged together (the done
  flags, the planner diagnostics), in one message per step.
"""

from __future__ import annotations

import numpy as np
import torch
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

__all__ = [
    "RAW_IMAGE",
    "TENSOR",
    "TENSOR_MAP",
    "TensorEncoder",
    "TensorMapEncoder",
    "decode_image",
    "decode_tensor",
    "encode_image",
    "encode_tensor",
    "schema_data",
]

RAW_IMAGE = "foxglove.RawImage"
TENSOR = "gradcem_torchrl.logging.Tensor"
TENSOR_MAP = "gradcem_torchrl.logging.TensorMap"
ENCODING = "protobuf"
#: image encodings of ``foxglove.RawImage`` this package writes and reads, with their channels.
IMAGE_CHANNELS = {"mono8": 1, "rgb8": 3, "rgba8": 4}
#: dtypes a ``Tensor`` message may carry (numpy names) and their torch equivalents.
DTYPES: dict[str, torch.dtype] = {
    name: getattr(torch, name)
    for name in (
        "bool",
        "uint8",
        "int8",
        "int16",
        "int32",
        "int64",
        "float16",
        "float32",
        "float64",
    )
}

_F = descriptor_pb2.FieldDescriptorProto
_TIMESTAMP_FILE = "google/protobuf/timestamp.proto"


def _field(
    name: str, number: int, kind: int, *, repeated: bool = False, type_name: str = ""
) -> descriptor_pb2.FieldDescriptorProto:
    label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
    field = _F(name=name, number=number, type=kind, label=label)
    if type_name:
        field.type_name = type_name
    return field


def _raw_image_file() -> descriptor_pb2.FileDescriptorProto:
    """``foxglove/RawImage.proto`` as Foxglove publishes it (same fields, numbers and types)."""
    message = descriptor_pb2.DescriptorProto(
        name="RawImage",
        field=[
            _field("timestamp", 1, _F.TYPE_MESSAGE, type_name=".google.protobuf.Timestamp"),
            _field("frame_id", 7, _F.TYPE_STRING),
            _field("width", 2, _F.TYPE_FIXED32),
            _field("height", 3, _F.TYPE_FIXED32),
            _field("encoding", 4, _F.TYPE_STRING),
            _field("step", 5, _F.TYPE_FIXED32),
            _field("data", 6, _F.TYPE_BYTES),
        ],
    )
    return descriptor_pb2.FileDescriptorProto(
        name="foxglove/RawImage.proto",
        package="foxglove",
        dependency=[_TIMESTAMP_FILE],
        message_type=[message],
        syntax="proto3",
    )


def _tensor_file() -> descriptor_pb2.FileDescriptorProto:
    tensor = descriptor_pb2.DescriptorProto(
        name="Tensor",
        field=[
            _field("name", 1, _F.TYPE_STRING),
            _field("shape", 2, _F.TYPE_UINT32, repeated=True),
            _field("dtype", 3, _F.TYPE_STRING),
            _field("data", 4, _F.TYPE_BYTES),
        ],
    )
    tensor_map = descriptor_pb2.DescriptorProto(
        name="TensorMap",
        field=[
            _field(
                "tensors",
                1,
                _F.TYPE_MESSAGE,
                repeated=True,
                type_name=".gradcem_torchrl.logging.Tensor",
            )
        ],
    )
    return descriptor_pb2.FileDescriptorProto(
        name="gradcem_torchrl/logging/tensor.proto",
        package="gradcem_torchrl.logging",
        message_type=[tensor, tensor_map],
        syntax="proto3",
    )


def _timestamp_file() -> descriptor_pb2.FileDescriptorProto:
    proto = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(proto)
    return proto


_FILES = {
    RAW_IMAGE: (_timestamp_file(), _raw_image_file()),
    TENSOR: (_tensor_file(),),
    TENSOR_MAP: (_tensor_file(),),
}
_POOL = descriptor_pool.DescriptorPool()
for _proto in (_timestamp_file(), _raw_image_file(), _tensor_file()):
    _POOL.Add(_proto)
RawImage = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(RAW_IMAGE))
Tensor = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(TENSOR))
TensorMap = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(TENSOR_MAP))
Timestamp = message_factory.GetMessageClass(
    _POOL.FindMessageTypeByName("google.protobuf.Timestamp")
)


def schema_data(name: str) -> bytes:
    """The serialized ``FileDescriptorSet`` of a schema, its dependencies first.

    Args:
        name (str): ``"foxglove.RawImage"``, ``"gradcem_torchrl.logging.Tensor"`` or
            ``"gradcem_torchrl.logging.TensorMap"``.

    Examples:
        >>> from google.protobuf import descriptor_pb2
        >>> fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data(RAW_IMAGE))
        >>> [f.name for f in fds.file]
        ['google/protobuf/timestamp.proto', 'foxglove/RawImage.proto']
    """
    return descriptor_pb2.FileDescriptorSet(file=_FILES[name]).SerializeToString()


def _dtype_name(dtype: np.dtype) -> str:
    name = np.dtype(dtype).name
    if name not in DTYPES:
        raise TypeError(f"cannot log arrays of dtype {name}; supported: {sorted(DTYPES)}")
    return name


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


class TensorEncoder:
    """Encodes arrays of one fixed shape and dtype as ``Tensor`` messages, fast.

    The bytes are those of ``Tensor(name=..., shape=..., dtype=..., data=...)
    .SerializeToString()``: the name, shape and dtype fields are serialized once and only the
    data field is framed per message.

    Args:
        shape (tuple of int): the shape of every array.
        dtype (numpy dtype): their dtype.
        name (str): the entry's name (inside a ``TensorMap``), or empty.

    Examples:
        >>> enc = TensorEncoder((2,), np.float32)
        >>> data = enc.encode(np.array([1.5, -2.0], np.float32))
        >>> decode_tensor(data)
        array([ 1.5, -2. ], dtype=float32)
    """

    def __init__(self, shape: tuple[int, ...], dtype: np.dtype, name: str = "") -> None:
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype).newbyteorder("<")
        self.dtype_name = _dtype_name(self.dtype)
        self.name = name
        self._prefix = Tensor(
            name=name, shape=self.shape, dtype=self.dtype_name
        ).SerializeToString()

    def encode(self, array: np.ndarray) -> bytes:
        """Serializes one array of the encoder's shape and dtype."""
        if array.shape != self.shape:
            raise ValueError(f"expected an array of shape {self.shape}, got {array.shape}")
        data = np.ascontiguousarray(array, dtype=self.dtype).tobytes()
        if not data:
            return self._prefix
        return b"".join((self._prefix, b"\x22", _varint(len(data)), data))


class TensorMapEncoder:
    """Encodes several named arrays as one ``TensorMap`` message (see :class:`TensorEncoder`).

    Args:
        entries (list of (name, shape, dtype)): the arrays, in message order.

    Examples:
        >>> enc = TensorMapEncoder([("a", (), np.int64), ("b", (2,), np.bool_)])
        >>> data = enc.encode([np.array(3), np.array([True, False])])
        >>> [(t.name, list(t.shape), t.dtype) for t in TensorMap.FromString(data).tensors]
        [('a', [], 'int64'), ('b', [2], 'bool')]
    """

    def __init__(self, entries: list[tuple[str, tuple[int, ...], np.dtype]]) -> None:
        self.encoders = [TensorEncoder(shape, dtype, name) for name, shape, dtype in entries]

    def encode(self, arrays: list[np.ndarray]) -> bytes:
        parts = []
        for encoder, array in zip(self.encoders, arrays, strict=True):
            data = encoder.encode(array)
            parts += (b"\x0a", _varint(len(data)), data)
        return b"".join(parts)


def encode_tensor(array: np.ndarray) -> bytes:
    """Serializes an array as a ``gradcem_torchrl.logging.Tensor`` message.

    Examples:
        >>> decode_tensor(encode_tensor(np.arange(6, dtype=np.int64).reshape(2, 3))).shape
        (2, 3)
    """
    return TensorEncoder(array.shape, array.dtype).encode(array)


def decode_tensor(data: bytes) -> np.ndarray:
    """Parses a ``Tensor`` message into a read-only numpy array (bit-exact)."""
    message = Tensor.FromString(data)
    if message.dtype not in DTYPES:
        raise ValueError(f"unknown tensor dtype {message.dtype!r}")
    dtype = np.dtype(message.dtype).newbyteorder("<")
    return np.frombuffer(message.data, dtype=dtype).reshape(tuple(message.shape))


def encode_image(frame: np.ndarray, log_time: int, frame_id: str = "camera") -> bytes:
    """Serializes an ``[H, W, C]`` uint8 frame as ``foxglove.RawImage``.

    Args:
        frame (np.ndarray): ``uint8`` pixels, ``C`` = 1 (``mono8``), 3 (``rgb8``) or 4
            (``rgba8``).
        log_time (int): nanoseconds since the epoch, copied into the message's timestamp.
        frame_id (str): the coordinate frame Foxglove shows.

    Examples:
        >>> frame = np.zeros((4, 5, 3), np.uint8)
        >>> decode_image(encode_image(frame, 10**9)).shape
        (4, 5, 3)
    """
    height, width, channels = _image_shape(frame)
    encoding = {c: e for e, c in IMAGE_CHANNELS.items()}[channels]
    seconds, nanos = divmod(int(log_time), 10**9)
    return RawImage(
        timestamp=Timestamp(seconds=seconds, nanos=nanos),
        frame_id=frame_id,
        width=width,
        height=height,
        encoding=encoding,
        step=width * channels,
        data=np.ascontiguousarray(frame).tobytes(),
    ).SerializeToString()


def _image_shape(frame: np.ndarray) -> tuple[int, int, int]:
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[-1] not in (1, 3, 4):
        raise ValueError(
            f"pixels must be uint8 [H, W, C] with C in (1, 3, 4), got {frame.dtype} "
            f"{tuple(frame.shape)}; log other arrays as observations (Tensor messages)"
        )
    return frame.shape[0], frame.shape[1], frame.shape[2]


def decode_image(data: bytes) -> np.ndarray:
    """Parses a ``foxglove.RawImage`` (``mono8``, ``rgb8`` or ``rgba8``) into ``[H, W, C]``.

    Examples:
        >>> frame = np.arange(2 * 3, dtype=np.uint8).reshape(2, 3, 1)
        >>> decode_image(encode_image(frame, 0))[..., 0]
        array([[0, 1, 2],
               [3, 4, 5]], dtype=uint8)
    """
    message = RawImage.FromString(data)
    channels = IMAGE_CHANNELS.get(message.encoding)
    if channels is None:
        raise ValueError(f"unsupported RawImage encoding {message.encoding!r}")
    row = message.width * channels
    pixels = np.frombuffer(message.data, dtype=np.uint8).reshape(message.height, message.step)
    return pixels[:, :row].reshape(message.height, message.width, channels)
