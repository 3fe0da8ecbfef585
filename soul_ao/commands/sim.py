"""``soul-ao sim``: run the loop in one process, print SR, residuals, forces and speed."""

from __future__ import annotations

import argparse
import sys

from soul_ao.commands.common import ProgressBar, add_config_arguments, config_from_args

HELP = "run the loop in one process and print SR, residuals, forces, speed"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--frames", type=int, default=2000, help="frames to run (default 2000)")
    parser.add_argument("--discard", type=int, default=None,
                        help="first frames left out of the statistics (default: 20%%, at most 200)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    from soul_ao.loop import LockstepLoop
    from soul_ao.system import SoulSystem
    from soul_ao.threads import limit_blas_threads

    limit_blas_threads()
    if args.frames < 1:
        print("soul-ao sim: error: --frames must be >= 1", file=sys.stderr)
        return 2
    config = config_from_args(args)
    print(f"building the system (WFS model: {config.wfs.model}; calibration is cached after the first run)...",
          file=sys.stderr)
    system = SoulSystem.build(config)
    discard = args.discard if args.discard is not None else min(args.frames // 5, 200)
    loop = LockstepLoop(system, discard_frames=discard)
    progress = ProgressBar() if (args.frames >= 200 and not args.quiet) else None
    print(loop.run(args.frames, progress).format())
    return 0
