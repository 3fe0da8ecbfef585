"""The topic convention of soul_ao: std_msgs/Float32MultiArray that carries its loop frame number.

Every message on a soul_ao topic is a ``std_msgs/msg/Float32MultiArray`` laid out as:

- ``layout.dim[0]``: ``label = "frame=<k>"`` (k the loop frame, a non-negative integer),
  ``size = n``, ``stride`` = total number of elements: the message holds the ``n`` consecutive
  frames ``k .. k + n - 1``. A loop (hot-path) topic carries one frame per message (``n = 1``);
  a telemetry topic carries batches (``n`` up to ``telemetry.batch_frames``) so that the per-message
  cost of the middleware is paid once per batch, not once per frame;
- ``layout.dim[1:]``: the array's shape, one dimension per axis, labelled by what it counts
  (``rows``/``columns`` of a camera frame, ``modes``, ``actuators``, ``slopes``, ``pixels``), with
  the standard strides (``stride[i]`` = product of the sizes from ``i`` on);
- ``layout.data_offset = 0``, ``data`` = the float32 values in row-major (C) order.

A standard consumer (``ros2 topic echo``, plotjuggler, rosbags) sees a valid (n, *shape) array; a
soul_ao consumer reads the first frame number from the first label and can tell a missing, repeated
or out-of-order frame (:class:`FrameTracker`). :func:`parse_array_message` / :func:`decode_cdr` read
one frame and refuse a batch; :func:`parse_frames` / :func:`decode_frames` read either, always with a
leading frame axis.

:func:`encode_cdr` / :func:`decode_cdr` pack and unpack the same message as CDR bytes without rclpy
(what a raw subscription delivers and what a bag stores). The bytes equal rclpy's serialization
except in the alignment padding after each label, which CDR leaves unspecified (Fast CDR leaves
whatever was in its buffer there; this codec writes zeros).
"""

from __future__ import annotations

import array as _array
import enum
import math
import re
import struct
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from soul_ao.errors import NonFiniteError, ShapeError

if TYPE_CHECKING:  # the codec and the tracker work without ROS; only make_array_message needs it
    from std_msgs.msg import Float32MultiArray

try:
    from std_msgs.msg import Float32MultiArray as _Float32MultiArray
    from std_msgs.msg import MultiArrayDimension as _MultiArrayDimension
except ImportError:  # pragma: no cover - exercised only where ROS is absent
    _Float32MultiArray = None
    _MultiArrayDimension = None

#: ROS type name of every soul_ao topic.
MESSAGE_TYPE = "std_msgs/msg/Float32MultiArray"
#: Prefix of the label of ``layout.dim[0]``, followed by the frame number.
FRAME_LABEL_PREFIX = "frame="
_FRAME_LABEL = re.compile(r"frame=(0|[1-9][0-9]*)\Z")

#: Frames of history every array topic's writer keeps for a reader that matches late (transient-local):
#: a restarted node rejoins from them, a recorder that matched a writer late records from frame 0.
#: Counted in frames, not messages, so that what a late viewer (``ros2 topic echo --once``) gets
#: first is at most this many frames old on every topic: loop topics, telemetry batches and images.
HISTORY_FRAMES = 100


