"""The message schemas of the episode logs, built at run time from ``FileDescriptorProto``s.

Two protobuf schemas, each stored in the MCAP file as a self-contained ``FileDescriptorSet``
(dependencies included), so that any MCAP reader decodes the messages without this package:

* ``foxglove.RawImage``: camera frames, ``rgb8`` (or ``mono8`` / ``rgba8``), exactly as Foxglove
  defines it, so Foxglove shows the pixels topic as video.
* ``gradcem_torchrl.logging.Tensor``: any array, bit-exact: ``name`` (empty, or the entry's
  name inside a ``TensorMap``), ``shape`` (repeated uint32), ``dtype`` (a numpy name:
  ``float32``, ``int64``, ``bool``, ..., or ``bfloat16``) and ``data`` (the elements in C
  order, little-endian; ``bfloat16``: their 16 bits, as torch stores them).
* ``gradcem_torchrl.logging.TensorMap``: several named ``Tensor``s logged together (the done
  flags, the planner diagnostics), in one message per step.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

from gradcem_torchrl.logging.dtypes import BFLOAT16, DTYPES, check_dtype, dtype_name, numpy_dtype

__all__ = [
    "BFLOAT16",
    "DTYPES",
    "RAW_IMAGE",
    "TENSOR",
    "TENSOR_MAP",
    "ImageEncoder",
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


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _flat_bytes(array: np.ndarray) -> np.ndarray:
    """The bytes of a C-contiguous array as a flat ``uint8`` view (no copy)."""
    return array.reshape(-1).view(np.uint8)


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
        self.dtype_name = dtype_name(self.dtype)
        self.name = name
        self._prefix = Tensor(
            name=name, shape=self.shape, dtype=self.dtype_name
        ).SerializeToString()
        self.nbytes = int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize
        """The data bytes of one array."""
        self.header = self._prefix + (b"\x22" + _varint(self.nbytes) if self.nbytes else b"")
        """Every message's bytes before the data: the fixed fields and the data's framing."""

    def encode(self, array: np.ndarray) -> bytes:
        """Serializes one array of the encoder's shape and dtype."""
        if array.shape != self.shape:
            raise ValueError(
                f"{self.name or 'tensor'}: expected an array of shape {self.shape}, got "
                f"{array.shape}"
            )
        check_dtype(array, self.dtype, self.name)
        return self.header + np.ascontiguousarray(array, dtype=self.dtype).tobytes()

    def encode_rows(self, rows: np.ndarray) -> list[bytes]:
        """Serializes each row of ``rows`` (``[n, *shape]``): the messages of
        :meth:`encode` of every row, converted to bytes once for all of them."""
        return [self.header + data for data in self.row_data(rows)]

    def row_data(self, rows: np.ndarray) -> list[memoryview]:
        """The data bytes of each row of ``rows`` (``[n, *shape]``), as views of one copy."""
        if rows.shape[1:] != self.shape:
            raise ValueError(
                f"{self.name or 'tensor'}: expected rows of shape {self.shape}, got "
                f"{rows.shape[1:]}"
            )
        check_dtype(rows, self.dtype, self.name)
        data = memoryview(_flat_bytes(np.ascontiguousarray(rows, dtype=self.dtype)))
        size = self.nbytes
        return [data[i * size : (i + 1) * size] for i in range(rows.shape[0])]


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
        # Each entry's framing (field 1, its length) and its Tensor header: fixed sizes.
        self._headers = [
            b"\x0a" + _varint(len(e.header) + e.nbytes) + e.header for e in self.encoders
        ]

    def encode(self, arrays: list[np.ndarray]) -> bytes:
        """Serializes one step: one array per entry."""
        return self.encode_rows([np.asarray(a)[None] for a in arrays])[0]

    def encode_rows(self, rows: list[np.ndarray]) -> list[bytes]:
        """Serializes ``n`` steps: one ``[n, *shape]`` array per entry; one message per row."""
        if len(rows) != len(self.encoders):
            raise ValueError(f"expected {len(self.encoders)} entries, got {len(rows)}")
        columns = [e.row_data(r) for e, r in zip(self.encoders, rows, strict=True)]
        headers = self._headers
        return [
            b"".join([part for pair in zip(headers, row, strict=True) for part in pair])
            for row in zip(*columns, strict=True)
        ]


