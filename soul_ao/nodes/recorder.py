"""``recorder``: record every topic of the ROS graph into a rosbag2 MCAP bag, as ``ros2 bag record -s mcap``.

Usage: ``ros2 run soul_ao recorder [-o BAG] [--include RE] [--exclude RE] [--max-bag-size BYTES]
[--max-bag-duration S] [--compression none|zstd] [--stop-after S] [--ros-args ...]``; every option is
also a ROS parameter of the same name (``output``, ``include``, ``exclude``, ``max_bag_size``,
``max_bag_duration``, ``compression``, ``stop_after``, ``discovery_period``, ``qos_depth``,
``chunk_size``); a command-line option wins over a parameter file.

- Topics are discovered every ``discovery_period`` s (0.5 s), every 20 ms during the first
  ``STARTUP_DISCOVERY_S`` s: topics that appear later are recorded too, and the topics of nodes that
  come up just after the recorder are subscribed while their writers' history (transient-local)
  still holds the loop's first frames. ``/rosout`` and ``/parameter_events`` are always recorded
  (unless ``--exclude`` names them);
  other topics pass the ``include``/``exclude`` regular expressions (``re.search`` on the full name);
  hidden topics (a name part starting with ``_``) are skipped.
- Subscriptions are raw: the CDR bytes received are written as they are, never re-encoded. log
  time is the DDS receive time, publish time the source timestamp (rmw message info). The recorder
  takes messages in its own wait-set loop, draining every ready subscription per wake-up (one
  wake-up of the DDS stack for all of them), at most once every 5 ms: rclpy's EventsExecutor cannot
  deliver message info in Kilted, and the SingleThreadedExecutor is too slow. What one wake-up took
  is written in receive order (log time), so a tool that streams the file in order never sees time
  run backwards.
- QoS: keep-last ``qos_depth`` (default 10,000, 10 s at 1 kHz), reliable unless every publisher is
  best-effort, transient-local when every publisher is (so a late recorder still gets the loop
  topics' last frames). The publishers' offered QoS are stored in the channel metadata.
- Lag: how far the recorder may fall behind without losing a message is two depths: the writers'
  history (100 frames of every array topic, 0.4 s at 250 Hz: 100 messages of a loop topic, 2
  batches of telemetry) bridges a late receipt (its DDS threads waited for a core), its own queue
  (``qos_depth``) a late take. Both lags' maxima are in the report rows (``delivery_lag_ms``, ``take_lag_ms``), and a line is printed at stop
  for a topic where either held more than half of its depth. Under ``soul-ao up --rt-priority P`` the
  recorder runs SCHED_FIFO at ``P - 5`` (parameters ``rt_priority``, ``cpus``): below the loop
  nodes, which it never delays, above everything else on the machine.
- Types: any type whose definition is in the installed ROS ``.msg`` files (``msg_defs/`` without
  ROS) or in rosbags' Kilted typestore and whose Python message class imports; any other type is
  skipped with a warning naming topic and type.
- At stop (SIGINT, SIGTERM, ``stop_after``) the bag is finished (summary, ``metadata.yaml``) and a
  report is printed per topic: messages recorded and, for frame-convention topics, frames published
  (last - first + 1 of the frame index), missing and repeated frames, and of the missing ones those never
  published (the node skipped them) and those published but not recorded (data loss), told apart by
  the writers' sequence numbers (:mod:`soul_ao.nodes.publication_gaps`). The report is also stored in
  ``metadata.yaml`` ``custom_data`` (key ``soul_ao.recorder.report``, YAML).
- The run record (configuration, composition, calibration, every node's parameters at the start) is
  written into the bag, with checkpoints of it and of the report every 2 s
  (:mod:`soul_ao.nodes.recorder_run`, :mod:`soul_ao.bag.run_info`).
- The node's parameter services are served by the same take loop (``soul-ao param get recorder
  output`` answers); the recorder's parameters are read-only (they are read once, at start).
- When the process that started it dies (:mod:`soul_ao.nodes.parent_watch`), the recorder
  records ``LAUNCHER_GONE_LINGER_S`` more (the loop nodes' last telemetry), then stops as on SIGTERM.
- A path that cannot be created or written, or a write that fails (disk full), stops the recorder at
  once with exit code 2 and a message naming the file; what was written before stays readable
  (``soul-ao bag repair``).
"""