def history_depth(frames_per_message: int) -> int:
    """Messages a writer keeps to hold :data:`HISTORY_FRAMES` frames, when each message holds (a batch)
    or stands for (an image every N frames) ``frames_per_message`` frames."""
    return max(1, -(-HISTORY_FRAMES // max(int(frames_per_message), 1)))


#: CDR encapsulation headers (representation id, options): little- and big-endian plain CDR.
CDR_LE_HEADER = b"\x00\x01\x00\x00"
CDR_BE_HEADER = b"\x00\x00\x00\x00"


def _where(topic: str, frame: int | None = None) -> str:
    """Prefix for error messages naming topic and frame."""
    name = f"topic '{topic}'" if topic else "message"
    return f"{name} frame {frame}" if frame is not None else name


def _check_frame(frame: Any) -> int:
    """``frame`` as a non-negative int, or ShapeError."""
    if isinstance(frame, (bool, np.bool_)) or not isinstance(frame, (int, np.integer)) or frame < 0:
        raise ShapeError(f"frame must be a non-negative integer, got {frame!r}")
    return int(frame)


def _check_labels(labels: Sequence[str], ndim: int) -> tuple[str, ...]:
    """One non-empty label per array axis, none looking like a frame label."""
    if isinstance(labels, str):
        raise ShapeError(f"labels must be a sequence of strings, got the string {labels!r}")
    labels = tuple(labels)
    if len(labels) != ndim:
        raise ShapeError(f"{ndim}-D array needs {ndim} dimension labels, got {len(labels)}: {labels}")
    for label in labels:
        if not isinstance(label, str) or not label or "\x00" in label:
            raise ShapeError(f"dimension label must be a non-empty string without NUL, got {label!r}")
        if label.startswith(FRAME_LABEL_PREFIX):
            raise ShapeError(f"dimension label {label!r} is reserved for the frame dimension")
    return labels


def _as_float32(array: Any, *, check_finite: bool) -> np.ndarray:
    """``array`` as a C-contiguous float32 ndarray; NonFiniteError for NaN/inf when asked."""
    values = np.ascontiguousarray(array, dtype=np.float32)
    if check_finite and not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values.ravel()))[0])
        raise NonFiniteError(f"array to publish has non-finite value {values.ravel()[bad]} at flat index {bad}")
    return values


def _strides(shape: tuple[int, ...]) -> list[int]:
    """Standard MultiArrayLayout strides of (1, *shape): product of the sizes from each axis on."""
    strides = [1] * (len(shape) + 1)
    total = 1
    for i in range(len(shape) - 1, -1, -1):
        total *= shape[i]
        strides[i + 1] = total
    strides[0] = total
    return strides


def frame_label(frame: int) -> str:
    """The label of ``layout.dim[0]`` for loop frame ``frame`` (``"frame=<k>"``)."""
    return f"{FRAME_LABEL_PREFIX}{_check_frame(frame)}"


def _frame_layout(frame: Any, values: np.ndarray, labels: Sequence[str], batch: bool) -> list[tuple[str, int, int]]:
    """``(label, size, stride)`` of every layout dimension, the frame dimension first."""
    frame = _check_frame(frame)
    if batch:
        if values.ndim < 1 or values.shape[0] < 1:
            raise ShapeError(f"a batch needs a leading frame axis of at least one frame, got shape {values.shape}")
        n_frames, shape = int(values.shape[0]), values.shape[1:]
    else:
        n_frames, shape = 1, values.shape
    labels = _check_labels(labels, len(shape))
    strides = _strides(shape)
    return [(f"{FRAME_LABEL_PREFIX}{frame}", n_frames, n_frames * strides[0]), *zip(labels, shape, strides[1:])]


def make_array_message(
    frame: int, array: np.ndarray, labels: Sequence[str], *, check_finite: bool = True, batch: bool = False
) -> Float32MultiArray:
    """A Float32MultiArray for loop frame ``frame`` holding ``array`` (any shape), axes ``labels``.

    Data are filled through ``array.array('f', bytes)``: ~100x faster than assigning a numpy
    array or a list, whose elements rclpy checks one by one.

    Args:
        frame: loop frame number, >= 0.
        array: values (cast to float32, row-major).
        labels: one label per axis of one frame (``("rows", "columns")``, ``("modes",)``).
        check_finite: refuse NaN/inf (default), so a bad value never leaves its producer.
        batch: ``array``'s first axis is frames ``frame, frame + 1, ...`` (a telemetry batch).

    Raises:
        ShapeError: bad frame number or labels. NonFiniteError: NaN or inf in ``array``.
    """
    if _Float32MultiArray is None:
        raise ImportError("std_msgs is not importable: install the ROS 2 wheels (requirements-ros.txt)")
    values = _as_float32(array, check_finite=check_finite)
    dims = [_MultiArrayDimension(label=label, size=size, stride=stride)
            for label, size, stride in _frame_layout(frame, values, labels, batch)]
    msg = _Float32MultiArray()
    msg.layout.dim = dims
    msg.layout.data_offset = 0
    msg.data = _array.array("f", values.tobytes())
    return msg


