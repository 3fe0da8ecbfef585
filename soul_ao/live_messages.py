"""What the live view shows, made from the loop's messages: one frame, an image, a histogram (no rclpy).

The live view (:mod:`soul_ao.nodes.live_view`) hands Foxglove one frame per topic per screen tick:

- :func:`last_frame_cdr`: the newest frame of a soul_ao Float32MultiArray as a one-frame message of
  the same type and convention (a telemetry batch of 50 frames becomes its last frame; a one-frame
  message passes as it is, bytes untouched), so that ``/soul/strehl.data[0]`` is the SR in Foxglove;
- :func:`mono8_image`: a 2-D array (OPD in nm, detector counts) scaled from its minimum to its
  maximum onto 0..255, the bytes of a ``mono8`` foxglove.RawImage (the values themselves stay on the
  Float32MultiArray channel of the same topic);
- :func:`force_histogram`: the ASM's forces [N] counted in bins over [-limit, +limit] (forces beyond
  the limit fall in the end bins and are counted apart), for a plot of force against actuators.

The messages and schemas of those channels (:func:`frame_cdr`, :func:`raw_image`,
:func:`histogram_message`, :func:`channel_schema`) are made here for both the live view and
``soul-ao bag view`` (:mod:`soul_ao.bag.view`), which writes a recorded bag's frames as the live view
serves them, into an MCAP that opens in the same Foxglove layout.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from soul_ao.errors import ShapeError
from soul_ao.frame_messages import decode_frames, encode_cdr

#: rosbag2/ROS type name of every array topic of the loop.
FLOAT32_MULTI_ARRAY = "std_msgs/msg/Float32MultiArray"
#: The Foxglove channels made of a topic ``<t>``: ``<t>/image`` (2-D arrays), ``actuator_forces/histogram``.
IMAGE_SUFFIX = "/image"
HISTOGRAM_SUFFIX = "/histogram"
FORCES_TOPIC = "actuator_forces"
#: Topics shown by default (live and in ``soul-ao bag view``): the telemetry (batched) and the decimated
#: images, which only observers read.
DEFAULT_TOPICS = ("strehl", "residual_modes", "modal_command", "modal_measurement", FORCES_TOPIC,
                  "mirror_opd", "wfs_frame")
#: Bins of the force histogram over [-limit, +limit].
DEFAULT_HISTOGRAM_BINS = 41

HISTOGRAM_SCHEMA = {
    "type": "object",
    "title": "soul_ao.ForceHistogram",
    "properties": {
        "frame": {"type": "integer", "description": "loop frame of the forces"},
        "force_n": {"type": "array", "items": {"type": "number"}, "description": "bin centres [N]"},
        "actuators": {"type": "array", "items": {"type": "integer"}, "description": "actuators per bin"},
        "limit_n": {"type": "number", "description": "the ASM's force limit [N]: the histogram's range"},
        "beyond_limit": {"type": "integer", "description": "actuators with |force| above the limit"},
        "rms_n": {"type": "number", "description": "rms force over the actuators [N]"},
    },
}
JSON_OBJECT_SCHEMA = {"type": "object"}


def last_frame_cdr(data: bytes, *, topic: str = "") -> tuple[int, np.ndarray, tuple[str, ...], bytes]:
    """(frame, array, axis labels, CDR bytes of a one-frame message) of the newest frame in ``data``.

    Raises:
        ShapeError: ``data`` is not a soul_ao Float32MultiArray (see :func:`decode_frames`).
    """
    first, values, labels = decode_frames(data, topic=topic)
    frame = first + len(values) - 1
    if len(values) == 1:
        return frame, values[0], labels, bytes(data)
    return frame, values[-1], labels, frame_cdr(frame, values[-1], labels)


def frame_cdr(frame: int, values: np.ndarray, labels: tuple[str, ...]) -> bytes:
    """CDR bytes of the one-frame soul_ao Float32MultiArray of ``frame`` (one frame of a batch)."""
    return encode_cdr(frame, values, labels, check_finite=False)


def mono8_image(values: np.ndarray, *, topic: str = "") -> tuple[bytes, float, float]:
    """(row-major mono8 pixels, value at 0, value at 255) of a 2-D array scaled over its range.

    Non-finite values are drawn black; a flat image is drawn mid-grey.

    Raises:
        ShapeError: ``values`` is not 2-D.
    """
    a = np.asarray(values, dtype=np.float32)
    if a.ndim != 2:
        raise ShapeError(f"topic '{topic}': an image needs a 2-D array, got shape {a.shape}")
    finite = np.isfinite(a)
    if not finite.any():
        return bytes(a.size), float("nan"), float("nan")
    lo, hi = float(a[finite].min()), float(a[finite].max())
    if hi > lo:
        scaled = np.clip((a - lo) * (255.0 / (hi - lo)), 0.0, 255.0)
    else:
        scaled = np.full(a.shape, 128.0, dtype=np.float32)
    pixels = np.where(finite, np.rint(scaled), 0).astype(np.uint8)
    return pixels.tobytes(), lo, hi


def raw_image(values: np.ndarray, frame: int, time_ns: int, *, topic: str = "") -> Any:
    """The foxglove.RawImage (``mono8``, :func:`mono8_image`, ``frame_id`` ``frame=<k>``) of a 2-D frame.

    Raises:
        ShapeError: ``values`` is not 2-D.
    """
    from foxglove.messages import RawImage, Timestamp

    pixels, _, _ = mono8_image(values, topic=topic)
    rows, columns = np.shape(values)
    return RawImage(timestamp=Timestamp(time_ns // 1_000_000_000, time_ns % 1_000_000_000),
                    frame_id=f"frame={frame}", width=columns, height=rows, encoding="mono8", step=columns,
                    data=pixels)


def histogram_message(forces_n: np.ndarray, frame: int, limit_n: float, n_bins: int) -> dict[str, Any]:
    """The ``actuator_forces/histogram`` message (:data:`HISTOGRAM_SCHEMA`) of one frame's forces."""
    return {"frame": int(frame), **force_histogram(forces_n, limit_n, n_bins)}


