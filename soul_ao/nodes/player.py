"""``player``: republish a bag's topics with their recorded timing, as ``ros2 bag play`` does.

Usage: ``ros2 run soul_ao player BAG [--rate R] [--include RE] [--exclude RE] [--loop]
[--wait-subscribers S] [--system-topics] [--ros-args ...]`` (also ``soul-ao play BAG``).

Each message is published as the raw CDR bytes of the bag (``Publisher.publish(bytes)``) with the
recorded type, at ``t0 + (log_time - first log_time) / rate`` on the monotonic clock (sleep, then a
short busy wait: sub-millisecond accuracy at 1 kHz). ``/rosout`` and ``/parameter_events`` are not
replayed unless ``--system-topics`` is given (replaying them would feed a live graph stale logs and
parameter changes). Publishers use the recorded QoS (reliability, durability) with depth >= 1000.
``--wait-subscribers S`` waits up to S s until every replayed topic has a subscriber, so that a
consumer started first loses nothing (the first message after creating a publisher is otherwise lost).
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import yaml

from soul_ao.errors import BagError, SoulAOError

SYSTEM_TOPICS = ("/rosout", "/parameter_events")


@dataclass
class PlayOptions:
    """Player settings (see the module docstring)."""

    bag: str
    rate: float = 1.0
    include: str = ""
    exclude: str = ""
    loop: bool = False
    wait_subscribers: float = 0.0
    system_topics: bool = False


@dataclass
class PlayReport:
    """What a replay did: messages per topic, wall duration (s), loops completed."""

    messages: dict[str, int] = field(default_factory=dict)
    duration_s: float = 0.0
    loops: int = 0
    max_lateness_s: float = 0.0

    def __str__(self) -> str:
        total = sum(self.messages.values())
        lines = [f"player: published {total} messages in {self.duration_s:.3f} s ({self.loops} pass(es)), "
                 f"max lateness {self.max_lateness_s * 1e3:.2f} ms"]
        lines += [f"  {t}: {n}" for t, n in sorted(self.messages.items())]
        return "\n".join(lines)


def _recorded_qos(bag: Path) -> dict[str, dict[str, Any]]:
    """Topic -> first offered QoS profile, from metadata.yaml (empty when absent)."""
    try:
        info = yaml.safe_load((bag / "metadata.yaml").read_text(encoding="utf-8"))["rosbag2_bagfile_information"]
    except (OSError, KeyError, TypeError, yaml.YAMLError):
        return {}
    out = {}
    for t in info.get("topics_with_message_count", []):
        md = t.get("topic_metadata", {})
        qos = md.get("offered_qos_profiles") or []
        if isinstance(qos, str):
            qos = yaml.safe_load(qos) or []
        if qos:
            out[md.get("name", "")] = qos[0]
    return out


def _message_class(type_name: str) -> type:
    import importlib

    pkg, ns, name = type_name.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.{ns}"), name)
    except (ImportError, AttributeError) as err:
        raise BagError(f"cannot replay type {type_name}: no Python message class ({err})") from err


class Player:
    """Replays a bag on an rclpy node; :meth:`play` blocks until done or :meth:`stop`."""

    def __init__(self, options: PlayOptions, node: Any) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        from soul_ao.bag.reader import _rosbags_reader

        if not options.rate > 0:
            raise BagError(f"rate must be > 0, got {options.rate}")
        self.options = options
        self.node = node
        self.bag = Path(options.bag)
        include = re.compile(options.include) if options.include else None
        exclude = re.compile(options.exclude) if options.exclude else None
        reader = _rosbags_reader(self.bag)
        try:
            connections = list(reader.connections)
            self._first_ns = reader.start_time if reader.message_count else 0
        finally:
            reader.close()
        qos_by_topic = _recorded_qos(self.bag)
        self.publishers: dict[str, Any] = {}
        for conn in connections:
            topic = conn.topic
            if topic in self.publishers:
                continue
            if topic in SYSTEM_TOPICS and not options.system_topics:
                continue
            if include is not None and not include.search(topic):
                continue
            if exclude is not None and exclude.search(topic):
                continue
            rec = qos_by_topic.get(topic, {})
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=max(1000, int(rec.get("depth", 0) or 0)),
                reliability=ReliabilityPolicy.BEST_EFFORT if rec.get("reliability") == "best_effort" else ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL if rec.get("durability") == "transient_local" else DurabilityPolicy.VOLATILE,
            )
            self.publishers[topic] = node.create_publisher(_message_class(conn.msgtype), topic, qos)
        if not self.publishers:
            raise BagError(f"bag {self.bag}: no topic to replay after filtering (topics: {sorted({c.topic for c in connections})})")
        self._stop = False

    def stop(self, *_: Any) -> None:
        """Stop after the current message (signal handler)."""
        self._stop = True

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Wait until every publisher has a subscriber, up to ``timeout_s``; True when they all do."""
        deadline = time.monotonic() + timeout_s
        while not self._stop:
            if all(p.get_subscription_count() > 0 for p in self.publishers.values()):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
        return False

    def play(self) -> PlayReport:
        """Publish the bag's messages with their recorded timing (scaled by 1 / rate)."""
        from soul_ao.bag.reader import _rosbags_reader

        report = PlayReport(messages={t: 0 for t in self.publishers})
        rate = self.options.rate
        start = time.monotonic_ns()
        while not self._stop:
            pass_start = time.monotonic_ns()
            reader = _rosbags_reader(self.bag)
            try:
                conns = [c for c in reader.connections if c.topic in self.publishers]
                first: int | None = None
                for conn, log_ns, raw in reader.messages(connections=conns):
                    if self._stop:
                        break
                    if first is None:
                        first = log_ns
                    target = pass_start + (log_ns - first) / rate
                    while True:
                        left = target - time.monotonic_ns()
                        if left <= 0:
                            break
                        if left > 2_000_000:
                            time.sleep((left - 1_000_000) / 1e9)
                        elif left > 200_000:
                            time.sleep(0)
                    late = (time.monotonic_ns() - target) / 1e9
                    report.max_lateness_s = max(report.max_lateness_s, late)
                    self.publishers[conn.topic].publish(bytes(raw))
                    report.messages[conn.topic] += 1
            except SoulAOError:
                raise
            except Exception as err:
                raise BagError(f"cannot read messages of bag {self.bag}: {err}") from err
            finally:
                reader.close()
            report.loops += 1
            if not self.options.loop:
                break
        report.duration_s = (time.monotonic_ns() - start) / 1e9
        return report