def _check_layout(
    labels: Sequence[str],
    sizes: Sequence[int],
    strides: Sequence[int],
    data_offset: int,
    n_data: int,
    *,
    topic: str,
    expected_shape: tuple[int, ...] | None,
    expected_labels: Sequence[str] | None,
) -> tuple[int, int, tuple[int, ...]]:
    """Validate a decoded layout against the convention; return (first frame, frame count, shape of one
    frame) or raise ShapeError."""
    if not labels:
        raise ShapeError(f"{_where(topic)}: empty layout, no frame dimension")
    match = _FRAME_LABEL.match(labels[0])
    if match is None:
        raise ShapeError(f"{_where(topic)}: layout.dim[0] label {labels[0]!r} is not 'frame=<k>'")
    frame = int(match.group(1))
    where = _where(topic, frame)
    n_frames = int(sizes[0])
    if n_frames < 1:
        raise ShapeError(f"{where}: frame dimension has size {n_frames}, expected at least 1")
    shape = tuple(int(s) for s in sizes[1:])
    if data_offset != 0:
        raise ShapeError(f"{where}: layout.data_offset is {data_offset}, expected 0")
    total = n_frames * (int(np.prod(shape, dtype=np.int64)) if shape else 1)
    if total != n_data:
        raise ShapeError(f"{where}: layout {n_frames} x {shape} holds {total} values but data has {n_data}")
    expected_strides = _strides(shape)
    expected_strides[0] *= n_frames
    if list(strides) != expected_strides:
        raise ShapeError(f"{where}: layout strides {list(strides)} are not row-major {expected_strides}")
    if expected_shape is not None and shape != tuple(expected_shape):
        raise ShapeError(f"{where}: expected shape {tuple(expected_shape)}, got {shape}")
    if expected_labels is not None and tuple(labels[1:]) != tuple(expected_labels):
        raise ShapeError(f"{where}: expected labels {tuple(expected_labels)}, got {tuple(labels[1:])}")
    return frame, n_frames, shape


def _single(frame: int, n_frames: int, topic: str) -> None:
    """ShapeError when a message expected to hold one frame holds a batch."""
    if n_frames != 1:
        raise ShapeError(f"{_where(topic, frame)}: a batch of {n_frames} frames where one frame was expected "
                         "(read batches with parse_frames / decode_frames)")


def _check_finite(values: np.ndarray, where: str) -> None:
    """NonFiniteError naming ``where`` and the first bad index when ``values`` holds NaN/inf."""
    if not np.isfinite(values).all():
        flat = values.ravel()
        bad = int(np.flatnonzero(~np.isfinite(flat))[0])
        raise NonFiniteError(f"{where}: non-finite value {flat[bad]} at flat index {bad}")


def parse_array_message(
    msg: Any,
    *,
    expected_shape: tuple[int, ...] | None = None,
    expected_labels: Sequence[str] | None = None,
    topic: str = "",
) -> tuple[int, np.ndarray]:
    """Frame number and float32 array (shaped by the layout) of a one-frame soul_ao Float32MultiArray.

    The array is a view on ``msg.data`` (no copy): copy it to keep it past the message's life.
    Same arguments and errors as :func:`parse_frames`; a batch of several frames is a ShapeError.
    """
    frame, values = parse_frames(msg, expected_shape=expected_shape, expected_labels=expected_labels, topic=topic,
                                 single=True)
    return frame, values[0]


