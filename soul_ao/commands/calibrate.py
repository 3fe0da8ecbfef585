"""``soul-ao calibrate``: build (or check) the cached KL basis and interaction matrix."""

from __future__ import annotations

import argparse

from soul_ao.commands.common import add_config_arguments, config_from_args

HELP = "build the calibration (KL basis, interaction matrix) into the cache"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from soul_ao.system import SoulSystem

    system = SoulSystem.build(config_from_args(args))
    print(f"calibration ready in {system.cache.directory}: {system.basis.n_modes} KL modes, "
          f"interaction matrix {system.wfs.interaction.shape[0]} slopes x {system.wfs.interaction.shape[1]} modes")
    return 0