from __future__ import annotations

import argparse
import importlib
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, NoReturn, Sequence

import yaml

from soul_ao.bag import schemas
from soul_ao.bag.writer import BagWriter, qos_profile
from soul_ao.errors import BagError, SoulAOError
from soul_ao.frame_messages import FrameTracker
from soul_ao.nodes import exit_codes, scheduling
from soul_ao.nodes.parent_watch import end_with_parent
from soul_ao.nodes.publication_gaps import PublicationGaps

SYSTEM_TOPICS = ("/rosout", "/parameter_events")
#: Shortest time between two take rounds [s]: messages arriving meanwhile wait in the readers' queues
#: (qos_depth deep) and are all taken in the next round, so the recorder pays one wake-up per round,
#: not one per message (their log time is the DDS receive time, not the take time).
TAKE_PERIOD_S = 0.005
#: Seconds after the start during which topics are discovered every STARTUP_DISCOVERY_PERIOD_S.
STARTUP_DISCOVERY_S = 10.0
STARTUP_DISCOVERY_PERIOD_S = 0.02
DEFAULT_QOS_DEPTH = 10_000
REPORT_KEY = "soul_ao.recorder.report"
#: Seconds the recorder records on once its launcher is gone (the loop nodes, stopping too, publish
#: their last telemetry batches meanwhile), before it finishes the bag.
LAUNCHER_GONE_LINGER_S = 2.0


def default_output() -> str:
    """``bags/soul_<YYYYmmdd_HHMMSS>`` relative to the working directory."""
    return str(Path("bags") / f"soul_{datetime.now().strftime('%Y%m%d_%H%M%S')}")


def frames_of_cdr(data: bytes) -> tuple[int, int] | None:
    """(first frame, frame count) of a soul_ao Float32MultiArray from its CDR bytes, or None.

    Cheap: reads the first dimension only (its label from offset 12, after header, dim count and
    string length; then its size, after the label's alignment padding). A telemetry batch holds
    ``count`` frames, a loop topic's message one.
    """
    if len(data) < 16 or data[:2] != b"\x00\x01" or data[4:8] == b"\x00\x00\x00\x00":
        return None
    n = int.from_bytes(data[8:12], "little")
    label = data[12 : 12 + n - 1]
    if not label.startswith(b"frame="):
        return None
    size_at = 12 + n + (-n % 4)
    if len(data) < size_at + 4:
        return None
    try:
        return int(label[6:]), int.from_bytes(data[size_at : size_at + 4], "little")
    except ValueError:
        return None


