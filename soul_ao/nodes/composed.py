"""``composed``: loop nodes composed in one process, one executor (ROS 2 composition).

Usage: ``python -m soul_ao.nodes.composed [NODE ...] [--ros-args ...]`` with NODE among
``turbulence_source``, ``wfs_camera``, ``controller``, ``asm`` (default: all four), and
``recorder``: the recorder joins them and takes their topics without DDS
(:mod:`soul_ao.nodes.composed_recorder`). The nodes are the
same as when each runs alone (names, topics, parameters unchanged; ``ros2 run soul_ao <node>``
still starts one alone) and share one system build. Within the process, frames go from node to node
without the middleware (:mod:`soul_ao.nodes.intra_process`, rclcpp's intra-process communication
for rclpy), and every frame is still written to DDS for the readers of other processes (recorder,
monitor).
Composition trades the cores of separate processes for the per-message wake-ups of inter-process
delivery; two groups (e.g. turbulence and WFS in one process, controller and ASM in another) keep
two cores busy with half the inter-process messages. ``bench/bench_scaling.py --composed``
measures each.
"""

from __future__ import annotations

import sys

from soul_ao.errors import SoulAOError
from soul_ao.nodes.asm import AsmNode
from soul_ao.nodes.node_process import run_nodes
from soul_ao.nodes.controller import ControllerNode
from soul_ao.nodes.turbulence_source import TurbulenceSourceNode
from soul_ao.nodes.wfs_camera import WfsCameraNode

#: The node that may join the loop nodes of a composed process.
RECORDER = "recorder"
#: The loop nodes in the order the light travels.
LOOP_NODE_CLASSES = {c.NODE_NAME: c for c in (TurbulenceSourceNode, WfsCameraNode, ControllerNode, AsmNode)}


def main(args: list[str] | None = None) -> int:
    argv = list(sys.argv if args is None else args)
    ros_at = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    if {"-h", "--help"} & set(argv[1:ros_at]):
        print(__doc__)
        return 0
    names = argv[1:ros_at] or list(LOOP_NODE_CLASSES)
    with_recorder = RECORDER in names
    names = [n for n in names if n != RECORDER]
    unknown = [n for n in names if n not in LOOP_NODE_CLASSES]
    if unknown or not names:
        known = [*LOOP_NODE_CLASSES, RECORDER]
        problem = f"unknown loop node(s) {unknown}; known: {known}" if unknown else "no loop node named"
        print(f"composed: error: {SoulAOError(problem)}", file=sys.stderr)
        return 2
    return run_nodes([LOOP_NODE_CLASSES[n] for n in names], [argv[0], *argv[ros_at:]], with_recorder=with_recorder)


if __name__ == "__main__":
    raise SystemExit(main())
