"""Plumbing shared by the four loop nodes: configuration, QoS, frame-tagged topics, live parameters.

Every node is a thin adapter over one stage of :mod:`soul_ao.stages`. This module gives them:

- the common parameters: ``config_file`` (YAML over the built-in default, ``''`` = default),
  ``overrides`` (``key=value`` strings), ``pacing`` (:data:`PACING_MODES`), ``max_frames``
  (0 = run forever), ``rt_priority`` (0 = normal scheduling, 1-99 = SCHED_FIFO) and ``cpus``
  (``"0,1"``, ``""`` = any), all read-only once the node runs (:mod:`soul_ao.nodes.scheduling`
  applies the last two to every thread of the process);
- :data:`LOOP_QOS`: reliable, keep-last 100, transient-local. Transient-local makes a publisher hand
  its last 100 messages to a subscriber that matches late: frame 0 is never lost at start-up, and a
  restarted node receives the recent frames it needs to rejoin (see :mod:`soul_ao.nodes.graph`);
- two classes of array topics (see :mod:`soul_ao.frame_messages` for the layout):
  *loop* topics, one message per frame, for what closes the loop (turbulence, slopes, commands,
  positions, ASM verdict): :meth:`LoopNode.array_publisher` / :meth:`LoopNode.publish_array`;
  *telemetry* topics, which only the recorder and observers read (modal measurement and command,
  residual modes, SR, forces), carried in batches of ``telemetry.batch_frames`` consecutive frames:
  :meth:`LoopNode.telemetry_publisher` (:class:`TelemetryBatch`). The per-message cost of the DDS
  stack (~0.15 ms to publish, ~0.2 ms per reader to take, nearly independent of the size) is then
  paid once per batch. Images that no loop stage needs every frame are published every
  ``telemetry.image_every_frames`` frames;
- raw CDR on both ends: messages are packed and unpacked by :mod:`soul_ao.frame_messages` and
  travel as ``bytes`` (no per-message Python message objects on the hot path);
- :meth:`LoopNode.subscribe_array`: parses a soul_ao Float32MultiArray, refuses a wrong shape or a
  NaN with one log line naming topic and frame (the receiver keeps its previous state), and hands
  over frame, array copy and the receive time;
- live parameters validated as a whole in ``add_on_set_parameters_callback`` (the client sees the
  reason of a refusal) and applied at the next frame boundary (:meth:`LoopNode.apply_pending`), the
  frame at which they took effect being logged and published on ``loop_events``;
- ``loop_events`` (:data:`EVENTS_QOS`) and ``loop_diagnostics`` (:data:`DIAGNOSTICS_QOS`): ``std_msgs/String`` holding one JSON object each
  (see :func:`event_message`); diagnostics once a second: frames, rate, missed/late frames, refused
  messages, processing time per frame (median, p99 in ms);
- :data:`DEFAULT_NAMESPACE`, where a node started without ``-r __ns:=`` sits.

The ``main()`` of a node's process (executor, signals, leaving) is :mod:`soul_ao.nodes.node_process`.
"""

from __future__ import annotations

import copy
import json
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from soul_ao.config import SoulConfig, load_config
from soul_ao.errors import NonFiniteError, ShapeError, SoulAOError
from soul_ao.frame_messages import HISTORY_FRAMES, decode_frames, encode_cdr, history_depth
from soul_ao.nodes import scheduling
from soul_ao.nodes.graph import LOOP_NODES
from soul_ao.nodes.pacing import PACING_MODES
from soul_ao.nodes.intra_process import IntraProcessBus, LocalSubscription

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.duration import Duration
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy_impl
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_msgs.msg import Float32MultiArray, String