@dataclass
class TopicStats:
    """What the recorder saw on one topic."""

    name: str
    type_name: str
    recorded: int = 0           #: messages
    frames: int = 0             #: frames in them (a telemetry batch holds several)
    bytes: int = 0
    tracker: FrameTracker | None = None
    gaps: PublicationGaps | None = None     #: missing frames: never published, or lost (by sequence number)
    writer_depth: int = 0       #: the smallest history its publishers keep (messages; 0 = unknown)
    delivery_lag_ns: int = 0    #: longest publish -> DDS receipt in the recorder (the writers' history bridges it)
    take_lag_ns: int = 0        #: longest receipt -> take (the recorder's own queue, qos_depth deep, bridges it)

    def row(self) -> dict[str, Any]:
        """One report row: messages recorded and, for frame topics, frames recorded, frames published
        (from the frame index: every ``every``-th frame from first to last), missing, repeated."""
        out: dict[str, Any] = {"topic": self.name, "type": self.type_name, "recorded": self.recorded, "bytes": self.bytes}
        t = self.tracker
        if t is not None and t.first_frame is not None and t.last_frame is not None:
            out.update(
                first_frame=t.first_frame,
                last_frame=t.last_frame,
                every=t.step or 1,
                frames=self.frames,
                published=(t.last_frame - t.first_frame) // (t.step or 1) + 1,
                missing=t.missing,
                repeated=t.repeated,
                out_of_order=t.out_of_order,
            )
            if self.gaps is not None:
                out.update(self.gaps.row())
        if self.recorded:
            out.update(delivery_lag_ms=round(self.delivery_lag_ns * 1e-6, 3),
                       take_lag_ms=round(self.take_lag_ns * 1e-6, 3))
        return out

    def lag_warning(self, duration_s: float, qos_depth: int) -> str | None:
        """A line when the recorder came within half of losing messages on this topic: a lag that held
        more than half of the writers' history (delivery) or of its own queue (take) in messages."""
        if self.recorded < 2 or duration_s <= 0:
            return None
        rate = self.recorded / duration_s                      # messages per second
        for what, lag_ns, depth in (("delivery", self.delivery_lag_ns, self.writer_depth),
                                    ("take", self.take_lag_ns, qos_depth)):
            held = lag_ns * 1e-9 * rate
            if depth and held > 0.5 * depth:
                return (f"recorder: {self.name}: {what} lag up to {lag_ns * 1e-6:.0f} ms = ~{held:.0f} messages, more "
                        f"than half of the {depth} kept for it: close to losing messages (give the recorder a core "
                        f"or a priority: --rt-priority)")
        return None


@dataclass
class RecorderOptions:
    """Recorder settings (see the module docstring)."""

    output: str = ""
    include: str = ""
    exclude: str = ""
    max_bag_size: int = 0
    max_bag_duration: float = 0.0
    compression: str = "none"
    stop_after: float = 0.0
    discovery_period: float = 0.5
    qos_depth: int = DEFAULT_QOS_DEPTH
    chunk_size: int = 768 * 1024
    rt_priority: int = 0        #: SCHED_FIFO priority (0: normal); LoopGraph sets it below the loop nodes'
    cpus: str = ""              #: CPU list to pin to ("": any)
    extra: dict[str, Any] = field(default_factory=dict)