def parse_frames(
    msg: Any,
    *,
    expected_shape: tuple[int, ...] | None = None,
    expected_labels: Sequence[str] | None = None,
    topic: str = "",
    single: bool = False,
) -> tuple[int, np.ndarray]:
    """First frame number and float32 array ``(n_frames, *shape)`` of a soul_ao Float32MultiArray
    (one frame or a batch).

    The array is a view on ``msg.data`` (no copy): copy it to keep it past the message's life.

    Args:
        msg: a std_msgs/msg/Float32MultiArray.
        expected_shape: required shape of the array (without the frame dimension), or None.
        expected_labels: required axis labels, or None.
        topic: topic name used in error messages.
        single: refuse a batch of more than one frame.

    Raises:
        ShapeError: missing/bad frame label, wrong size, shape, strides or labels.
        NonFiniteError: NaN or inf in the data.
    """
    dims = msg.layout.dim
    labels = [d.label for d in dims]
    sizes = [d.size for d in dims]
    strides = [d.stride for d in dims]
    data = msg.data
    try:
        values = np.frombuffer(data, dtype=np.float32)
    except (TypeError, ValueError):  # a list or another sequence: slow, but correct
        values = np.asarray(data, dtype=np.float32)
    frame, n_frames, shape = _check_layout(
        labels,
        sizes,
        strides,
        msg.layout.data_offset,
        values.size,
        topic=topic,
        expected_shape=expected_shape,
        expected_labels=expected_labels,
    )
    if single:
        _single(frame, n_frames, topic)
    values = values.reshape((n_frames, *shape))
    _check_finite(values, _where(topic, frame))
    return frame, values


def _pad4(n: int) -> int:
    """Bytes of padding that bring ``n`` to a multiple of 4 (CDR alignment of uint32/float32)."""
    return -n % 4


def encode_cdr(frame: int, array: np.ndarray, labels: Sequence[str], *, check_finite: bool = True,
               batch: bool = False) -> bytes:
    """CDR (little-endian) serialization of :func:`make_array_message` ``(frame, array, labels, batch=...)``.

    Layout: encapsulation ``00 01 00 00``; uint32 number of dims; per dim a CDR string (uint32
    length including the NUL, the bytes, NUL, zero padding to 4) then uint32 size, uint32 stride;
    uint32 data_offset (0); uint32 number of floats; the float32 values. All alignment is 4 bytes
    relative to the end of the encapsulation header, which is itself 4 bytes long.

    Raises:
        ShapeError: bad frame number or labels. NonFiniteError: NaN or inf in ``array``.
    """
    values = _as_float32(array, check_finite=check_finite)
    dims = _frame_layout(frame, values, labels, batch)
    parts = [CDR_LE_HEADER, struct.pack("<I", len(dims))]
    for label, size, stride in dims:
        raw = label.encode("utf-8") + b"\x00"
        parts.append(struct.pack("<I", len(raw)))
        parts.append(raw + b"\x00" * _pad4(len(raw)))
        parts.append(struct.pack("<II", size, stride))
    parts.append(struct.pack("<II", 0, values.size))
    parts.append(values.astype("<f4", copy=False).tobytes())
    return b"".join(parts)


def decode_cdr(
    data: bytes | bytearray | memoryview, *, topic: str = "", check_finite: bool = False
) -> tuple[int, np.ndarray, tuple[str, ...]]:
    """Frame, array and axis labels from the CDR bytes of a one-frame soul_ao Float32MultiArray.

    Same arguments and errors as :func:`decode_frames`; a batch of several frames is a ShapeError.
    """
    frame, values, labels = decode_frames(data, topic=topic, check_finite=check_finite, single=True)
    return frame, values[0], labels


