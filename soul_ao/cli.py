"""``soul-ao``: the command line, one verb per subcommand over the library.

Verbs: ``sim`` (the loop in one process). Each verb's logic returns an exit code; errors of soul_ao
are printed as one line naming the problem (exit 2), never as a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from typing import Sequence

from soul_ao.errors import SoulAOError


def _add_config_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="YAML file of keys to change over the built-in default (config/soul.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one key, e.g. --set atmosphere.seeing_arcsec=1.0 (repeatable)")


class ProgressBar:
    """A one-line progress bar on stderr, redrawn at most 10 times a second."""

    def __init__(self, stream=sys.stderr, width: int = 40) -> None:
        self.stream, self.width, self.start, self.last = stream, width, time.perf_counter(), 0.0

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if done < total and now - self.last < 0.1:
            return
        self.last = now
        filled = int(self.width * done / total)
        rate = done / max(now - self.start, 1e-9)
        self.stream.write(f"\r[{'#' * filled}{'.' * (self.width - filled)}] {done}/{total} frames, {rate:.0f}/s")
        if done == total:
            self.stream.write("\n")
        self.stream.flush()


def cmd_sim(args: argparse.Namespace) -> int:
    from soul_ao.config import load_config
    from soul_ao.physics.loop import LockstepLoop
    from soul_ao.system import SoulSystem

    config = load_config(args.config, args.overrides)
    print(f"building the system (WFS model: {config.wfs.model}; calibration is cached after the first run)...",
          file=sys.stderr)
    system = SoulSystem.build(config)
    discard = args.discard if args.discard is not None else min(args.frames // 5, 200)
    loop = LockstepLoop(system, discard_frames=discard)
    progress = ProgressBar() if (args.frames >= 200 and not args.quiet) else None
    summary = loop.run(args.frames, progress)
    print(summary.format())
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="soul-ao", description="soul_ao: an emulator of SOUL, the LBT's AO system")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress (calibration, limits)")
    verbs = parser.add_subparsers(dest="verb", required=True)
    sim = verbs.add_parser("sim", help="run the loop in one process and print SR, residuals, forces, speed")
    _add_config_arguments(sim)
    sim.add_argument("--frames", type=int, default=2000, help="frames to run (default 2000)")
    sim.add_argument("--discard", type=int, default=None,
                     help="first frames left out of the statistics (default: 20%%, at most 200)")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=cmd_sim)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    if getattr(args, "frames", 1) is not None and getattr(args, "frames", 1) < 1:
        parser.error("--frames must be >= 1")
    try:
        return args.func(args)
    except SoulAOError as err:
        print(f"soul-ao {args.verb}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"soul-ao {args.verb}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