def format_report(rows: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of the per-topic report."""
    table = [("topic", "recorded", "frames", "published", "missing", "repeated", "not_published", "lost", "type")]
    for r in rows:
        table.append(
            (
                r["topic"],
                str(r["recorded"]),
                str(r.get("frames", "n/a")),
                str(r.get("published", "n/a")),
                str(r.get("missing", "n/a")),
                str(r.get("repeated", "n/a")),
                str(r.get("not_published", "n/a")),
                str(r.get("lost", "n/a")),
                r["type"],
            )
        )
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in table)


def _duration_dict(d: Any) -> dict[str, int]:
    ns = int(d.nanoseconds) if hasattr(d, "nanoseconds") else 0
    if ns <= 0 or ns >= 9223372036854775807:
        return {"sec": 9223372036, "nsec": 854775807}
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def qos_to_dict(qos: Any) -> dict[str, Any]:
    """rclpy QoSProfile -> rosbag2 version-9 offered QoS mapping."""
    def name(policy: Any) -> str:
        return str(policy.name).lower() if hasattr(policy, "name") else str(policy)

    out = qos_profile(
        history=name(qos.history),
        depth=int(qos.depth),
        reliability=name(qos.reliability),
        durability=name(qos.durability),
        liveliness=name(qos.liveliness),
        avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions),
    )
    out["deadline"] = _duration_dict(qos.deadline)
    out["lifespan"] = _duration_dict(qos.lifespan)
    out["liveliness_lease_duration"] = _duration_dict(qos.liveliness_lease_duration)
    return out


def type_support(type_name: str) -> tuple[type, str, str | None]:
    """(message class, ros2msg definition, RIHS01 hash or None) of ``type_name``.

    The definition comes from the installed .msg files (``msg_defs/`` without ROS) first, else from
    rosbags' Kilted typestore.

    Raises:
        BagError: no definition, or no importable Python class, for the type.
    """
    type_name = schemas.normalize_type(type_name)
    pkg, ns, name = type_name.split("/")
    try:
        cls = getattr(importlib.import_module(f"{pkg}.{ns}"), name)
    except (ImportError, AttributeError) as err:
        raise BagError(f"type {type_name}: no Python message class ({err})") from err
    try:
        return cls, schemas.message_definition(type_name), schemas.type_hash(type_name)
    except BagError:
        pass
    try:
        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(Stores.ROS2_KILTED)
        text, _ = store.generate_msgdef(type_name, ros_version=2)
        digest = store.hash_rihs01(type_name)
    except Exception as err:  # rosbags raises its own errors for unknown types
        raise BagError(f"type {type_name}: no .msg definition installed nor in msg_defs/, "
                       f"nor in rosbags' typestore ({err})") from err
    return cls, text, digest


class Recorder:
    """The recorder node: an rclpy Node, raw subscriptions, a :class:`BagWriter` and a take loop.

    Raises (at construction):
        BagError: the bag path cannot be created.
    """

    def __init__(self, options: RecorderOptions, node: Any, local_topics: Any = ()) -> None:
        self.options = options
        #: topics a node of this process publishes (composed: handed over by the intra-process bus,
        #: see :meth:`record_local`), recorded without a DDS reader
        self.local_topics = local_topics
        self._local_taken: list[tuple[int, str, bytes, int, int]] = []
        self._local_seq: dict[str, int] = {}
        self.node = node
        self.log = node.get_logger()
        self._include = re.compile(options.include) if options.include else None
        self._exclude = re.compile(options.exclude) if options.exclude else None
        self.output = options.output or default_output()
        self.writer = BagWriter(
            self.output,
            max_bag_size_bytes=options.max_bag_size,
            max_bag_duration_s=options.max_bag_duration,
            compression=options.compression,
            chunk_size=options.chunk_size,
        )
        self.stats: dict[str, TopicStats] = {}
        self.subscriptions: dict[str, Any] = {}
        self._skipped: set[str] = set()
        self._wait_set: Any = None
        self._stop = False
        self._next_discovery = 0.0
        self._started: float | None = None
        self._ended: float | None = None
        self.error: BaseException | None = None
        #: the run record and its checkpoints (:mod:`soul_ao.nodes.recorder_run`), None: not written
        self.run: Any = None

    # -- discovery -------------------------------------------------------------------------------
    def wanted(self, topic: str) -> bool:
        """True when ``topic`` passes the filters (system topics always, unless excluded)."""
        if self._exclude is not None and self._exclude.search(topic):
            return False
        if topic in SYSTEM_TOPICS:
            return True
        if any(part.startswith("_") for part in topic.split("/")):
            return False
        return self._include is None or bool(self._include.search(topic))

    def discover(self) -> int:
        """Subscribe to every new wanted topic; return how many were added."""
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        added = 0
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.stats or topic in self._skipped or not self.wanted(topic):
                continue
            type_name = types[0]
            if len(types) > 1:
                self.log.warning(f"topic {topic} has several types {types}; recording {type_name}")
            try:
                cls, definition, digest = type_support(type_name)
            except BagError as err:
                self._skipped.add(topic)
                self.log.warning(f"not recording topic {topic}: {err}")
                continue
            infos = self.node.get_publishers_info_by_topic(topic)
            if not infos and topic not in SYSTEM_TOPICS:
                continue  # only subscribers so far: wait for a publisher (its QoS is needed)
            offered = [qos_to_dict(i.qos_profile) for i in infos]
            hashes = {str(i.topic_type_hash) for i in infos if str(getattr(i, "topic_type_hash", "")).startswith("RIHS01_")}
            if len(hashes) == 1:
                digest = hashes.pop()
            best_effort = bool(infos) and all(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos)
            latched = bool(infos) and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=self.options.qos_depth,
                reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
            )
            self.writer.add_topic(topic, type_name, qos_profiles=offered or [qos_profile()], type_hash=digest or None,
                                  definition=definition)
            stats = TopicStats(topic, schemas.normalize_type(type_name),
                               writer_depth=min((i.qos_profile.depth for i in infos
                                                 if i.qos_profile.history == HistoryPolicy.KEEP_LAST), default=0))
            if stats.type_name == schemas.FLOAT32_MULTI_ARRAY:
                stats.tracker = FrameTracker(topic, infer_step=True)
                stats.gaps = PublicationGaps()
            self.stats[topic] = stats
            if topic in self.local_topics:      # published in this process: handed over, not taken from DDS
                self.log.info(f"recording {topic} ({type_name}, in process)")
                added += 1
                continue
            self.subscriptions[topic] = self.node.create_subscription(cls, topic, lambda _msg: None, qos, raw=True)
            self.log.info(f"recording {topic} ({type_name})")
            added += 1
        if added:
            self._wait_set = None
        return added

    # -- the take loop ---------------------------------------------------------------------------
    def stop(self, *_: Any) -> None:
        """Ask the take loop to finish (signal handler)."""
        self._stop = True

    def _make_wait_set(self) -> Any:
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        n_services = len(list(self.node.services))
        ws = _rclpy.WaitSet(len(self.subscriptions), 0, 0, 0, n_services, 0, self.node.context.handle)
        return ws

    @staticmethod
    def _serve(service: Any) -> None:
        """Answer one waiting request of one of the node's services (its parameter services)."""
        with service.handle:
            request, header = service.handle.service_take_request(service.srv_type.Request)
        if header is not None:
            service.send_response(service.callback(request, service.srv_type.Response()), header)

    def _take(self, topic: str, sub: Any, taken: list[tuple[int, str, bytes, int, int]]) -> None:
        """Append every message waiting on ``sub`` to ``taken`` as (log ns, topic, data, publish ns, seq)."""
        stats = self.stats[topic]
        with sub.handle:
            while True:
                message = sub.handle.take_message(sub.msg_type, True)
                if message is None:
                    return
                data, info = message
                log_ns = info.get("received_timestamp") or time.time_ns()
                pub_ns = info.get("source_timestamp") or log_ns
                seq = int(info.get("publication_sequence_number") or 0) & 0xFFFFFFFF
                self._note(stats, taken, (log_ns, topic, data, pub_ns, seq), info)

    @staticmethod
    def _note(stats: TopicStats, taken: list[tuple[int, str, bytes, int, int]],
              message: tuple[int, str, bytes, int, int], info: dict[str, Any]) -> None:
        """Queue one message for writing and count it in its topic's report (``info``: the rmw's, whose
        writer GID and sequence number tell frames never published from frames lost)."""
        log_ns, _topic, data, pub_ns, _seq = message
        taken.append(message)
        stats.delivery_lag_ns = max(stats.delivery_lag_ns, log_ns - pub_ns)
        stats.take_lag_ns = max(stats.take_lag_ns, time.time_ns() - log_ns)
        stats.recorded += 1
        stats.bytes += len(data)
        if stats.tracker is not None:
            frames = frames_of_cdr(data)
            if frames is not None:
                stats.frames += frames[1]
                for frame in range(frames[0], frames[0] + frames[1]):
                    stats.tracker.observe(frame)
                number = info.get("publication_sequence_number")
                if stats.gaps is not None and number:     # the rmw numbers its messages
                    writer = bytes((info.get("publisher_gid") or {}).get("data") or b"")
                    stats.gaps.observe(writer, int(number), frames[0], frames[1], stats.tracker.step or 1)

    def records(self, topic: str) -> bool:
        """Whether ``topic`` (resolved) is being recorded (its first message will be)."""
        return topic in self.stats

    def record_local(self, topic: str, data: bytes, published_ns: int) -> None:
        """One message a node of this process has just published (the intra-process bus calls this):
        the same CDR bytes as on DDS, log and publish time its publication."""
        stats = self.stats.get(topic)
        if stats is None:
            return                      # not recorded (filtered), or published before discovery
        seq = self._local_seq[topic] = self._local_seq.get(topic, 0) + 1
        self._note(stats, self._local_taken, (published_ns, topic, data, published_ns, seq),
                   {"publication_sequence_number": seq, "publisher_gid": {"data": b"intra-process"}})

    def _write(self, taken: list[tuple[int, str, bytes, int, int]]) -> None:
        """Write what was taken, in receive order."""
        taken.sort(key=lambda m: m[0])
        write = self.writer.write
        for log_ns, topic, data, pub_ns, seq in taken:
            write(topic, data, log_ns, pub_ns, seq)

    def duration_s(self) -> float:
        """Seconds from the start of the take loop to now (or to its end)."""
        return (self._ended or time.monotonic()) - (self._started or time.monotonic())

    def spin(self) -> None:
        """Discover and record until :meth:`stop`, ``stop_after`` or a write error (re-raised)."""
        self.start()
        while not self._stop:
            round_start = time.monotonic()
            if self.options.stop_after > 0 and round_start - self._started >= self.options.stop_after:
                break
            self.take_round(50_000_000)     # 50 ms: signals and discovery are served at least this often
            rest = TAKE_PERIOD_S - (time.monotonic() - round_start)
            if rest > 0 and not self._stop:
                time.sleep(rest)
        self._ended = time.monotonic()

    def start(self) -> None:
        """First discovery; says where the bag goes."""
        self._started = time.monotonic()
        self.discover()
        print(f"recorder: recording to {self.output}", flush=True)

    def take_round(self, wait_ns: int) -> None:
        """One round: discovery when due, every message waiting on every reader (waiting up to
        ``wait_ns`` for the first), the parameter services, and what was handed over in process;
        written in receive order."""
        now = time.monotonic()
        if now >= self._next_discovery:
            self.discover()
            starting = now - (self._started or now) < STARTUP_DISCOVERY_S
            self._next_discovery = now + (min(STARTUP_DISCOVERY_PERIOD_S, self.options.discovery_period) if starting
                                          else self.options.discovery_period)
        taken, self._local_taken = self._local_taken, []
        if not self.subscriptions:
            if wait_ns and not taken:
                time.sleep(min(wait_ns * 1e-9, 0.05))
            self._write(taken)
            return
        if self._wait_set is None:
            self._wait_set = self._make_wait_set()
        ws = self._wait_set
        ws.clear_entities()
        by_pointer = {}
        for topic, sub in self.subscriptions.items():
            ws.add_subscription(sub.handle)
            by_pointer[sub.handle.pointer] = (topic, sub)
        services = {}
        for service in self.node.services:
            ws.add_service(service.handle)
            services[service.handle.pointer] = service
        with self.node.context.handle:
            ws.wait(0 if taken else wait_ns)
        for pointer in ws.get_ready_entities("subscription"):
            topic, sub = by_pointer[pointer]
            self._take(topic, sub, taken)
        self._write(taken)
        if self.run is not None:
            self.run.tick(self.writer)
        for pointer in ws.get_ready_entities("service"):
            self._serve(services[pointer])

    def drain(self) -> None:
        """Write what is still queued (after stop, before closing the bag)."""
        taken, self._local_taken = self._local_taken, []
        for topic, sub in self.subscriptions.items():
            self._take(topic, sub, taken)
        self._write(taken)

    # -- report ------------------------------------------------------------------------------------
    def report_rows(self) -> list[dict[str, Any]]:
        return [s.row() for s in sorted(self.stats.values(), key=lambda s: s.name)]

    def close(self) -> list[dict[str, Any]]:
        """Finish the bag (metadata.yaml with the report in custom_data); return the report rows."""
        rows = self.report_rows()
        self.writer.custom_data[REPORT_KEY] = yaml.safe_dump(rows, sort_keys=False)
        if self.run is not None:
            self.run.finish(self.writer)
        self.writer.close()
        return rows


def print_report(recorder: Recorder, rows: list[dict[str, Any]]) -> None:
    """What the recorder says once its bag is closed: the bag, the per-topic report, what is missing
    and where it came close to losing messages."""
    print(f"recorder: bag {recorder.output} closed", flush=True)
    print(format_report(rows), flush=True)
    print_losses(rows)
    for stats in recorder.stats.values():
        if (warning := stats.lag_warning(recorder.duration_s(), recorder.options.qos_depth)):
            print(warning, file=sys.stderr, flush=True)


def print_losses(rows: Sequence[dict[str, Any]]) -> None:
    """Say on stderr which frames were never published (not data loss) and which were lost (data loss)."""
    def listing(key: str) -> str:
        return ", ".join(f"{r['topic']} ({r[key]})" for r in rows if r.get(key))

    if listing("lost"):
        print(f"recorder: data loss: frames published but not recorded on {listing('lost')}", file=sys.stderr, flush=True)
    if listing("not_published"):
        print(f"recorder: frames never published (the nodes skipped them, e.g. behind in real time; the bag "
              f"holds every frame published) on {listing('not_published')}", file=sys.stderr, flush=True)
    unexplained = [r["topic"] for r in rows if r.get("missing") and "lost" not in r]
    if unexplained:
        print(f"recorder: frames missing (no sequence numbers to tell skipped from lost) on {', '.join(unexplained)}",
              file=sys.stderr, flush=True)


def build_arg_parser() -> argparse.ArgumentParser:
    """The recorder's command line (``ros2 run soul_ao recorder ...``)."""
    p = argparse.ArgumentParser(prog="recorder", description="record every ROS topic into a rosbag2 MCAP bag")
    add_recorder_arguments(p)
    return p


def add_recorder_arguments(p: argparse.ArgumentParser) -> None:
    """Recorder options (each also a ROS parameter); defaults None so a parameter file stands."""
    p.add_argument("-o", "--output", help="bag directory to create (default bags/soul_<timestamp>)")
    p.add_argument("--include", help="record only topics matching this regular expression (re.search)")
    p.add_argument("--exclude", help="do not record topics matching this regular expression")
    p.add_argument("--max-bag-size", type=int, help="split: start a new .mcap file at this size [bytes]")
    p.add_argument("--max-bag-duration", type=float, help="split: start a new file after this duration [s]")
    p.add_argument("--compression", choices=("none", "zstd"), help="MCAP chunk compression")
    p.add_argument("--stop-after", type=float, help="stop recording after this many seconds (0: never)")
    p.add_argument("--qos-depth", type=int, help=f"subscription history depth (default {DEFAULT_QOS_DEPTH})")
    p.add_argument("--chunk-size", type=int, help="MCAP chunk size [bytes] (a SIGKILL loses at most one chunk)")


def recorder_argv(args: argparse.Namespace) -> list[str]:
    """Command-line arguments of the recorder from parsed :func:`add_recorder_arguments` options."""
    argv: list[str] = []
    for key in ("output", "include", "exclude", "max_bag_size", "max_bag_duration", "compression", "stop_after",
                "qos_depth", "chunk_size"):
        value = getattr(args, key, None)
        if value is not None:
            argv += [f"--{key.replace('_', '-')}", str(value)]
    return argv


_PARAMS: dict[str, Any] = {
    "output": "",
    "include": "",
    "exclude": "",
    "max_bag_size": 0,
    "max_bag_duration": 0.0,
    "compression": "none",
    "stop_after": 0.0,
    "discovery_period": 0.5,
    "qos_depth": DEFAULT_QOS_DEPTH,
    "chunk_size": 768 * 1024,
    "rt_priority": 0,
    "cpus": "",
}


def options_from_node(node: Any) -> RecorderOptions:
    """Declare the recorder's parameters on ``node`` and read them into :class:`RecorderOptions`."""
    from rcl_interfaces.msg import ParameterDescriptor

    values = {}
    read_only = ParameterDescriptor(read_only=True)     # read once at start: a change would do nothing
    for name, default in _PARAMS.items():
        values[name] = node.declare_parameter(name, default, read_only).value
    opts = RecorderOptions(**values)
    if opts.compression not in ("none", "zstd"):
        raise BagError(f"parameter compression must be 'none' or 'zstd', got {opts.compression!r}")
    if opts.qos_depth < 1:
        raise BagError(f"parameter qos_depth must be >= 1, got {opts.qos_depth}")
    if opts.discovery_period <= 0:
        raise BagError(f"parameter discovery_period must be > 0 s, got {opts.discovery_period}")
    scheduling.check_priority(opts.rt_priority)
    scheduling.check_cpus(scheduling.parse_cpus(opts.cpus))
    for key in ("include", "exclude"):
        try:
            re.compile(getattr(opts, key))
        except re.error as err:
            raise BagError(f"parameter {key}: bad regular expression {getattr(opts, key)!r}: {err}") from err
    return opts


def main(args: Sequence[str] | None = None) -> NoReturn:
    """Entry point of ``ros2 run soul_ao recorder`` (and of ``soul-ao record``): ends the process with the exit code."""
    from rclpy.utilities import remove_ros_args

    from soul_ao.nodes.one_node import one_node, parameter_overrides

    argv = list(sys.argv if args is None else args)
    cli = build_arg_parser().parse_args(remove_ros_args(argv)[1:])
    code = 0
    with one_node("recorder", argv, overrides=parameter_overrides(cli)) as node:
        try:
            recorder = Recorder(options_from_node(node), node)
            from soul_ao.nodes.recorder_run import RunCapture
            recorder.run = RunCapture(node, recorder.report_rows, REPORT_KEY)
            print("recorder: scheduling: " + scheduling.apply_scheduling(
                recorder.options.rt_priority, scheduling.parse_cpus(recorder.options.cpus)), flush=True)
            signal.signal(signal.SIGINT, recorder.stop)
            signal.signal(signal.SIGTERM, recorder.stop)
            # launcher gone: the loop nodes stop too; take their last telemetry, then finish the bag
            end_with_parent(lambda: threading.Timer(LAUNCHER_GONE_LINGER_S, recorder.stop).start())
            try:
                recorder.spin()
                recorder.drain()
            except SoulAOError as err:
                recorder.error = err
                print(f"recorder: error: {err}", file=sys.stderr, flush=True)
                code = 2
            try:
                rows = recorder.close()
            except Exception as err:  # after a write error the writer may fail in other ways: report it
                print(f"recorder: error: cannot finish bag {recorder.output}: {err}", file=sys.stderr, flush=True)
                return 2
            print_report(recorder, rows)
            if code == exit_codes.FINISHED:
                exit_codes.arm_teardown_cut()       # the bag is whole: a hung ROS teardown is cut (exit 14)
        except SoulAOError as err:
            print(f"recorder: error: {err}", file=sys.stderr, flush=True)
            code = 2
    exit_codes.leave(code)      # ROS is shut down and the bag closed: no interpreter finalization (see leave)


if __name__ == "__main__":
    sys.exit(main())