class ImageEncoder:
    """Encodes ``[H, W, C]`` uint8 frames of one shape as ``foxglove.RawImage``, fast.

    The bytes are those of ``RawImage(...).SerializeToString()`` (fields in number order:
    timestamp, width, height, encoding, step, data, frame_id): only the timestamp and the
    pixels change between messages; the rest is serialized once.

    Args:
        shape (tuple of int): ``(H, W, C)``, ``C`` = 1 (``mono8``), 3 (``rgb8``) or 4
            (``rgba8``).
        frame_id (str): the coordinate frame Foxglove shows.

    Examples:
        >>> enc = ImageEncoder((4, 5, 3))
        >>> frames = np.zeros((2, 4, 5, 3), np.uint8)
        >>> [decode_image(data).shape for data in enc.encode_rows(frames, [0, 10**9])]
        [(4, 5, 3), (4, 5, 3)]
    """

    def __init__(self, shape: tuple[int, ...], frame_id: str = "camera") -> None:
        height, width, channels = _image_shape(tuple(shape), np.dtype(np.uint8))
        self.shape = (height, width, channels)
        self.frame_id = frame_id
        encoding = {c: e for e, c in IMAGE_CHANNELS.items()}[channels]
        size = height * width * channels
        self._middle = RawImage(
            width=width, height=height, encoding=encoding, step=width * channels
        ).SerializeToString() + (b"\x32" + _varint(size) if size else b"")
        self._tail = RawImage(frame_id=frame_id).SerializeToString()
        self._size = size

    def encode_rows(self, frames: np.ndarray, log_times: Sequence[int]) -> list[bytes]:
        """Serializes ``frames`` (``[n, H, W, C]``), stamped with ``log_times`` (ns)."""
        if frames.dtype != np.uint8 or frames.shape[1:] != self.shape:
            raise ValueError(
                f"expected uint8 frames [n, {', '.join(map(str, self.shape))}], got "
                f"{frames.dtype} {list(frames.shape)}"
            )
        if len(log_times) != len(frames):
            raise ValueError(f"{len(frames)} frames but {len(log_times)} times")
        data = memoryview(_flat_bytes(np.ascontiguousarray(frames)))
        size, middle, tail = self._size, self._middle, self._tail
        out = []
        for i, log_time in enumerate(log_times):
            seconds, nanos = divmod(int(log_time), 10**9)
            stamp = Timestamp(seconds=seconds, nanos=nanos).SerializeToString()
            parts = (b"\x0a", _varint(len(stamp)), stamp, middle, data[i * size : (i + 1) * size])
            out.append(b"".join((*parts, tail)))
        return out


def encode_tensor(array: np.ndarray) -> bytes:
    """Serializes an array as a ``gradcem_torchrl.logging.Tensor`` message.

    Examples:
        >>> decode_tensor(encode_tensor(np.arange(6, dtype=np.int64).reshape(2, 3))).shape
        (2, 3)
    """
    return TensorEncoder(array.shape, array.dtype).encode(array)


def decode_tensor(data: bytes) -> np.ndarray:
    """Parses a ``Tensor`` message into a read-only numpy array (bit-exact; ``bfloat16``
    ones as :data:`BFLOAT16`, their bits)."""
    message = Tensor.FromString(data)
    dtype = numpy_dtype(message.dtype)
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
    encoder = ImageEncoder(_image_shape(frame.shape, frame.dtype), frame_id)
    return encoder.encode_rows(np.asarray(frame)[None], [log_time])[0]


def _image_shape(shape: tuple[int, ...], dtype: np.dtype) -> tuple[int, int, int]:
    """``(H, W, C)`` of frames of this shape and dtype, or a clear error."""
    if dtype != np.uint8 or len(shape) != 3 or shape[-1] not in (1, 3, 4):
        raise ValueError(
            f"pixels must be uint8 [H, W, C] with C in (1, 3, 4), got {dtype} "
            f"{tuple(shape)}; log other arrays as observations (Tensor messages)"
        )
    return int(shape[0]), int(shape[1]), int(shape[2])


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
