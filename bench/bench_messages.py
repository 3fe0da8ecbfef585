"""Cost of the topic convention: building, parsing, serializing soul_ao Float32MultiArray messages.

Sizes: 672 floats (ASM actuators), 2480 (slopes of 1240 valid 40x40 sub-apertures), 14400
(120x120 detector frame). Prints the median microseconds per message over repeated runs.

Run: python bench/bench_messages.py
"""

from __future__ import annotations

import array
import statistics
import time
from collections.abc import Callable

import numpy as np

from soul_ao.frame_messages import decode_cdr, encode_cdr, make_array_message, parse_array_message

CASES: list[tuple[str, tuple[int, ...], tuple[str, ...]]] = [
    ("actuators", (672,), ("actuators",)),
    ("slopes", (2, 1240), ("axes", "slopes")),
    ("detector", (120, 120), ("rows", "columns")),
]


def median_us(func: Callable[[], object], *, repeats: int = 7, target_s: float = 0.05) -> float:
    """Median over ``repeats`` batches of the time per call, in microseconds."""
    n = 1
    while True:  # batch size so one batch takes about target_s
        t0 = time.perf_counter()
        for _ in range(n):
            func()
        if time.perf_counter() - t0 > target_s / 4 or n > 1_000_000:
            break
        n *= 4
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            func()
        times.append((time.perf_counter() - t0) / n)
    return statistics.median(times) * 1e6


def main() -> None:
    """Print one table row per (operation, size)."""
    try:
        from rclpy.serialization import deserialize_message, serialize_message
        from std_msgs.msg import Float32MultiArray
    except ImportError:
        serialize_message = deserialize_message = Float32MultiArray = None
    rng = np.random.default_rng(0)
    print(f"{'operation':<44} {'672':>9} {'2480':>9} {'14400':>9}   (us per message)")
    rows: dict[str, list[float]] = {}
    for _, shape, labels in CASES:
        values = rng.normal(size=shape)  # float64, as the physics produces it
        values32 = values.astype(np.float32)
        cdr = encode_cdr(1234, values, labels)
        ops: dict[str, Callable[[], object]] = {
            "encode_cdr (float64 in)": lambda: encode_cdr(1234, values, labels),
            "decode_cdr": lambda: decode_cdr(cdr),
        }
        if Float32MultiArray is not None:
            msg = make_array_message(1234, values, labels)
            rcl_bytes = serialize_message(msg)

            def slow_fill() -> Float32MultiArray:
                m = Float32MultiArray()
                m.data = values32.ravel().tolist()
                return m

            ops.update(
                {
                    "make_array_message (float64 in)": lambda: make_array_message(1234, values, labels),
                    "make_array_message (float32 in)": lambda: make_array_message(1234, values32, labels),
                    "make_array_message, no NaN check": lambda: make_array_message(
                        1234, values32, labels, check_finite=False
                    ),
                    "parse_array_message (checks + NaN)": lambda: parse_array_message(
                        msg, expected_shape=shape, topic="/soul/x"
                    ),
                    "rclpy serialize_message": lambda: serialize_message(msg),
                    "rclpy deserialize_message": lambda: deserialize_message(rcl_bytes, Float32MultiArray),
                    "ref: msg.data = array.array('f', bytes)": lambda: setattr(
                        Float32MultiArray(), "data", array.array("f", values32.tobytes())
                    ),
                    "ref: msg.data = list (slow path)": slow_fill,
                }
            )
        for name, func in ops.items():
            rows.setdefault(name, []).append(median_us(func, repeats=5 if "slow" in name else 7))
    for name, cols in rows.items():
        print(f"{name:<44} " + " ".join(f"{c:9.1f}" for c in cols))


if __name__ == "__main__":
    main()
