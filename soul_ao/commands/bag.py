"""``soul-ao bag info|repair|view|export BAG``: what a bag holds (and whether it is damaged, and the run it
holds), repair of a damaged bag, a companion MCAP that opens in the live view's Foxglove layout, and an
export to ESO's AO Telemetry format.

``info`` reads every chunk of the bag (checksums included): a damaged bag is listed as far as it can
be read, each damaged part is described, and the command exits 2 with the advice to run ``repair``.
``view`` writes the bag's frames as the live view serves them (:mod:`soul_ao.bag.view`); ``export --aot``
writes an AOT FITS file (:mod:`soul_ao.bag.aot`, needs ``aotpy``: ``pip install 'soul_ao[aot]'``).
"""

from __future__ import annotations

import argparse
import sys

from soul_ao.commands.common import add_config_arguments
from soul_ao.errors import BagError

HELP = ("bag tools: 'info BAG' (topics, counts, frame gaps, damage, the run), "
        "'export BAG --aot FILE.fits' (ESO's AO Telemetry format), "
        "'repair BAG' (recover what a killed writer or a corrupt block left, rebuild metadata.yaml), "
        "'view BAG' (an MCAP of the live view's channels, for config/foxglove_layout.json)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bag_command", required=True)
    info = sub.add_parser("info", help="topics, types, message counts, duration, frame gaps, damage (exit 2 if damaged)")
    info.add_argument("bag", help="bag directory")
    info.add_argument("--no-frames", action="store_true", help="skip the frame-index scan (faster)")
    repair = sub.add_parser("repair", help="recover a damaged bag: rebuild its MCAP files, indexes and metadata.yaml")
    repair.add_argument("bag", help="bag directory")
    repair.add_argument("--no-backup", action="store_true", help="do not keep damaged files as <file>.damaged")
    view = sub.add_parser("view", help="write the live view's channels (one frame per message, images, force "
                                       "histogram) of a bag into an MCAP that opens in config/foxglove_layout.json")
    view.add_argument("bag", help="bag directory")
    view.add_argument("-o", "--output", metavar="OUT.mcap", help="MCAP file to write (default <bag>_view.mcap beside the bag)")
    view.add_argument("--rate", dest="rate_hz", type=float, metavar="HZ",
                      help="at most HZ frames per second of loop time per channel (default: every frame)")
    view.add_argument("--namespace", default="/soul", help="the graph's namespace (default /soul)")
    view.add_argument("--topics", type=lambda s: [t for t in s.split(",") if t],
                      help="topics to show, comma-separated (default the live view's)")
    view.add_argument("--histogram-bins", type=int, help="bins of the force histogram (default the live view's, 41)")
    add_config_arguments(view)
    export = sub.add_parser("export", help="export the loop telemetry to ESO's AO Telemetry format (FITS, aotpy): "
                                           "WFS measurements, modal and actuator commands, geometry, loop parameters")
    export.add_argument("bag", help="bag directory")
    export.add_argument("--aot", metavar="FILE.fits", required=True, help="AOT FITS file to write (must not exist)")
    export.add_argument("--namespace", default="/soul", help="the graph's namespace (default /soul)")
    add_config_arguments(export)


def print_run(bag: str, *, damaged: bool = False) -> None:
    """The run the bag holds (its run record, :mod:`soul_ao.bag.run_info`), or that it records none."""
    from soul_ao.bag.run_info import read_run

    try:
        run = read_run(bag)
    except BagError as err:
        print(f"run: unreadable ({err})")
        return
    if run is None and damaged:
        print("run: not readable in a damaged bag (a killed recorder's last checkpoint of it is restored by "
              "soul-ao bag repair)")
        return
    if run is None:
        print("run: not recorded (a bag of an older soul_ao): analyze, compare, optimize and bag view take the "
              "configuration given to them (--config/--set)")
        return
    print("run:")
    for line in run.describe():
        print(f"  {line}")


def main(args: argparse.Namespace) -> int:
    from soul_ao.bag.repair import check_bag, repair_bag, repair_hint

    if args.bag_command == "view":
        from soul_ao.bag.view import export_view

        export = export_view(args.bag, args.output, rate_hz=args.rate_hz, namespace=args.namespace,
                             topics=args.topics, histogram_bins=args.histogram_bins, config_path=args.config,
                             overrides=args.overrides)
        print("\n".join(export.describe()))
        print("  in Foxglove: Open local file(s) > this file, then Layouts > Import from file > "
              "config/foxglove_layout.json")
        return 0
    if args.bag_command == "export":
        from soul_ao.bag.aot import export_aot

        print("\n".join(export_aot(args.bag, args.aot, namespace=args.namespace, config_path=args.config,
                                   overrides=args.overrides).describe()))
        return 0
    if args.bag_command == "repair":
        report = repair_bag(args.bag, keep_original=not args.no_backup)
        print(report)
        if not report.damaged:
            print(f"  nothing to repair in the MCAP files; {report.metadata_path} rewritten")
        return 0
    from soul_ao.bag.reader import open_bag, read_arrays
    from soul_ao.bag.schemas import FLOAT32_MULTI_ARRAY

    check = check_bag(args.bag)  # reads every chunk: a damaged bag is never reported as fine
    try:
        info = open_bag(args.bag)
    except BagError:
        if not check.damaged:
            raise
        print(f"bag {args.bag}: cannot be listed (its MCAP summary or metadata cannot be read)")
        info = None
    if info is not None:
        print(f"bag {info.path}: {info.message_count} messages, {info.duration_ns / 1e9:.3f} s, "
              f"start {info.start_time_ns} ns, ros_distro {info.ros_distro}")
        width = max((len(t) for t in info.topics), default=5)
        for name, t in sorted(info.topics.items()):
            line = f"  {name.ljust(width)}  {t.message_count:8d}  {t.type_name}"
            if not args.no_frames and not check.damaged and t.type_name == FLOAT32_MULTI_ARRAY and t.message_count:
                try:
                    s = read_arrays(args.bag, name)
                    line += (f"  frames {s.frames[0]}..{s.frames[-1]}"
                             + (f" every {s.every}" if s.every > 1 else "")
                             + f", missing {s.missing_frames.size}, repeated {s.duplicate_frames.size}")
                except BagError as err:  # not the frame convention: say so, keep listing
                    line += f"  (no frame index: {err})"
            print(line)
    print_run(args.bag, damaged=check.damaged)
    if check.damaged:
        print("damaged:")
        for line in check.describe_damage():
            print(f"  {line}")
        print(f"soul-ao bag: error: bag {args.bag} is damaged; {repair_hint(args.bag)}", file=sys.stderr)
        return 2
    return 0
