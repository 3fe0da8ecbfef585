"""``soul-ao bag info|repair BAG``: what a bag holds, and repair of a bag whose recorder was killed."""

from __future__ import annotations

import argparse

HELP = "bag tools: 'info BAG' (topics, counts, frame gaps), 'repair BAG' (rebuild index and metadata.yaml)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bag_command", required=True)
    info = sub.add_parser("info", help="topics, types, message counts, duration, frame gaps")
    info.add_argument("bag", help="bag directory")
    info.add_argument("--no-frames", action="store_true", help="skip the frame-index scan (faster)")
    repair = sub.add_parser("repair", help="rebuild the MCAP indexes and metadata.yaml after a crash")
    repair.add_argument("bag", help="bag directory")
    repair.add_argument("--no-backup", action="store_true", help="do not keep damaged files as <file>.damaged")


def main(args: argparse.Namespace) -> int:
    if args.bag_command == "repair":
        from soul_ao.bag.repair import repair_bag

        print(repair_bag(args.bag, keep_original=not args.no_backup))
        return 0
    from soul_ao.bag.reader import open_bag, read_arrays
    from soul_ao.bag.schemas import FLOAT32_MULTI_ARRAY

    info = open_bag(args.bag)
    print(f"bag {info.path}: {info.message_count} messages, {info.duration_ns / 1e9:.3f} s, "
          f"start {info.start_time_ns} ns, ros_distro {info.ros_distro}")
    width = max((len(t) for t in info.topics), default=5)
    for name, t in sorted(info.topics.items()):
        line = f"  {name.ljust(width)}  {t.message_count:8d}  {t.type_name}"
        if not args.no_frames and t.type_name == FLOAT32_MULTI_ARRAY and t.message_count:
            try:
                s = read_arrays(args.bag, name)
                line += (f"  frames {s.frames[0]}..{s.frames[-1]}, missing {s.missing_frames.size}, "
                         f"repeated {s.duplicate_frames.size}")
            except Exception as err:  # not the frame convention: say so, keep listing
                line += f"  (no frame index: {err})"
        print(line)
    return 0