def decode_frames(
    data: bytes | bytearray | memoryview, *, topic: str = "", check_finite: bool = False,
    expected_shape: tuple[int, ...] | None = None, single: bool = False,
) -> tuple[int, np.ndarray, tuple[str, ...]]:
    """First frame, array ``(n_frames, *shape)`` and axis labels (after the frame axis) from the CDR
    bytes of a soul_ao Float32MultiArray (one frame or a batch).

    Accepts little- and big-endian CDR (as rclpy or a bag delivers it). The array is a read-only
    float32 view on ``data`` when the bytes are little-endian.

    Args:
        data: serialized message, encapsulation header included.
        topic: topic name used in error messages.
        check_finite: also refuse NaN/inf (off by default: a recorder keeps what was sent).
        expected_shape: required shape of one frame, or None.
        single: refuse a batch of more than one frame.

    Raises:
        ShapeError: truncated or malformed bytes, or a layout that breaks the convention.
        NonFiniteError: NaN or inf in the data, when ``check_finite``.
    """
    buf = memoryview(data).cast("B")
    header = bytes(buf[:4])
    if header[:2] == CDR_LE_HEADER[:2]:
        order = "<"
    elif header[:2] == CDR_BE_HEADER[:2]:
        order = ">"
    else:
        raise ShapeError(f"{_where(topic)}: not plain CDR (encapsulation header {header.hex(' ')})")
    body = buf[4:]
    u32 = struct.Struct(order + "I")
    pos = 0

    def read_u32() -> int:
        nonlocal pos
        if pos + 4 > len(body):
            raise ShapeError(f"{_where(topic)}: CDR truncated at byte {pos + 4} of {len(body) + 4}")
        (value,) = u32.unpack_from(body, pos)
        pos += 4
        return value

    n_dims = read_u32()
    if n_dims * 12 > len(body):
        raise ShapeError(f"{_where(topic)}: CDR truncated: {n_dims} dimensions cannot fit in {len(body) + 4} bytes")
    labels: list[str] = []
    sizes: list[int] = []
    strides: list[int] = []
    for _ in range(n_dims):
        length = read_u32()
        if length == 0 or pos + length > len(body) or body[pos + length - 1] != 0:
            raise ShapeError(f"{_where(topic)}: bad CDR string of length {length} at byte {pos}")
        labels.append(bytes(body[pos : pos + length - 1]).decode("utf-8", errors="replace"))
        pos += length + _pad4(length)
        sizes.append(read_u32())
        strides.append(read_u32())
    data_offset = read_u32()
    n_data = read_u32()
    if pos + 4 * n_data > len(body):
        raise ShapeError(f"{_where(topic)}: CDR holds fewer than the {n_data} floats it announces")
    frame, n_frames, shape = _check_layout(
        labels, sizes, strides, data_offset, n_data, topic=topic, expected_shape=expected_shape, expected_labels=None
    )
    if single:
        _single(frame, n_frames, topic)
    values = np.frombuffer(body, dtype=order + "f4", count=n_data, offset=pos)
    if order == ">":
        values = values.astype(np.float32)
    values = values.reshape((n_frames, *shape))
    if check_finite:
        _check_finite(values, _where(topic, frame))
    return frame, values, tuple(labels[1:])


def check_frame_array(values: np.ndarray, *, topic: str, frame: int, expected_shape: tuple[int, ...] | None = None,
                      check_finite: bool = False) -> None:
    """The checks :func:`decode_frames` makes, for one frame handed over without serialisation
    (intra-process delivery, :mod:`soul_ao.nodes.intra_process`).

    Raises:
        ShapeError: not float32, or not of ``expected_shape``.
        NonFiniteError: NaN or inf in ``values``, when ``check_finite``.
    """
    where = _where(topic, frame)
    if values.dtype != np.float32:
        raise ShapeError(f"{where}: expected float32 values, got {values.dtype}")
    if expected_shape is not None and values.shape != tuple(expected_shape):
        raise ShapeError(f"{where}: expected shape {tuple(expected_shape)}, got {values.shape}")
    if check_finite:
        _check_finite(values, where)