#: Messages each loop-topic publisher keeps (and hands to a late-joining subscriber): the slack a slow
#: subscriber (recorder, monitor) has before a reliable keep-last publisher overwrites what it has not
#: taken yet. Telemetry and image writers keep as many frames (fewer messages: :func:`history_depth`).
LOOP_HISTORY_DEPTH = HISTORY_FRAMES
#: QoS of every loop topic (see the module docstring for why transient-local).
LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=LOOP_HISTORY_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: QoS of loop_events (keep more: events are rare and a late monitor wants them all).
EVENTS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: QoS of loop_diagnostics: reliable, keep-last 10, transient-local. A transient-local writer matches
#: readers of either durability (a reader asking transient-local of a volatile writer gets
#: "incompatible QoS" and nothing), so a subscriber built with the loop topics' QoS works, and a
#: late one gets each node's last reports at once.
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
EVENTS_TOPIC = "loop_events"
DIAGNOSTICS_TOPIC = "loop_diagnostics"
#: The loop's array topics (images apart), each of which a recorder must read from frame 0.
RECORDED_TOPICS = ("turbulence_opd", "turbulence_modes", "turbulence_variance", "slopes", "actuator_commands",
                   "actuator_positions", "asm_limits", "residual_modes", "strehl", "modal_measurement", "modal_command",
                   "actuator_forces")
#: The loop's images (recorded too, when published).
IMAGE_TOPICS = ("mirror_opd", "wfs_frame")
#: Namespace of a loop node started without ``-r __ns:=`` (a remap still wins).
DEFAULT_NAMESPACE = "/soul"
DIAGNOSTICS_PERIOD_S = 1.0


def event_message(payload: dict[str, Any]) -> String:
    """A ``std_msgs/String`` whose ``data`` is ``payload`` as compact JSON."""
    return String(data=json.dumps(payload, separators=(",", ":"), allow_nan=False, default=_jsonable))


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (tuple, list)) or hasattr(value, "__iter__"):
        return list(value)
    raise TypeError(f"not JSON-serialisable: {value!r}")


class LatencyWindow:
    """Latencies of the last ``size`` messages of one hop (ms), for median/p99 reports."""

    def __init__(self, size: int = 2000) -> None:
        self.values: deque[float] = deque(maxlen=size)

    def add(self, latency_ms: float) -> None:
        self.values.append(latency_ms)

    def summary(self) -> list[float] | None:
        if not self.values:
            return None
        a = np.fromiter(self.values, dtype=np.float64)
        return [round(float(np.median(a)), 4), round(float(np.percentile(a, 99)), 4)]