def add_play_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``ros2 run soul_ao player`` and ``soul-ao play``."""
    p.add_argument("bag", help="bag directory (rosbag2 MCAP)")
    p.add_argument("-r", "--rate", type=float, default=1.0, help="rate factor (2: twice as fast)")
    p.add_argument("--include", default="", help="replay only topics matching this regular expression")
    p.add_argument("--exclude", default="", help="do not replay topics matching this regular expression")
    p.add_argument("-l", "--loop", action="store_true", help="replay again and again until stopped")
    p.add_argument("--wait-subscribers", type=float, default=0.0, metavar="S",
                   help="wait up to S s for a subscriber on every topic before playing")
    p.add_argument("--system-topics", action="store_true", help="also replay /rosout and /parameter_events")


def options_from_args(args: argparse.Namespace) -> PlayOptions:
    return PlayOptions(bag=args.bag, rate=args.rate, include=args.include, exclude=args.exclude, loop=args.loop,
                       wait_subscribers=args.wait_subscribers, system_topics=args.system_topics)


def run_player(options: PlayOptions, ros_args: Sequence[str] | None = None) -> int:
    """Init rclpy, replay the bag, shut down; SIGINT/SIGTERM stop the replay. Returns the exit code.

    Raises:
        BagError: missing or unreadable bag, nothing to replay, unknown type.
    """
    from soul_ao.nodes.one_node import one_node

    with one_node("player", ros_args) as node:
        player = Player(options, node)
        old = {s: signal.signal(s, player.stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            if options.wait_subscribers > 0 and not player.wait_for_subscribers(options.wait_subscribers):
                missing = [t for t, p in player.publishers.items() if p.get_subscription_count() == 0]
                print(f"player: no subscriber after {options.wait_subscribers} s on {', '.join(missing)}; playing anyway",
                      file=sys.stderr, flush=True)
            report = player.play()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        print(report, flush=True)
        time.sleep(0.2)  # let reliable QoS deliver the last messages before the publishers go
        return 0


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """``--help`` with every option's default and the epilog as written."""


#: What ``player --help`` says after the options: topics, QoS, ROS arguments.
HELP_EPILOG = """\
Topics: every topic of the bag (system topics only with --system-topics), under its recorded name and
type, as the raw CDR bytes of the bag; publishers use the recorded QoS (reliability, durability) with
depth >= 1000. ROS arguments go after --ros-args (e.g. --ros-args -r __node:=player2); the player's
node is /player unless remapped. It takes no ROS parameters. Also: soul-ao play BAG."""


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run soul_ao player``."""
    from rclpy.utilities import remove_ros_args

    argv = list(sys.argv if args is None else args)
    parser = argparse.ArgumentParser(prog="player", description="republish a bag's topics with recorded timing",
                                     epilog=HELP_EPILOG, formatter_class=_HelpFormatter)
    add_play_arguments(parser)
    parsed = parser.parse_args(remove_ros_args(argv)[1:])
    try:
        return run_player(options_from_args(parsed), argv)
    except SoulAOError as err:
        print(f"player: error: {err}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
