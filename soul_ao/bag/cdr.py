"""Minimal CDR (little endian, XCDR1 as rmw writes it) codec for ``std_msgs/msg/Float32MultiArray``.

soul_ao's frame convention: ``layout.dim[0]`` has size 1, stride = total element count and label
``frame=<k>``; the following dims give the array shape with their labels (``modes``, ``actuators``,
...); ``data_offset`` is 0. Frame-convention messages go through the one codec of that convention,
:mod:`soul_ao.frame_messages` (equal to rclpy's bytes outside the alignment padding, far faster than
generic serializers); :func:`encode_float32_multiarray` packs any layout. Other message types are
decoded with rosbags' typestore (:func:`decode_message`).
"""

from __future__ import annotations

import struct
from typing import Any, NamedTuple, Sequence

import numpy as np

from soul_ao.errors import BagError, ShapeError
from soul_ao.frame_messages import decode_cdr, decode_frames as _decode_frames, encode_cdr

CDR_LE_HEADER = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_DIM_TAIL = struct.Struct("<II")


class Dimension(NamedTuple):
    """One ``std_msgs/msg/MultiArrayDimension``."""

    label: str
    size: int
    stride: int


class Frame(NamedTuple):
    """A decoded frame-convention message: frame index, array (float32, shaped) and dim labels."""

    frame: int
    array: np.ndarray
    labels: tuple[str, ...]


def _pack_dims(dims: Sequence[Dimension | tuple[str, int, int]]) -> bytes:
    parts = [_U32.pack(len(dims))]
    pos = 4  # payload bytes so far (alignment is relative to the payload start)
    for label, size, stride in dims:
        raw = label.encode("utf-8") + b"\x00"
        pad = (-(pos + 4 + len(raw))) % 4
        parts.append(_U32.pack(len(raw)) + raw + b"\x00" * pad + _DIM_TAIL.pack(size, stride))
        pos += 4 + len(raw) + pad + 8
    return b"".join(parts)


def encode_float32_multiarray(
    data: np.ndarray, dims: Sequence[Dimension | tuple[str, int, int]] = (), data_offset: int = 0
) -> bytes:
    """Serialize a Float32MultiArray (CDR little endian with encapsulation header).

    Args:
        data: values, cast to float32 and flattened in C order.
        dims: layout dimensions ``(label, size, stride)``.
        data_offset: ``layout.data_offset``.
    """
    flat = np.ascontiguousarray(data, dtype="<f4").ravel()
    return b"".join((CDR_LE_HEADER, _pack_dims(dims), _DIM_TAIL.pack(data_offset, flat.size), flat.tobytes()))


def encode_frame(frame: int, array: np.ndarray, labels: Sequence[str] | None = None) -> bytes:
    """Serialize ``array`` for frame ``frame`` with soul_ao's layout convention.

    The codec is :func:`soul_ao.frame_messages.encode_cdr` (one implementation of the convention);
    this adds default labels and reports layout errors as :class:`BagError`.

    Raises:
        BagError: ``frame`` is negative or the label count does not match ``array.ndim``.
        NonFiniteError: ``array`` holds NaN or infinity.
    """
    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if labels is None:
        labels = ("values",) if arr.ndim == 1 else tuple(f"dim{i}" for i in range(arr.ndim))
    try:
        return encode_cdr(frame, arr, labels)
    except ShapeError as err:
        raise BagError(f"frame {frame}: {err}") from err


def decode_float32_multiarray(buf: bytes | memoryview) -> tuple[list[Dimension], int, np.ndarray]:
    """Parse a Float32MultiArray CDR buffer into (dims, data_offset, float32 data view).

    Raises:
        BagError: the buffer is truncated or not little-endian CDR.
    """
    mv = memoryview(buf)
    try:
        if bytes(mv[:2]) != b"\x00\x01":
            raise BagError(f"not a little-endian CDR buffer (header {bytes(mv[:4]).hex()})")
        pos = 4
        (ndim,) = _U32.unpack_from(mv, pos)
        pos += 4
        dims: list[Dimension] = []
        for _ in range(ndim):
            (slen,) = _U32.unpack_from(mv, pos)
            pos += 4
            label = bytes(mv[pos : pos + slen - 1]).decode("utf-8")
            pos += slen
            pos += (-(pos - 4)) % 4
            size, stride = struct.unpack_from("<II", mv, pos)
            pos += 8
            dims.append(Dimension(label, size, stride))
        data_offset, count = struct.unpack_from("<II", mv, pos)
        pos += 8
        if pos + 4 * count > len(mv):
            raise BagError(f"truncated Float32MultiArray: {count} floats announced, {len(mv) - pos} bytes left")
        data = np.frombuffer(mv, dtype="<f4", count=count, offset=pos)
    except struct.error as err:
        raise BagError(f"truncated Float32MultiArray buffer ({len(mv)} bytes): {err}") from err
    return dims, data_offset, data


def decode_frame(buf: bytes | memoryview) -> Frame:
    """Decode a frame-convention Float32MultiArray into (frame, shaped float32 array, labels).

    Raises:
        BagError: the bytes are truncated or the layout breaks the convention (dim[0] ``frame=<k>``).
    """
    try:
        frame, array, labels = decode_cdr(buf)
    except ShapeError as err:
        raise BagError(str(err)) from err
    return Frame(frame, array, labels)


def decode_frames(buf: bytes | memoryview) -> Frame:
    """Decode a frame-convention Float32MultiArray holding one frame or a telemetry batch into (first
    frame, float32 array with a leading frame axis ``(n_frames, *shape)``, labels after the frame axis).

    Raises:
        BagError: the bytes are truncated or the layout breaks the convention.
    """
    try:
        frame, array, labels = _decode_frames(buf)
    except ShapeError as err:
        raise BagError(str(err)) from err
    return Frame(frame, array, labels)


def decode_message(buf: bytes, type_name: str) -> Any:
    """Decode any CDR message whose type rosbags' ROS 2 Kilted typestore knows."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_KILTED)
    try:
        return store.deserialize_cdr(buf, type_name)
    except Exception as err:  # rosbags raises several types for bad buffers or unknown types
        raise BagError(f"cannot decode a {type_name} message: {err}") from err
