"""``soul-ao sim``: run the loop in one process, print SR, residuals, forces and speed.

``--record [-o BAG]`` also writes the run to a bag laid out as the graph's recorder lays it out
(:mod:`soul_ao.loop_recording`): ``soul-ao analyze`` and ``compare`` read it as a graph bag.
``--profile FILE`` runs the controller on a per-mode gain/forgetting-factor profile: the YAML file
``soul-ao optimize -o`` writes (or any file or profile name the controller's ``profile`` parameter
takes), checked against the loop's stability limit before the system is built; a bag records it
as the controller's ``profile``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from soul_ao.errors import BagError, ParameterError
from soul_ao.commands.common import ProgressBar, add_config_arguments, config_from_args

HELP = "run the loop in one process and print SR, residuals, forces, speed"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--profile", metavar="FILE",
                        help="gain/forgetting-factor profile YAML (as soul-ao optimize -o writes it) or profile name")
    parser.add_argument("--frames", type=int, default=2000, help="frames to run (default 2000)")
    parser.add_argument("--discard", type=int, default=None,
                        help="first frames left out of the statistics (default: 20%%, at most 200)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--record", action="store_true",
                        help="also write the run to a bag (the graph's topics and layouts)")
    parser.add_argument("-o", "--output", metavar="BAG",
                        help="bag directory to create (implies --record; default bags/soul_<timestamp>)")
    parser.add_argument("--exclude", metavar="RE", default="",
                        help="with --record: topics not recorded (re.search), e.g. 'turbulence_opd|mirror_opd'")


def main(args: argparse.Namespace) -> int:
    from soul_ao.loop import LockstepLoop
    from soul_ao.system import SoulSystem
    from soul_ao.threads import limit_blas_threads

    limit_blas_threads()
    if args.frames < 1:
        print("soul-ao sim: error: --frames must be >= 1", file=sys.stderr)
        return 2
    config = config_from_args(args)
    if args.profile is not None:
        check_profile(args.profile, config)
    if args.output and Path(args.output).exists():      # before the (slow) build, not after it
        raise BagError(f"bag {args.output} already exists; refusing to overwrite it")
    print(f"building the system (WFS model: {config.wfs.model}; calibration is cached after the first run)...",
          file=sys.stderr)
    system = SoulSystem.build(config)
    discard = args.discard if args.discard is not None else min(args.frames // 5, 200)
    loop = LockstepLoop(system, discard_frames=discard)
    if args.profile is not None:
        loop.load_profile(args.profile)
    progress = ProgressBar() if (args.frames >= 200 and not args.quiet) else None
    print(profile_line(loop, given=args.profile is not None))
    if not (args.record or args.output):
        print(loop.run(args.frames, progress).format())
        return 0
    from soul_ao.loop_recording import record_run
    from soul_ao.nodes.recorder import format_report

    summary, recording = record_run(loop, args.frames, args.output, progress=progress, exclude=args.exclude,
                                    config_file=args.config or "", overrides=args.overrides)
    print(summary.format())
    print(f"bag {recording.path}:\n{format_report(recording.rows)}")
    return 0


def profile_line(loop: Any, *, given: bool) -> str:
    """``controller: profile FILE (--profile), gain 0.1..0.4, forgetting factor 0.9..1 on 500 modes``."""
    rtc = loop.controller
    n = rtc.n_controlled

    def span(values: Any) -> str:
        lo, hi = float(values[:n].min()), float(values[:n].max())
        return f"{lo:g}" if lo == hi else f"{lo:g}..{hi:g}"

    source = "--profile" if given else "controller.profile"
    return (f"controller: profile {loop.profile} ({source}), gain {span(rtc.gain)}, forgetting factor "
            f"{span(rtc.forgetting_factor)} on {n} controlled modes")


def check_profile(spec: str, config) -> None:
    """Refuse a profile the controller would not take (no such file, bad YAML, lengths, stability),
    before the slow build; the error names the file."""
    from soul_ao.physics.controller import PROFILES, load_profile, validate_gains

    if spec not in PROFILES and not Path(spec).is_file():
        raise ParameterError(f"--profile {spec}: no such file (nor a profile name: {', '.join(PROFILES)})")
    gain, forgetting = load_profile(spec, config.controller.n_controlled, config.controller.gain)
    try:
        validate_gains(gain, forgetting, n_modes=gain.size, delay_frames=config.loop.delay_frames)
    except ParameterError as err:
        raise ParameterError(f"profile {spec!r}: {err}") from err