class LoopNode(Node):
    """A loop stage as a ROS 2 node (subclasses: one per stage).

    Subclasses set :attr:`LIVE_PARAMETERS` (names), declare them with :meth:`declare_live`, implement
    :meth:`validate_changes` (raise SoulAOError/ValueError to refuse) and :meth:`apply_changes`.
    """

    NODE_NAME = "soul_node"
    LIVE_PARAMETERS: tuple[str, ...] = ()
    #: The node holds its first frame for the recorder itself, while it spins (the turbulence source
    #: holds frame 0); the others are held before they spin (:func:`~soul_ao.nodes.node_process.hold_for_recorder`).
    HOLDS_FRAME_ZERO = False

    def __init__(self, *, system: Any | None = None, node_name: str | None = None,
                 bus: IntraProcessBus | None = None) -> None:
        super().__init__(node_name or self.NODE_NAME, namespace=DEFAULT_NAMESPACE)
        #: intra-process delivery to the other nodes of a composed process (None: a node alone)
        self.bus = bus
        ro = ParameterDescriptor(read_only=True)
        self.declare_parameter("config_file", "", ro)
        self.declare_parameter("overrides", Parameter.Type.STRING_ARRAY, ro)
        self.declare_parameter("pacing", "lockstep", ro)
        self.declare_parameter("max_frames", 0, ro)
        self.declare_parameter("rt_priority", scheduling.NORMAL, ro)
        self.declare_parameter("cpus", "", ro)
        #: hold the first frame for the recorder (see :meth:`unrecorded_writers`)
        self.wait_for_recorder = bool(self.declare_parameter("wait_for_recorder", False, ro).value)
        #: the topics the recorder records (``soul-ao up --include/--exclude``): what wait_for_recorder waits for
        self.recorded_topics = [str(t) for t in self.declare_parameter(
            "recorded_topics", [*RECORDED_TOPICS, *IMAGE_TOPICS], ro).value]
        config_file = str(self.get_parameter("config_file").value or "")
        # declared by type only (an empty list has no type for rcl): unset when no overrides are given
        overrides_parameter = self.get_parameter_or("overrides", None)
        overrides = [o for o in ((overrides_parameter.value if overrides_parameter else None) or []) if o]
        self.pacing = str(self.get_parameter("pacing").value)
        if self.pacing not in PACING_MODES:
            raise SoulAOError(f"parameter pacing: must be one of {', '.join(PACING_MODES)}, got {self.pacing!r}")
        #: every node but the turbulence source works the same in lockstep and paced
        self.lockstep = self.pacing != "realtime"
        self.rt_priority = scheduling.check_priority(int(self.get_parameter("rt_priority").value))
        self.cpus = scheduling.check_cpus(scheduling.parse_cpus(str(self.get_parameter("cpus").value)))
        self.max_frames = int(self.get_parameter("max_frames").value)
        if self.max_frames < 0:
            raise SoulAOError(f"parameter max_frames: must be >= 0 (0 = forever), got {self.max_frames}")
        self.config: SoulConfig = load_config(config_file or None, overrides)
        if system is None:
            from soul_ao.system import SoulSystem
            system = SoulSystem.build(self.config)
        self.system = system
        self.delay = self.config.loop.delay_frames
        self.events_pub = self.create_publisher(String, EVENTS_TOPIC, EVENTS_QOS)
        self.diag_pub = self.create_publisher(String, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self._publishers_by_topic: dict[str, Any] = {}
        self._resolved: dict[str, str] = {}         # topic -> resolved name, of this node's array topics
        self._telemetry: list[TelemetryBatch] = []
        self.batch_frames = self.config.telemetry.batch_frames
        self.image_every = self.config.telemetry.image_every_frames
        self._pending: dict[str, Any] = {}
        self._internal_set = False
        self.finished = Future()
        # Counters for the diagnostics.
        self.frames_done = 0
        self.last_frame: int | None = None
        self.missed = 0
        self.late = 0
        self.refused = 0
        self.publish_errors = 0
        self.process_ms = LatencyWindow()
        self._diag_t0 = time.monotonic()
        self._diag_frames0 = 0

    def start_timers(self) -> None:
        """Create the node's timers; called by :func:`run_node` just before spinning.

        (Kilted's EventsExecutor stops a timer that is several periods overdue when spinning starts,
        as one created before a slow start-up is: so timers are created at the last moment.)
        """
        self._diag_t0 = time.monotonic()
        self.create_timer(DIAGNOSTICS_PERIOD_S, self.publish_diagnostics)

    # --- parameters ------------------------------------------------------------------------------
    def declare_live(self, name: str, value: Any, description: str) -> None:
        self.declare_parameter(name, value, ParameterDescriptor(description=description))

    def start_parameter_callbacks(self) -> None:
        """Register validation and application callbacks (after every parameter is declared)."""
        current = self.live_values()
        try:
            self.validate_changes(current, current)
        except (SoulAOError, ValueError, TypeError) as err:
            raise SoulAOError(f"{self.get_name()}: initial parameters refused: {err}") from err
        self.apply_initial(current)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._post_set_parameters)

    def live_values(self) -> dict[str, Any]:
        """Declared values of the live parameters (applied state plus accepted, pending changes)."""
        return {name: self.get_parameter(name).value for name in self.LIVE_PARAMETERS}

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        changes = {p.name: p.value for p in parameters if p.name in self.LIVE_PARAMETERS}
        if not changes or self._internal_set:
            return SetParametersResult(successful=True)
        merged = {**self.live_values(), **changes}
        try:
            self.validate_changes(changes, merged)
        except (SoulAOError, ValueError, TypeError) as err:
            self.get_logger().warning(f"parameter change {sorted(changes)} refused: {err}")
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _post_set_parameters(self, parameters: list[Parameter]) -> None:
        if self._internal_set:
            return
        for p in parameters:
            if p.name in self.LIVE_PARAMETERS:
                self._pending[p.name] = p.value

    def set_internal(self, values: dict[str, Any]) -> None:
        """Update declared parameters from inside the node (no validation, nothing queued)."""
        self._internal_set = True
        try:
            self.set_parameters([Parameter(k, value=v) for k, v in values.items()])
        finally:
            self._internal_set = False

    def apply_pending(self, frame: int) -> None:
        """Apply the accepted parameter changes at the boundary of ``frame`` and publish the event."""
        if not self._pending:
            return
        changes, self._pending = self._pending, {}
        try:
            self.apply_changes(changes, frame)
        except (SoulAOError, ValueError) as err:  # validated before: should not happen
            self.get_logger().error(f"frame {frame}: parameter change {sorted(changes)} failed: {err}")
            self.publish_event("parameter_error", frame, changes=changes, reason=str(err))
            return
        summary = {k: (v if not isinstance(v, (list, tuple, np.ndarray)) or len(v) <= 8 else f"[{len(v)} values]")
                   for k, v in changes.items()}
        self.get_logger().info(f"frame {frame}: parameters took effect: {summary}")
        self.publish_event("parameters", frame, changes=changes)

    def apply_initial(self, values: dict[str, Any]) -> None:
        """Apply the start-up values (a parameter file may have changed them from the configuration)."""
        self.apply_changes(values, 0)

    def validate_changes(self, changes: dict[str, Any], merged: dict[str, Any]) -> None:
        """Refuse (raise) a change set; ``merged`` is the whole live state after the change."""

    def apply_changes(self, changes: dict[str, Any], frame: int) -> None:
        """Apply validated changes at the boundary of ``frame``."""

    # --- topics ----------------------------------------------------------------------------------
    def array_publisher(self, topic: str, depth: int = LOOP_HISTORY_DEPTH) -> Any:
        qos = copy.copy(LOOP_QOS)
        qos.depth = depth
        pub = self.create_publisher(Float32MultiArray, topic, qos)
        self._publishers_by_topic[topic] = pub
        self._resolved[topic] = self.resolve_topic_name(topic)
        if self.bus is not None:
            self.bus.advertise(self._resolved[topic])
        return pub

    def subscriber_count(self, topic: str) -> int:
        """Readers of this node's ``topic``: through DDS and, composed, in this process."""
        count = self._publishers_by_topic[topic].get_subscription_count()
        return count + (self.bus.local_readers(self._resolved[topic]) if self.bus is not None else 0)

    def recorder_reader(self, resolved: str) -> bool:
        """Whether ``resolved`` has a reliable DDS reader of a node other than the loop's own
        (:data:`~soul_ao.nodes.graph.LOOP_NODES`): the recorder's; a best-effort observer, the
        live view, records nothing."""
        return any(map(_records, self.get_subscriptions_info_by_topic(resolved)))

    def unrecorded_writers(self) -> list[str]:
        """This node's recorded topics (resolved) of which the recorder would miss the next message:
        no recorder reader in the ROS graph yet, or this node's writer has not matched every reader
        the graph lists. (DDS matches each writer with each reader on its own schedule, and what a
        writer published before it matched a reader reaches that reader only as its last 100
        frames: a node that starts into a running loop, respawned, would lose the frames it runs
        through meanwhile.) A topic that a recorder composed into this process records needs no
        DDS reader."""
        unread = []
        for topic, pub in self._publishers_by_topic.items():
            resolved = self._resolved[topic]
            if topic not in self.recorded_topics:
                continue
            if self.bus is not None and self.bus.recorder is not None and resolved in self.bus.published:
                if not self.bus.recorded(resolved):
                    unread.append(resolved)
                continue
            readers = self.get_subscriptions_info_by_topic(resolved)
            if not any(map(_records, readers)) or pub.get_subscription_count() < len(readers):
                unread.append(resolved)
        return unread

    def telemetry_publisher(self, topic: str, shape: tuple[int, ...], labels: Sequence[str]) -> "TelemetryBatch":
        """A telemetry topic: frames of ``shape`` published in batches of ``telemetry.batch_frames``.

        Its writer keeps the last :data:`~soul_ao.frame_messages.HISTORY_FRAMES` frames (in batches),
        as a loop topic's does: a late viewer's first batch is recent (it was 2000 frames and more:
        ``ros2 topic echo --once`` printed frame 0 of a run 20 s old). The recorder needs no more:
        ``wait_for_recorder`` holds frame 0 until it reads every topic.
        """
        self.array_publisher(topic, history_depth(self.batch_frames))
        batch = TelemetryBatch(self, topic, shape, labels, self.batch_frames)
        self._telemetry.append(batch)
        return batch

    def flush_telemetry(self) -> None:
        """Publish every partly filled telemetry batch (at the end of a run)."""
        for batch in self._telemetry:
            batch.flush()

    def image_due(self, frame: int) -> bool:
        """Whether an image no loop stage needs every frame is published for ``frame``."""
        return bool(self.image_every) and frame % self.image_every == 0

    def publish_array(self, topic: str, frame: int, array: np.ndarray, labels: Sequence[str], *,
                      batch: bool = False) -> None:
        """Publish one frame (or a batch: ``array``'s first axis is frames ``frame, frame + 1, ...``).

        A middleware refusal (e.g. a full history on an overloaded machine) is counted in the
        diagnostics and logged, and the node goes on with the next frame.
        """
        data = encode_cdr(frame, array, labels, batch=batch)
        if self.bus is not None:
            if not batch:
                self.bus.publish(self._resolved[topic], frame, array)
            self.bus.record(self._resolved[topic], data)
        try:
            self._publishers_by_topic[topic].publish(data)
        except _rclpy_impl.RCLError as err:
            self.publish_errors += 1
            if self.publish_errors == 1 or self.publish_errors % 100 == 0:
                self.get_logger().error(f"topic '{self._resolved[topic]}' frame {frame}: not published ({err}); "
                                        f"{self.publish_errors} publish errors so far")

    def subscribe_array(self, topic: str, shape: tuple[int, ...] | None,
                        handler: Callable[[int, np.ndarray, int], None]) -> Any:
        """Subscribe to a frame-tagged array topic; ``handler(frame, array copy, received_ns)``.

        A message of the wrong shape, with a bad frame label, holding a batch or with NaN/inf is
        refused with one log line naming topic and frame; the handler is not called (the node keeps
        its state). Composed (``bus``), a topic that a node of the same process publishes is
        delivered by the :class:`~soul_ao.nodes.intra_process.IntraProcessBus` instead, with the same
        checks (the DDS reader, for a topic of another process, is made at ``bus.connect()``).
        The DDS subscription is raw: the CDR bytes are decoded by
        :func:`soul_ao.frame_messages.decode_frames`, with no rclpy message object in between.
        (The EventsExecutor of Kilted cannot deliver rmw message info, so the per-hop latency from
        publish timestamps is measured by :class:`soul_ao.nodes.graph.LoopMonitor` instead.)
        """
        resolved = self.resolve_topic_name(topic)

        def callback(data: bytes) -> None:
            try:
                frame, values, _ = decode_frames(data, expected_shape=shape, topic=resolved, check_finite=True,
                                                 single=True)
            except (ShapeError, NonFiniteError) as err:
                self.refused += 1
                self.get_logger().error(f"message refused, state kept: {err}")
                return
            handler(frame, values[0].copy(), time.time_ns())

        def subscribe_dds() -> Any:
            return self.create_subscription(Float32MultiArray, topic, callback, LOOP_QOS, raw=True)

        if self.bus is None:
            return subscribe_dds()

        def refused(err: Exception) -> None:
            self.refused += 1
            self.get_logger().error(f"message refused, state kept: {err}")

        self.bus.subscribe(LocalSubscription(resolved, shape, handler, refused, subscribe_dds))
        return None

    def publish_event(self, event: str, frame: int | None, **fields: Any) -> None:
        """One JSON event on ``loop_events``: ``{"node", "event", "frame", "stamp_ns", ...}``."""
        payload = {"node": self.get_fully_qualified_name(), "event": event, "frame": frame,
                   "stamp_ns": time.time_ns(), **fields}
        self.events_pub.publish(event_message(payload))

    def next_pending(self, pending: dict[int, Any]) -> int | None:
        """The frame to process next from ``pending`` (frame -> input), or None to wait for it.

        In lock-step the node waits for frame ``next_frame``; in real time a frame that never came is
        skipped for the oldest one waiting, and the skipped frames count as missed deadlines.
        """
        k = self.next_frame
        if k not in pending:
            if self.lockstep or not pending:
                return None
            newer = min(pending)
            self.missed += newer - k
            k = self.next_frame = newer
        return k

    def frame_done(self, frame: int, started_s: float) -> None:
        self.frames_done += 1
        self.last_frame = frame
        self.process_ms.add((time.perf_counter() - started_s) * 1e3)

    def extra_diagnostics(self) -> dict[str, Any]:
        return {}

    def publish_diagnostics(self) -> None:
        now = time.monotonic()
        rate = (self.frames_done - self._diag_frames0) / max(now - self._diag_t0, 1e-9)
        self._diag_t0, self._diag_frames0 = now, self.frames_done
        payload = {"node": self.get_fully_qualified_name(), "pacing": self.pacing, "frame": self.last_frame,
                   "frames": self.frames_done, "rate_hz": round(rate, 2), "missed": self.missed,
                   "late": self.late, "refused": self.refused, "publish_errors": self.publish_errors,
                   "process_ms": self.process_ms.summary(), "scheduling": scheduling.describe_current(),
                   **self.extra_diagnostics()}
        self.diag_pub.publish(event_message(payload))

    def finish(self) -> None:
        """Stop spinning (max_frames reached), after publishing the last telemetry."""
        if not self.finished.done():
            self.flush_telemetry()
            self.publish_diagnostics()
            self.get_logger().info(f"max_frames={self.max_frames} reached after frame {self.last_frame}: stopping")
            self.finished.set_result(True)

    def wait_all_acked(self, timeout_s: float = 2.0) -> None:
        """Give subscribers the time to acknowledge what was published (before the process exits)."""
        deadline = time.monotonic() + timeout_s
        for pub in [*self._publishers_by_topic.values(), self.events_pub]:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or pub.get_subscription_count() == 0:
                continue
            pub.wait_for_all_acked(Duration(seconds=remaining))