def channel_schema(kind: str) -> tuple[str, str, bytes, str]:
    """(schema name, schema encoding, schema data, message encoding) of a live-view channel of ``kind``:
    ``array`` (ros2msg / cdr), ``image`` (foxglove.RawImage, protobuf), ``histogram`` or ``json``
    (jsonschema / json, as foxglove-sdk advertises a dict schema: its title as name, ``json.dumps``
    of it as data; an untitled schema gets ``json`` here where foxglove-sdk makes up a name).

    Raises:
        ValueError: an unknown kind.
    """
    import json

    if kind == "array":
        from soul_ao.bag.schemas import SCHEMA_ENCODING, message_definition

        return FLOAT32_MULTI_ARRAY, SCHEMA_ENCODING, message_definition(FLOAT32_MULTI_ARRAY).encode(), "cdr"
    if kind == "image":
        from foxglove.messages import RawImage

        schema = RawImage.get_schema()
        return schema.name, schema.encoding, bytes(schema.data), "protobuf"
    if kind in ("histogram", "json"):
        schema = HISTOGRAM_SCHEMA if kind == "histogram" else JSON_OBJECT_SCHEMA
        return str(schema.get("title", "json")), "jsonschema", json.dumps(schema).encode(), "json"
    raise ValueError(f"unknown channel kind {kind!r} (array, image, histogram, json)")


def force_histogram(forces_n: np.ndarray, limit_n: float, n_bins: int) -> dict[str, Any]:
    """Counts of actuators per force bin over [-limit_n, +limit_n] [N].

    Returns ``{"force_n": bin centres, "actuators": counts, "limit_n", "beyond_limit": actuators with
    |force| > limit_n (in the end bins too), "rms_n"}``.

    Raises:
        ValueError: ``limit_n`` not finite and > 0, or ``n_bins`` < 2.
    """
    if not (np.isfinite(limit_n) and limit_n > 0):
        raise ValueError(f"force histogram: limit must be finite and > 0 N, got {limit_n}")
    if int(n_bins) < 2:
        raise ValueError(f"force histogram: at least 2 bins, got {n_bins}")
    f = np.asarray(forces_n, dtype=np.float64).ravel()
    edges = np.linspace(-limit_n, limit_n, int(n_bins) + 1)
    counts, _ = np.histogram(np.clip(f, -limit_n, limit_n), bins=edges)
    return {"force_n": ((edges[:-1] + edges[1:]) / 2).tolist(), "actuators": counts.tolist(),
            "limit_n": float(limit_n), "beyond_limit": int(np.count_nonzero(np.abs(f) > limit_n)),
            "rms_n": float(np.sqrt(np.mean(f ** 2))) if f.size else 0.0}


def cdr_string(data: bytes, *, topic: str = "") -> str:
    """The text of a CDR-serialised ``std_msgs/String`` (little- or big-endian).

    Raises:
        ShapeError: truncated bytes or a string without its NUL.
    """
    buf = bytes(data)
    if len(buf) < 8 or buf[:2] not in (b"\x00\x01", b"\x00\x00"):
        raise ShapeError(f"topic '{topic}': not a CDR std_msgs/String ({len(buf)} bytes)")
    length = int.from_bytes(buf[4:8], "little" if buf[1] == 1 else "big")
    if length < 1 or 8 + length > len(buf) or buf[8 + length - 1] != 0:
        raise ShapeError(f"topic '{topic}': bad CDR string of length {length} in {len(buf)} bytes")
    return buf[8 : 8 + length - 1].decode("utf-8", errors="replace")
