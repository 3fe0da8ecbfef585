"""A third-party SOUL controller: a plain modal integrator, written against docs/interface.md only.

It replaces the built-in ``controller`` node of the soul_ao graph. It imports nothing of soul_ao:
numpy, PyYAML, rclpy and std_msgs, the calibration export and the documented topics.

- Calibration: ``soul-ao calibrate --export DIR`` (same ``--config``/``--set`` as the graph):
  ``DIR/calibration.npz`` holds ``B`` (n_controlled x n_slopes), ``M`` (n_actuators x n_controlled),
  ``gain`` and ``forgetting_factor`` (n_controlled); ``DIR/manifest.yaml`` says what they are.
- Loop: on ``slopes`` of frame k: ``m = f m + g (B s)``; ``c = M m``; publish ``c`` on
  ``actuator_commands`` under frame k. No delay here: the ASM applies command k from frame k + d.
- ``asm_limits`` of frame k says whether the ASM opened the loop on command k (third value 1, with
  ``asm.limit_action: open_loop``): then m is zeroed and held. This node never *waits* for
  ``asm_limits`` (the built-in controller, in lock-step, processes frame k once it has seen the
  verdict on k - 1; with the default ``limit_action: clip`` that makes no difference).
- QoS of every loop topic: reliable, keep-last 100, transient-local. Namespace ``/soul`` unless
  ``-r __ns:=`` says otherwise.

Run (with the other three nodes running, e.g. started by hand or by soul_ao's LoopGraph)::

    soul-ao calibrate --set controller.profile=integrator --export /tmp/soul_cal
    python examples/modal_integrator.py --ros-args -p calibration_dir:=/tmp/soul_cal

Parameters: ``calibration_dir`` (string, required), ``max_frames`` (int, 0 = forever: exit after
commanding frames 0 .. max_frames - 1), ``gain_scale`` (double, 1.0).
"""

from __future__ import annotations

import array
import sys
import time
from pathlib import Path

import numpy as np
import yaml

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def read_frames(msg: Float32MultiArray) -> tuple[int, np.ndarray]:
    """First frame and values ``(n_frames, *shape)`` of a soul_ao message (dim[0] label ``frame=<k>``)."""
    dims = msg.layout.dim
    first = int(dims[0].label.split("=", 1)[1])
    shape = [int(d.size) for d in dims]
    return first, np.asarray(msg.data, dtype=np.float32).reshape(shape)


def frame_message(frame: int, values: np.ndarray, label: str) -> Float32MultiArray:
    """One frame of a 1-D array as a soul_ao message (ROS strides: dim[i].stride = product of sizes i..)."""
    values = np.ascontiguousarray(values, dtype=np.float32)
    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=f"frame={frame}", size=1, stride=values.size),
                      MultiArrayDimension(label=label, size=values.size, stride=values.size)]
    msg.layout.data_offset = 0
    msg.data = array.array("f", values.tobytes())
    return msg


class ModalIntegrator(Node):
    def __init__(self) -> None:
        super().__init__("controller", namespace="/soul")
        directory = Path(self.declare_parameter("calibration_dir", "").value)
        self.max_frames = int(self.declare_parameter("max_frames", 0).value)
        gain_scale = float(self.declare_parameter("gain_scale", 1.0).value)
        manifest = yaml.safe_load((directory / "manifest.yaml").read_text())
        if manifest.get("format") != "soul_ao-calibration-export":
            raise SystemExit(f"{directory}: not a soul_ao calibration export")
        with np.load(directory / manifest["arrays_file"]) as cal:
            self.b, self.m2c = cal["B"], cal["M"]
            self.g = gain_scale * cal["gain"]
            self.f = cal["forgetting_factor"]
        self.m = np.zeros(self.b.shape[0])
        self.closed = True
        self.next_frame: int | None = None
        self.done = False
        self.pub = self.create_publisher(Float32MultiArray, "actuator_commands", LOOP_QOS)
        self.create_subscription(Float32MultiArray, "slopes", self.on_slopes, LOOP_QOS)
        self.create_subscription(Float32MultiArray, "asm_limits", self.on_limits, LOOP_QOS)
        self.get_logger().info(f"modal integrator ready: {self.b.shape[0]} modes, {self.b.shape[1]} slopes, "
                               f"{self.m2c.shape[0]} actuators, configuration {manifest['configuration_digest']}")

    def on_limits(self, msg: Float32MultiArray) -> None:
        frame, values = read_frames(msg)
        if values[0, 2] > 0 and self.closed:
            self.closed = False
            self.m[:] = 0.0
            self.get_logger().warning(f"the ASM opened the loop at command frame {frame}: m held at 0")

    def on_slopes(self, msg: Float32MultiArray) -> None:
        k, s = read_frames(msg)
        if self.done or (self.next_frame is not None and k < self.next_frame):
            return                                   # a frame already processed (history re-sent)
        if self.closed:
            self.m = self.f * self.m + self.g * (self.b @ s[0].astype(np.float64))
        self.pub.publish(frame_message(k, self.m2c @ self.m, "actuators"))
        self.next_frame = k + 1
        if self.max_frames and self.next_frame >= self.max_frames:
            self.done = True


def main() -> int:
    rclpy.init(args=sys.argv)
    node = ModalIntegrator()
    try:
        while rclpy.ok() and not node.done:
            rclpy.spin_once(node, timeout_sec=0.5)
        if node.done:                                # let the ASM take the last commands
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