def _records(reader: Any) -> bool:
    """Whether a subscription's info is a recorder's: reliable, of a node other than the loop's own."""
    from rclpy.qos import ReliabilityPolicy

    return reader.node_name not in LOOP_NODES and reader.qos_profile.reliability == ReliabilityPolicy.RELIABLE


class TelemetryBatch:
    """Consecutive frames of one telemetry topic, published as one message every ``size`` frames.

    A frame that does not follow the previous one (a frame skipped in real time, a rejoin) first
    publishes the frames held so far, so that a batch always holds consecutive frames.
    """

    def __init__(self, node: LoopNode, topic: str, shape: tuple[int, ...], labels: Sequence[str], size: int) -> None:
        self.node, self.topic, self.labels = node, topic, tuple(labels)
        self.values = np.zeros((max(int(size), 1), *shape), dtype=np.float32)
        self.first: int | None = None
        self.count = 0

    def add(self, frame: int, values: np.ndarray) -> None:
        if self.count and frame != self.first + self.count:
            self.flush()
        if not self.count:
            self.first = frame
        self.values[self.count] = values
        self.count += 1
        if self.count == len(self.values):
            self.flush()

    def flush(self) -> None:
        if self.count:
            self.node.publish_array(self.topic, self.first, self.values[: self.count], self.labels, batch=True)
            self.count = 0


class FrameBuffer:
    """Arrays of several inputs, keyed by frame, until a frame has them all."""

    def __init__(self, inputs: Sequence[str], keep: int = 64) -> None:
        self.inputs = tuple(inputs)
        self.data: dict[str, dict[int, np.ndarray]] = {name: {} for name in self.inputs}
        self.keep = keep

    def put(self, name: str, frame: int, array: np.ndarray) -> None:
        store = self.data[name]
        store[frame] = array
        if len(store) > self.keep:
            for old in sorted(store)[: len(store) - self.keep]:
                del store[old]

    def complete(self, frame: int, names: Sequence[str] | None = None) -> bool:
        return all(frame in self.data[n] for n in (names or self.inputs))

    def first_complete(self, names: Sequence[str] | None = None) -> int | None:
        names = tuple(names or self.inputs)
        frames = set(self.data[names[0]])
        for n in names[1:]:
            frames &= set(self.data[n])
        return min(frames) if frames else None

    def pop(self, name: str, frame: int) -> np.ndarray:
        return self.data[name].pop(frame)

    def drop_before(self, frame: int, names: Sequence[str] | None = None) -> None:
        for n in names or self.inputs:
            store = self.data[n]
            for old in [f for f in store if f < frame]:
                del store[old]
