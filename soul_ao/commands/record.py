"""``soul-ao record``: run the ``recorder`` node in this process (every topic into an MCAP bag)."""

from __future__ import annotations

import argparse

HELP = "record every ROS topic into a rosbag2 MCAP bag (the recorder node, standalone)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from soul_ao.nodes.recorder import add_recorder_arguments

    add_recorder_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from soul_ao.nodes.recorder import main as recorder_main
    from soul_ao.nodes.recorder import recorder_argv

    return recorder_main(["soul-ao record", *recorder_argv(args)])      # (it ends the process, as a node does)
