"""``soul-ao play BAG``: republish a bag's topics with their recorded timing (the ``player`` node)."""

from __future__ import annotations

import argparse

HELP = "republish a bag's topics with recorded timing, rate factor, topic filter, loop"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from soul_ao.nodes.player import add_play_arguments

    add_play_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from soul_ao.nodes.player import options_from_args, run_player

    return run_player(options_from_args(args), ["soul-ao play"])
