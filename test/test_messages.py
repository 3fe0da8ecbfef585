"""The topic convention (frame number in layout.dim[0]) and the CDR codec, checked against rclpy."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from soul_ao.errors import NonFiniteError, ShapeError
from soul_ao.frame_messages import (
    FrameStatus,
    FrameTracker,
    decode_cdr,
    encode_cdr,
    frame_label,
    make_array_message,
    message_frame,
    parse_array_message,
)

try:
    from rclpy import serialization
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension
except ImportError:  # the codec and tracker tests still run
    serialization = Float32MultiArray = MultiArrayDimension = None
needs_ros = pytest.mark.skipif(
    serialization is None, reason="rclpy/std_msgs not installed (pip install -r requirements-ros.txt)"
)

# SOUL's arrays: detector frame, slopes (2 x 1240 valid sub-apertures), modes, actuators, a 3-D cube.
CASES = [
    ((120, 120), ("rows", "columns")),
    ((2, 1240), ("axes", "slopes")),
    ((500,), ("modes",)),
    ((672,), ("actuators",)),
    ((3, 4, 5), ("layers", "rows", "columns")),
    ((0,), ("modes",)),
]


def _values(shape: tuple[int, ...], seed: int = 3) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=shape)


def _padding_positions(data: bytes) -> list[int]:
    """Byte offsets of the alignment padding after each label string in a Float32MultiArray CDR."""
    pos, pads = 4, []
    (n_dims,) = struct.unpack_from("<I", data, pos)
    pos += 4
    for _ in range(n_dims):
        (length,) = struct.unpack_from("<I", data, pos)
        pos += 4 + length
        pad = -length % 4
        pads.extend(range(pos, pos + pad))
        pos += pad + 8
    return pads


@needs_ros
@pytest.mark.parametrize(("shape", "labels"), CASES)
def test_layout_follows_the_convention(shape, labels):
    array = _values(shape)
    msg = make_array_message(41, array, labels)
    dims = msg.layout.dim
    total = int(np.prod(shape))
    assert (dims[0].label, dims[0].size, dims[0].stride) == ("frame=41", 1, total)
    assert [d.label for d in dims[1:]] == list(labels)
    assert [d.size for d in dims[1:]] == list(shape)
    # Standard strides: stride[i] = product of sizes from i on, so stride[0] = total elements.
    assert [d.stride for d in dims[1:]] == [int(np.prod(shape[i:])) for i in range(len(shape))]
    assert msg.layout.data_offset == 0
    # A standard consumer reshapes data by the layout sizes: it sees (1, *shape) row-major float32.
    plain = np.asarray(msg.data, dtype=np.float32).reshape([d.size for d in dims])
    np.testing.assert_array_equal(plain[0], array.astype(np.float32))


@needs_ros
@pytest.mark.parametrize(("shape", "labels"), CASES)
def test_parse_round_trips_exactly(shape, labels):
    array = _values(shape).astype(np.float32)
    frame, back = parse_array_message(
        make_array_message(7, array, labels), expected_shape=shape, expected_labels=labels, topic="/soul/x"
    )
    assert frame == 7
    assert back.dtype == np.float32 and back.shape == shape
    np.testing.assert_array_equal(back, array)  # float32 in, float32 out: bit-exact


@needs_ros
def test_float64_input_is_rounded_to_float32():
    array = np.array([1.0 + 1e-9, np.pi, -2.5e-7])
    _, back = parse_array_message(make_array_message(0, array, ["modes"]))
    np.testing.assert_array_equal(back, array.astype(np.float32))
    assert np.max(np.abs(back - array) / np.abs(array)) < 6e-8  # float32 relative precision 2**-24


@needs_ros
def test_wrong_size_names_topic_and_frame():
    msg = make_array_message(12, np.zeros(672), ["actuators"])
    msg.data = msg.data[:-1]
    with pytest.raises(ShapeError, match=r"topic '/soul/asm/commands' frame 12.*672 values but data has 671"):
        parse_array_message(msg, topic="/soul/asm/commands")


@needs_ros
def test_unexpected_shape_and_labels_are_refused():
    msg = make_array_message(3, np.zeros((40, 40)), ["rows", "columns"])
    with pytest.raises(ShapeError, match=r"topic '/soul/wfs/frame' frame 3: expected shape \(120, 120\)"):
        parse_array_message(msg, expected_shape=(120, 120), topic="/soul/wfs/frame")
    with pytest.raises(ShapeError, match="expected labels"):
        parse_array_message(msg, expected_labels=("columns", "rows"))


@needs_ros
def test_missing_frame_label_is_refused():
    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="modes", size=3, stride=3)]
    msg.data = [0.0, 1.0, 2.0]
    with pytest.raises(ShapeError, match=r"topic '/soul/modes'.*'modes' is not 'frame=<k>'"):
        parse_array_message(msg, topic="/soul/modes")
    assert message_frame(msg) is None
    with pytest.raises(ShapeError, match="empty layout"):
        parse_array_message(Float32MultiArray(), topic="/soul/modes")


@needs_ros
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_data_is_refused_with_topic_and_frame(bad):
    array = np.ones(500)
    msg = make_array_message(99, array, ["modes"])
    msg.data[17] = bad
    with pytest.raises(NonFiniteError, match=r"topic '/soul/modes' frame 99: non-finite value .* index 17"):
        parse_array_message(msg, topic="/soul/modes")
    array[17] = bad
    with pytest.raises(NonFiniteError):
        make_array_message(99, array, ["modes"])
    with pytest.raises(NonFiniteError):
        encode_cdr(99, array, ["modes"])


@needs_ros
@pytest.mark.parametrize("frame", [-1, 1.5, True, "3"])
def test_bad_frame_numbers_are_refused(frame):
    with pytest.raises(ShapeError, match="non-negative integer"):
        make_array_message(frame, np.zeros(3), ["modes"])


@needs_ros
def test_bad_labels_are_refused():
    with pytest.raises(ShapeError, match="needs 2 dimension labels"):
        make_array_message(0, np.zeros((2, 2)), ["rows"])
    with pytest.raises(ShapeError, match="reserved"):
        make_array_message(0, np.zeros(2), ["frame=1"])
    with pytest.raises(ShapeError, match="sequence of strings"):
        make_array_message(0, np.zeros(2), "modes")


@needs_ros
def test_cdr_is_byte_identical_to_rclpy_without_padding():
    # 'frame=5' + NUL and 'columns' + NUL are 8 bytes: no alignment padding anywhere.
    array = _values((97,))
    ours = encode_cdr(5, array, ["columns"])
    assert _padding_positions(ours) == []
    assert ours == serialization.serialize_message(make_array_message(5, array, ["columns"]))


@needs_ros
@pytest.mark.parametrize(("shape", "labels"), CASES)
@pytest.mark.parametrize("frame", [0, 123, 4_000_000_000])
def test_cdr_matches_rclpy_outside_padding(shape, labels, frame):
    array = _values(shape)
    ours = encode_cdr(frame, array, labels)
    theirs = serialization.serialize_message(make_array_message(frame, array, labels))
    assert len(ours) == len(theirs) == 4 + 4 + sum(
        4 + len(s) + 1 + (-(len(s) + 1) % 4) + 8 for s in (frame_label(frame), *labels)
    ) + 8 + 4 * array.size
    # CDR leaves padding unspecified and Fast CDR leaves stale buffer bytes there; we write zeros.
    pads = set(_padding_positions(ours))
    assert pads == set(_padding_positions(theirs))
    assert all(ours[i] == 0 for i in pads)
    assert bytes(b for i, b in enumerate(ours) if i not in pads) == bytes(
        b for i, b in enumerate(theirs) if i not in pads
    )


@needs_ros
@pytest.mark.parametrize(("shape", "labels"), CASES)
def test_decode_of_rclpy_bytes_round_trips(shape, labels):
    array = _values(shape, seed=11).astype(np.float32)
    data = serialization.serialize_message(make_array_message(2024, array, labels))
    frame, back, back_labels = decode_cdr(data, topic="/soul/x")
    assert (frame, back_labels, back.shape) == (2024, labels, shape)
    np.testing.assert_array_equal(back, array)
    # And rclpy reads our bytes into the same message.
    msg = serialization.deserialize_message(encode_cdr(2024, array, labels), Float32MultiArray)
    assert msg == make_array_message(2024, array, labels)


@needs_ros
def test_empty_layout_bytes_as_facts_state_and_refused():
    msg = Float32MultiArray()
    msg.data = [1.0, 2.0]
    data = serialization.serialize_message(msg)
    assert data == b"\x00\x01\x00\x00" + struct.pack("<III", 0, 0, 2) + struct.pack("<2f", 1.0, 2.0)
    with pytest.raises(ShapeError, match="empty layout"):
        decode_cdr(data, topic="/raw")


def test_big_endian_cdr_decodes():
    array = _values((4, 3)).astype(np.float32)
    le = encode_cdr(8, array, ["rows", "columns"])
    # Re-encode every 4-byte word big-endian (labels are byte strings: keep them as they are).
    be = bytearray(b"\x00\x00\x00\x00")
    pos = 4
    words = struct.unpack_from("<I", le, pos)[0]
    be += struct.pack(">I", words)
    pos += 4
    for _ in range(3):
        (length,) = struct.unpack_from("<I", le, pos)
        be += struct.pack(">I", length)
        span = length + (-length % 4)
        be += le[pos + 4 : pos + 4 + span]
        pos += 4 + span
        be += struct.pack(">II", *struct.unpack_from("<II", le, pos))
        pos += 8
    be += struct.pack(">II", *struct.unpack_from("<II", le, pos))
    be += array.astype(">f4").tobytes()
    frame, back, labels = decode_cdr(bytes(be))
    assert (frame, labels) == (8, ("rows", "columns"))
    np.testing.assert_array_equal(back, array)


def test_truncated_and_foreign_bytes_are_refused():
    data = encode_cdr(1, np.ones(10), ["modes"])
    with pytest.raises(ShapeError, match="fewer than the 10 floats"):
        decode_cdr(data[:-4], topic="/soul/modes")
    with pytest.raises(ShapeError, match="truncated"):
        decode_cdr(data[:10])
    with pytest.raises(ShapeError, match="not plain CDR"):
        decode_cdr(b"\x00\x03\x00\x00" + data[4:])


def test_frame_tracker_counts_missing_repeated_and_out_of_order():
    tracker = FrameTracker("/soul/slopes")
    seq = [10, 11, 12, 15, 13, 13, 16, 16, 9, 20]
    got = [tracker.observe(k) for k in seq]
    assert got == [
        FrameStatus.FIRST,
        FrameStatus.IN_ORDER,
        FrameStatus.IN_ORDER,
        FrameStatus.AFTER_GAP,  # 13 and 14 skipped
        FrameStatus.LATE,  # 13 arrives after 15
        FrameStatus.REPEATED,
        FrameStatus.IN_ORDER,
        FrameStatus.REPEATED,
        FrameStatus.REPEATED,  # older than the first frame seen: cannot be new
        FrameStatus.AFTER_GAP,  # 17, 18, 19 skipped
    ]
    assert tracker.missing_frames() == [14, 17, 18, 19]
    assert (tracker.received, tracker.missing, tracker.repeated, tracker.out_of_order) == (10, 4, 3, 1)
    assert tracker.last_frame == 20
    assert "missing 4" in tracker.summary() and "/soul/slopes" in tracker.summary()


def test_frame_tracker_window_bounds_memory():
    tracker = FrameTracker(window=100)
    tracker.observe(0)
    tracker.observe(1_000_000)  # a million skipped frames: counted, but only 100 remembered
    assert tracker.missing == 999_999
    assert tracker.missing_frames() == list(range(999_900, 1_000_000))


def test_bag_codec_writes_the_same_bytes():
    """soul_ao.bag.cdr (the recorder's codec) and this module agree on the convention."""
    bag_cdr = pytest.importorskip("soul_ao.bag.cdr", reason="soul_ao.bag not present")
    for shape, labels in CASES:
        array = _values(shape, seed=5)
        assert bag_cdr.encode_frame(77, array, list(labels)) == encode_cdr(77, array, labels)
        decoded = bag_cdr.decode_frame(encode_cdr(77, array, labels))
        assert (decoded.frame, tuple(decoded.labels)) == (77, labels)


# --- telemetry batches: dim[0] = (frame=<first>, n frames) ----------------------------------------
@needs_ros
def test_batch_is_a_standard_n_by_shape_array_and_reads_back_frame_by_frame():
    from soul_ao.frame_messages import decode_frames, parse_frames

    batch = _values((5, 3, 4)).astype(np.float32)   # 5 frames of a 3x4 array
    msg = make_array_message(5, batch, ("samples", "columns"), batch=True)
    dims = [(d.label, d.size, d.stride) for d in msg.layout.dim]
    assert dims == [("frame=5", 5, 60), ("samples", 3, 12), ("columns", 4, 4)]     # ROS strides of (5, 3, 4)
    first, values = parse_frames(msg, expected_shape=(3, 4))
    assert first == 5 and values.shape == (5, 3, 4) and np.array_equal(values, batch)
    raw = encode_cdr(5, batch, ("samples", "columns"), batch=True)
    assert raw == serialization.serialize_message(msg)          # 8-byte labels, no padding: byte-identical
    first, values, labels = decode_frames(raw, expected_shape=(3, 4))
    assert (first, labels) == (5, ("samples", "columns")) and np.array_equal(values, batch)
    # one-frame readers refuse a batch, naming it; a batch of one is a plain one-frame message
    with pytest.raises(ShapeError, match="a batch of 5 frames where one frame was expected"):
        parse_array_message(msg)
    with pytest.raises(ShapeError, match="a batch of 5 frames"):
        decode_cdr(raw)
    assert encode_cdr(5, batch[:1], ("samples", "columns"), batch=True) == encode_cdr(5, batch[0], ("samples", "columns"))


def test_batch_layouts_that_break_the_convention_are_refused():
    from soul_ao.frame_messages import decode_frames

    with pytest.raises(ShapeError, match="at least one frame"):
        encode_cdr(0, np.zeros((0, 3), np.float32), ("values",), batch=True)
    raw = bytearray(encode_cdr(7, np.zeros((2, 3), np.float32), ("values",), batch=True))
    size_at = 12 + len(b"frame=7\x00")                # the frame dimension's size, after its label
    raw[size_at:size_at + 4] = struct.pack("<I", 3)   # claims 3 frames of 3 values: 9, data has 6
    with pytest.raises(ShapeError, match="holds 9 values but data has 6"):
        decode_frames(bytes(raw))


def test_tracker_follows_a_decimated_topic_in_its_steps():
    tracker = FrameTracker("/soul/mirror_opd", infer_step=True)
    for frame in (0, 10, 20, 40, 50):                 # published every 10 frames; 30 lost
        tracker.observe(frame)
    assert (tracker.step, tracker.missing, tracker.missing_frames()) == (10, 1, [30])
    assert tracker.observe(30).value == "late" and tracker.missing == 0
    plain = FrameTracker("/soul/slopes")              # without inference every frame is expected
    for frame in (0, 10):
        plain.observe(frame)
    assert plain.missing == 9
