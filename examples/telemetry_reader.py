"""A foreign reader of the soul_ao graph: running SR and residual per mode range, from telemetry only.

It subscribes to two telemetry topics of ``wfs_camera`` (docs/interface.md) and publishes nothing
into the loop, so it can join or leave a running graph at any time:

- ``strehl``: batches of frames ``[SR, residual rms nm]``; SR is the per-frame Marechal estimate
  ``exp(-(2 pi sigma / lambda)^2)`` of the full residual (fitting error included) at the science
  band, not a long-exposure PSF Strehl;
- ``residual_modes``: batches of frames of the true residual ``turbulence - mirror`` per KL mode
  (nm rms of OPD).

A telemetry message holds ``n`` consecutive frames: ``layout.dim[0]`` has label ``frame=<first>`` and
size ``n``. Every ``report_every_s`` it logs the mean SR and the residual rms (nm) of the mode ranges
``mode_edges`` over the frames since ``skip_frames``. With ``frames > 0`` it stops once it has frames
``0 .. frames - 1`` and writes its summary as JSON to ``summary_file`` (if given).

Run (next to a running graph)::

    python examples/telemetry_reader.py --ros-args -p mode_edges:=[0,10,50,150]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float32MultiArray

#: The graph's QoS (reliable, transient-local: a late reader still gets the last 100 messages) with
#: a deeper reader queue, so that a slow reader loses nothing.
READER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)


def read_frames(msg: Float32MultiArray) -> tuple[int, np.ndarray]:
    """First frame and values ``(n_frames, *shape)`` of a soul_ao message."""
    dims = msg.layout.dim
    first = int(dims[0].label.split("=", 1)[1])
    return first, np.asarray(msg.data, dtype=np.float32).reshape([int(d.size) for d in dims])


class TelemetryReader(Node):
    def __init__(self) -> None:
        super().__init__("telemetry_reader", namespace="/soul")
        self.edges = [int(e) for e in self.declare_parameter("mode_edges", [0, 10, 50, 150]).value]
        self.skip = int(self.declare_parameter("skip_frames", 0).value)
        self.frames = int(self.declare_parameter("frames", 0).value)
        self.summary_file = str(self.declare_parameter("summary_file", "").value)
        period = float(self.declare_parameter("report_every_s", 1.0).value)
        self.sr: dict[int, float] = {}
        self.residual_power: dict[int, np.ndarray] = {}      # frame -> residual power per mode range [nm^2]
        self.create_subscription(Float32MultiArray, "strehl", self.on_strehl, READER_QOS)
        self.create_subscription(Float32MultiArray, "residual_modes", self.on_residual, READER_QOS)
        self.create_timer(period, self.report)

    def on_strehl(self, msg: Float32MultiArray) -> None:
        first, values = read_frames(msg)
        for i, row in enumerate(values):
            self.sr[first + i] = float(row[0])

    def on_residual(self, msg: Float32MultiArray) -> None:
        first, values = read_frames(msg)
        power = values.astype(np.float64) ** 2
        ranges = [power[:, lo:hi].sum(axis=1) for lo, hi in zip(self.edges[:-1], self.edges[1:])]
        for i, row in enumerate(np.stack(ranges, axis=1)):
            self.residual_power[first + i] = row

    def summary(self) -> dict:
        frames = sorted(f for f in self.sr.keys() & self.residual_power.keys()
                        if f >= self.skip and (not self.frames or f < self.frames))
        if not frames:
            return {"frames": 0}
        power = np.mean([self.residual_power[f] for f in frames], axis=0)
        return {"frames": len(frames), "first_frame": frames[0], "last_frame": frames[-1],
                "mean_sr": float(np.mean([self.sr[f] for f in frames])),
                "residual_rms_nm": {f"{lo}-{hi - 1}": float(np.sqrt(p))
                                    for lo, hi, p in zip(self.edges[:-1], self.edges[1:], power)}}

    def complete(self) -> bool:
        return self.frames > 0 and all(f in self.sr and f in self.residual_power for f in range(self.frames))

    def report(self) -> None:
        s = self.summary()
        if s["frames"]:
            ranges = ", ".join(f"modes {r}: {v:.1f} nm" for r, v in s["residual_rms_nm"].items())
            self.get_logger().info(f"frames {s['first_frame']}-{s['last_frame']}: mean SR {s['mean_sr']:.4f}; {ranges}")


def main() -> int:
    rclpy.init(args=sys.argv)
    node = TelemetryReader()
    try:
        while rclpy.ok() and not node.complete():
            rclpy.spin_once(node, timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        summary = node.summary()
        if node.summary_file:
            Path(node.summary_file).write_text(json.dumps(summary, indent=1))
        print(json.dumps(summary), flush=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
