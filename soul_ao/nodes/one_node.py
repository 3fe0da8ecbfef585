"""The ROS lifetime of a one-node process (recorder, live view, player): rclpy up, one node, both ended.

``rclpy`` starts without its own signal handlers (the process sets its SIGINT/SIGTERM to stop its
work and end cleanly); the node is destroyed and rclpy shut down however the body ends, on an error
too, so that the process leaves no participant behind.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any


def parameter_overrides(cli: argparse.Namespace) -> list[Any]:
    """The command-line options given (not None) as ``rclpy.parameter.Parameter`` overrides of the node's."""
    from rclpy.parameter import Parameter

    return [Parameter(key, value=value) for key, value in vars(cli).items() if value is not None]


@contextmanager
def one_node(name: str, ros_args: Sequence[str] | None, *, namespace: str | None = None,
             overrides: Sequence[Any] = ()) -> Iterator[Any]:
    """rclpy initialised with ``ros_args`` and the node ``name`` (an ``rclpy.node.Node``) made; on exit
    the node destroyed and rclpy shut down."""
    import rclpy
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=None if ros_args is None else list(ros_args), signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = Node(name, namespace=namespace, parameter_overrides=list(overrides))
        yield node
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