def message_frame(msg: Any) -> int | None:
    """The frame number of a message, or None when its first label is not ``frame=<k>`` (cheap)."""
    dims = msg.layout.dim
    if not dims:
        return None
    match = _FRAME_LABEL.match(dims[0].label)
    return int(match.group(1)) if match else None


class FrameStatus(enum.Enum):
    """What one observed frame number says about the stream (see :meth:`FrameTracker.observe`)."""

    FIRST = "first"  #: the first frame seen
    IN_ORDER = "in_order"  #: exactly the frame after the newest one
    AFTER_GAP = "after_gap"  #: newer than expected: the frames in between are missing (so far)
    LATE = "late"  #: an older frame that was missing arrives after newer ones (out of order)
    REPEATED = "repeated"  #: a frame already seen (or older than the first one seen, so unknown)


class FrameTracker:
    """Follows the frame numbers seen on one topic and counts missing, repeated, out-of-order frames.

    ``missing`` is the number of frames skipped and not (yet) received; a skipped frame that arrives
    later counts as ``out_of_order`` and leaves ``missing``. Gaps are remembered for the last
    ``window`` frames only; an older frame than that is counted as repeated.

    A topic published every ``N`` frames (the decimated images) is followed in steps of ``N``: with
    ``infer_step`` the step is the distance between the first two frames seen, and shrinks to the
    greatest common divisor of the distances when a frame falls between two steps.
    """

    def __init__(self, topic: str = "", *, window: int = 100_000, infer_step: bool = False) -> None:
        self.topic = topic
        self.window = int(window)
        self.infer_step = infer_step
        self.reset()

    def reset(self) -> None:
        """Forget all frames (e.g. after a deliberate loop restart)."""
        self.first_frame: int | None = None
        self.last_frame: int | None = None  #: newest frame seen
        self.received = 0
        self.missing = 0
        self.repeated = 0
        self.out_of_order = 0
        self.step = None if self.infer_step else 1  #: frames between two published frames
        self._gaps: set[int] = set()

    def observe(self, frame: int) -> FrameStatus:
        """Record ``frame`` and say whether it is in order, after a gap, late or repeated."""
        frame = _check_frame(frame)
        self.received += 1
        if self.last_frame is None:
            self.first_frame = self.last_frame = frame
            return FrameStatus.FIRST
        if frame > self.last_frame:
            self.step = frame - self.last_frame if self.step is None else math.gcd(self.step, frame - self.last_frame)
        if frame == self.last_frame + self.step:
            self.last_frame = frame
            self._forget_old()
            return FrameStatus.IN_ORDER
        if frame > self.last_frame:
            skipped = range(self.last_frame + self.step, frame, self.step)
            self.missing += len(skipped)
            self._gaps.update(skipped[-self.window :])
            self.last_frame = frame
            self._forget_old()
            return FrameStatus.AFTER_GAP
        if frame in self._gaps:
            self._gaps.discard(frame)
            self.missing -= 1
            self.out_of_order += 1
            return FrameStatus.LATE
        self.repeated += 1
        return FrameStatus.REPEATED

    def _forget_old(self) -> None:
        """Drop remembered gaps older than the window (they stay counted as missing)."""
        if self._gaps and self.last_frame is not None and len(self._gaps) > self.window:
            limit = self.last_frame - self.window
            self._gaps = {f for f in self._gaps if f > limit}

    def missing_frames(self) -> list[int]:
        """The skipped frames not received so far (within the window), oldest first."""
        return sorted(self._gaps)

    def summary(self) -> str:
        """One line for a log: received, missing, repeated and out-of-order counts."""
        return (
            f"{_where(self.topic)}: received {self.received}, missing {self.missing}, "
            f"repeated {self.repeated}, out of order {self.out_of_order}, last frame {self.last_frame}"
        )
