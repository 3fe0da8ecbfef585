"""``live_view``: the running loop in Foxglove (a WebSocket server), its live parameters set from there.

Usage: ``ros2 run soul_ao live_view [--host H] [--port P] [--rate HZ] [--topics a,b,...] [--nodes a,b,...]
[--histogram-bins N] [--ros-args ...]`` (``soul-ao up --view`` starts it with the loop); each option
is also a read-only ROS parameter (``host``, ``port``, ``rate_hz``, ``topics``, ``nodes``,
``histogram_bins``). Then in Foxglove: *Open connection*, *Foxglove WebSocket*, ``ws://H:P``, and
*Import layout* ``config/foxglove_layout.json``.

What it serves (foxglove-sdk's server, subprotocol ``foxglove.sdk.v1``, the messages of
``foxglove.websocket.v1``), at most ``rate_hz`` times a second per topic, the newest frame each time:

- every topic of ``topics`` (default :data:`~soul_ao.live_messages.DEFAULT_TOPICS`) under the node's namespace, as
  ``std_msgs/msg/Float32MultiArray`` (encoding ``cdr``, schema ``ros2msg``) holding one frame in the
  soul_ao convention (``layout.dim[0]`` is ``frame=<k>``): a telemetry batch becomes its last frame;
- each 2-D one (``mirror_opd``, ``wfs_frame``, ``turbulence_opd``) also as ``<topic>/image``, a
  ``foxglove.RawImage`` (``mono8``, scaled over the image's own range, ``frame_id`` ``frame=<k>``);
- ``actuator_forces`` also as ``actuator_forces/histogram`` (JSON: actuators per force bin over the
  ASM's force limit, :func:`soul_ao.live_messages.force_histogram`);
- ``loop_events`` and ``loop_diagnostics`` as JSON, every message (while a client watches them).

Nothing is decoded, drawn or sent for a channel no client subscribes to (foxglove's ``has_sinks``).

Never slowing the loop: its readers are best-effort, volatile, keep-last 1 (the loop's writers never
wait for them, and keep nothing for them), on the telemetry and image topics only by default (the
per-frame loop topics cost their writers one more send per frame: add them with ``--topics`` if
wanted); it wakes ``rate_hz`` times a second, takes the one newest message of each topic, and sends
that (``bench/bench_live_view.py`` measures the cost).

Parameters: every parameter of the ``nodes`` (default the four loop nodes), named
``<node>.<parameter>`` (``/soul/controller.gain_scale``, as ``foxglove_bridge`` names them), read and
set through the nodes' standard parameter services (:class:`soul_ao.nodes.param_gateway.ParamHub`):
the same checks as ``soul-ao param`` (unknown name, wrong type, read-only), the node's own validation;
a refusal is sent to the client as an error status naming the node, the parameter and the reason,
and the value answered is the node's unchanged one. Changes made elsewhere (``soul-ao param``) reach
subscribed clients through ``/parameter_events``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any, NoReturn, Sequence

from soul_ao.errors import ParameterError, ShapeError, SoulAOError
from soul_ao.live_messages import (DEFAULT_HISTOGRAM_BINS, DEFAULT_TOPICS, FLOAT32_MULTI_ARRAY, FORCES_TOPIC,
                                   HISTOGRAM_SCHEMA, HISTOGRAM_SUFFIX, IMAGE_SUFFIX, JSON_OBJECT_SCHEMA, cdr_string,
                                   channel_schema, histogram_message, last_frame_cdr, raw_image)
from soul_ao.nodes import exit_codes
from soul_ao.nodes.parent_watch import end_with_parent

#: Nodes whose parameters are served by default.
DEFAULT_NODES = ("turbulence_source", "wfs_camera", "controller", "asm")
DEFAULT_RATE_HZ = 15.0
DEFAULT_PORT = 8765
EVENTS_TOPIC, DIAGNOSTICS_TOPIC = "loop_events", "loop_diagnostics"
#: Seconds between two looks for new topics (every STARTUP_DISCOVERY_PERIOD_S in the first STARTUP_DISCOVERY_S).
DISCOVERY_PERIOD_S = 1.0
STARTUP_DISCOVERY_S, STARTUP_DISCOVERY_PERIOD_S = 10.0, 0.1


@dataclass
class LiveViewOptions:
    """Settings of the live view (see the module docstring)."""

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    rate_hz: float = DEFAULT_RATE_HZ
    topics: list[str] = field(default_factory=lambda: list(DEFAULT_TOPICS))
    nodes: list[str] = field(default_factory=lambda: list(DEFAULT_NODES))
    histogram_bins: int = DEFAULT_HISTOGRAM_BINS
    force_limit_n: float = 1.0

    def check(self) -> None:
        """ParameterError naming the first impossible setting."""
        if not (0 < self.rate_hz <= 200):
            raise ParameterError(f"live_view: rate_hz must be in (0, 200] Hz (a screen's rate), got {self.rate_hz}")
        if not (0 <= self.port <= 65535):
            raise ParameterError(f"live_view: port must be in 0..65535 (0: any free port), got {self.port}")
        if self.histogram_bins < 2:
            raise ParameterError(f"live_view: histogram_bins must be >= 2, got {self.histogram_bins}")
        bad = [t for t in self.topics if not t or "/" in t.strip("/") or t.startswith("/")]
        if bad:
            raise ParameterError(f"live_view: topics are names relative to the namespace (e.g. strehl), got {bad}")


# --- parameters --------------------------------------------------------------------------------------
def split_parameter_name(name: str) -> tuple[str, str]:
    """``('/soul/controller', 'gain_scale')`` of ``'/soul/controller.gain_scale'``.

    Raises:
        ParameterError: no ``<node>.`` prefix.
    """
    dot = name.find(".", name.rfind("/") + 1)
    if not name.startswith("/") or dot < 0:
        raise ParameterError(f"parameter {name!r}: expected <node>.<parameter>, e.g. /soul/controller.gain_scale")
    return name[:dot], name[dot + 1:]


def foxglove_parameter(name: str, type_id: int, value: Any) -> Any:
    """A foxglove.Parameter of a ROS parameter value (doubles typed as such: 1.0 stays a double)."""
    from foxglove import Parameter, ParameterType

    if type_id == 0 or value is None:
        return Parameter(name)
    hint = {3: ParameterType.Float64, 8: ParameterType.Float64Array, 5: ParameterType.ByteArray}.get(int(type_id))
    if type_id == 3:
        value = float(value)
    elif type_id == 8:
        value = [float(v) for v in value]
    elif type_id == 5:
        value = bytes(value)
    elif isinstance(value, (list, tuple)):
        value = list(value)
    return Parameter(name, value=value, type=hint)


def _listener_base() -> type:
    from foxglove.websocket import ServerListener

    return ServerListener


class ParameterBridge(_listener_base()):
    """Foxglove's get/set parameters answered by the nodes' parameter services (through a ParamHub).

    ``status(message, level)`` sends a status to the clients (the server's ``publish_status``).
    """

    def __init__(self, hub: Any, nodes: Sequence[str], status: Any = None) -> None:
        self.hub = hub
        self.nodes = [hub.target(n) for n in nodes]
        self.status = status or (lambda message, level: None)
        self.refusals: list[str] = []

    def _values(self, node: str, names: Sequence[str] | None) -> list[Any]:
        client = self.hub.client(node)
        names = client.list() if names is None else list(names)
        return [foxglove_parameter(f"{node}.{n}", t, v) for n, (t, v) in client.get_typed(names).items()]

    def on_get_parameters(self, client: Any, param_names: list[str], request_id: str | None = None) -> list[Any]:
        out: list[Any] = []
        wanted = self._by_node(param_names) if param_names else {n: None for n in self.nodes}
        with self.hub.lock:
            for node, names in wanted.items():
                try:
                    out.extend(self._values(node, names))
                except ParameterError as err:
                    self._refuse(f"get parameters: {err}")
        return out

    def on_set_parameters(self, client: Any, parameters: list[Any], request_id: str | None = None) -> list[Any]:
        out: list[Any] = []
        values: dict[str, dict[str, Any]] = {}
        for p in parameters:
            try:
                node, name = split_parameter_name(p.name)
            except ParameterError as err:
                self._refuse(str(err))
                continue
            if node not in self.nodes:
                self._refuse(f"parameter {p.name!r}: node {node} is not served here "
                             f"(nodes: {', '.join(self.nodes)})")
                continue
            values.setdefault(node, {})[name] = p.get_value()
        with self.hub.lock:
            for node, changes in values.items():
                try:
                    results = self.hub.client(node).set(changes)
                    for name, accepted, reason in results:
                        if not accepted:
                            self._refuse(f"{node}: {name} = {_short(changes[name])} refused: {reason}")
                except ParameterError as err:
                    self._refuse(f"{node}: {err}")
                try:
                    out.extend(self._values(node, list(changes)))
                except ParameterError as err:
                    self._refuse(f"get parameters: {err}")
        return out

    def _by_node(self, names: Sequence[str]) -> dict[str, list[str]]:
        wanted: dict[str, list[str]] = {}
        for full in names:
            try:
                node, name = split_parameter_name(full)
            except ParameterError as err:
                self._refuse(str(err))
                continue
            if node in self.nodes:
                wanted.setdefault(node, []).append(name)
        return wanted

    def _refuse(self, message: str) -> None:
        from foxglove import StatusLevel

        self.refusals.append(message)
        self.status(message, StatusLevel.Error)


def _short(value: Any) -> str:
    if isinstance(value, (list, tuple)) and len(value) > 6:
        return f"[{len(value)} values]"
    return repr(value)


def event_parameters(event: Any, nodes: Sequence[str]) -> list[Any]:
    """foxglove.Parameters of the new and changed parameters in a ``/parameter_events`` message."""
    from rclpy.parameter import parameter_value_to_python

    if event.node not in nodes:
        return []
    out = []
    for p in [*event.new_parameters, *event.changed_parameters]:
        value = parameter_value_to_python(p.value)
        if hasattr(value, "tolist"):
            value = value.tolist()
        elif not isinstance(value, (str, bytes)) and hasattr(value, "__len__"):
            value = list(value)
        out.append(foxglove_parameter(f"{event.node}.{p.name}", int(p.value.type), value))
    return out


# --- the view ----------------------------------------------------------------------------------------
class LiveView:
    """The ROS side (readers, discovery) and the Foxglove side (server, channels) of the live view.

    Raises (at construction):
        SoulAOError: the server cannot listen on host:port.
    """

    def __init__(self, options: LiveViewOptions, node: Any) -> None:
        import foxglove
        from foxglove import Capability

        from soul_ao.nodes.param_gateway import ParamHub

        self.options, self.node = options, node
        self.log = node.get_logger()
        self.namespace = node.get_namespace().rstrip("/")
        self.period_s = 1.0 / options.rate_hz
        self.context = foxglove.Context()
        self.hub = ParamHub(namespace=self.namespace or "/", domain_id=node.context.get_domain_id(),
                            nodes=options.nodes, name="soul_ao_live_view_parameters")
        self.bridge = ParameterBridge(self.hub, options.nodes, status=self._status)
        try:
            self.server = foxglove.start_server(name="soul_ao live view", host=options.host, port=options.port,
                                                capabilities=[Capability.Parameters], server_listener=self.bridge,
                                                context=self.context)
        except Exception as err:  # foxglove raises its own error types (port in use, bad host)
            self.hub.close()
            raise SoulAOError(f"live_view: cannot serve on {options.host}:{options.port}: {err}") from err
        self.wanted = {f"{self.namespace}/{t.strip('/')}" for t in options.topics}
        self.subscriptions: dict[str, Any] = {}
        self.channels: dict[str, Any] = {}
        self.sent: dict[str, int] = {}          #: messages sent per Foxglove topic
        self.last_frame: dict[str, int] = {}
        self.derived: dict[str, list[tuple[str, str]]] = {}     #: ROS topic -> the Foxglove channels made of it
        self.bad: dict[str, str] = {}
        self._stop = False
        self._subscribe_system()

    @property
    def port(self) -> int:
        return int(self.server.port)

    def _status(self, message: str, level: Any) -> None:
        self.log.warning(message)
        self.server.publish_status(message, level)

    # -- ROS side --------------------------------------------------------------------------------
    def _subscribe_system(self) -> None:
        from rcl_interfaces.msg import ParameterEvent
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import String

        from soul_ao.nodes.base import DIAGNOSTICS_QOS, EVENTS_QOS

        for topic, qos in ((EVENTS_TOPIC, EVENTS_QOS), (DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)):
            name = f"{self.namespace}/{topic}"
            self.subscriptions[name] = self.node.create_subscription(String, name, lambda _m: None, qos, raw=True)
        events_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.VOLATILE)
        self.parameter_events = self.node.create_subscription(ParameterEvent, "/parameter_events", lambda _m: None,
                                                              events_qos)

    def discover(self) -> int:
        """Subscribe to every wanted topic that has appeared; return how many were added."""
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Float32MultiArray

        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE)
        added = 0
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.subscriptions or topic not in self.wanted:
                continue
            if FLOAT32_MULTI_ARRAY not in types:
                self.log.warning(f"not showing {topic}: type {types}, expected {FLOAT32_MULTI_ARRAY}")
                self.wanted.discard(topic)
                continue
            self.subscriptions[topic] = self.node.create_subscription(Float32MultiArray, topic, lambda _m: None,
                                                                      qos, raw=True)
            self.log.info(f"showing {topic}")
            added += 1
        return added

    @staticmethod
    def _take_all(sub: Any, raw: bool = True) -> list[Any]:
        out = []
        with sub.handle:
            while (message := sub.handle.take_message(sub.msg_type, raw)) is not None:
                out.append(message[0])
        return out

    # -- Foxglove side ---------------------------------------------------------------------------
    def channel(self, topic: str, kind: str) -> Any:
        """The Foxglove channel ``topic`` of ``kind`` (array | image | json | histogram), made once."""
        if topic not in self.channels:
            import foxglove
            from foxglove.channels import RawImageChannel

            if kind == "array":
                name, encoding, data, message_encoding = channel_schema("array")
                schema = foxglove.Schema(name=name, encoding=encoding, data=data)
                self.channels[topic] = foxglove.Channel(topic, message_encoding=message_encoding, schema=schema,
                                                        context=self.context)
            elif kind == "image":
                self.channels[topic] = RawImageChannel(topic, context=self.context)
            else:
                self.channels[topic] = foxglove.Channel(
                    topic, schema=HISTOGRAM_SCHEMA if kind == "histogram" else JSON_OBJECT_SCHEMA,
                    context=self.context)
        return self.channels[topic]

    def _send(self, topic: str, kind: str, message: Any, now_ns: int) -> None:
        self.channel(topic, kind).log(message, log_time=now_ns)
        self.sent[topic] = self.sent.get(topic, 0) + 1

    def watched(self, topic: str, kind: str) -> bool:
        """Whether a client subscribes to ``topic`` (its channel is made, and so advertised, at the first call)."""
        return bool(self.channel(topic, kind).has_sinks())

    def show_array(self, topic: str, data: bytes, now_ns: int) -> None:
        """Send the newest frame of one message of ``topic`` (and its image, histogram) to the clients
        that subscribe to them; nothing is decoded or drawn for a channel nobody watches."""
        if topic not in self.last_frame or topic in self.bad:
            pass                                    # the first message: decoded to advertise what it makes
        elif not any(self.watched(t, k) for t, k in self.derived.get(topic, ())):
            return
        try:
            frame, values, labels, one_frame = last_frame_cdr(data, topic=topic)
        except ShapeError as err:
            if self.bad.get(topic) != str(err):
                self.bad[topic] = str(err)
                self.log.error(f"not shown: {err}")
            return
        self.bad.pop(topic, None)
        self.last_frame[topic] = frame
        derived = [(topic, "array")]
        if self.watched(topic, "array"):
            self._send(topic, "array", one_frame, now_ns)
        if values.ndim == 2:
            derived.append((topic + IMAGE_SUFFIX, "image"))
            if self.watched(topic + IMAGE_SUFFIX, "image"):
                self._send(topic + IMAGE_SUFFIX, "image", raw_image(values, frame, now_ns, topic=topic), now_ns)
        if topic == f"{self.namespace}/{FORCES_TOPIC}":
            derived.append((topic + HISTOGRAM_SUFFIX, "histogram"))
            if self.watched(topic + HISTOGRAM_SUFFIX, "histogram"):
                self._send(topic + HISTOGRAM_SUFFIX, "histogram",
                           histogram_message(values, frame, self.options.force_limit_n, self.options.histogram_bins),
                           now_ns)
        self.derived[topic] = derived

    def tick(self) -> None:
        """Take the newest message of every topic and send it; forward events, diagnostics, parameters."""
        now_ns = time.time_ns()
        for topic, sub in list(self.subscriptions.items()):
            messages = self._take_all(sub)
            if not messages:
                continue
            if topic.endswith("/" + EVENTS_TOPIC) or topic.endswith("/" + DIAGNOSTICS_TOPIC):
                if not self.watched(topic, "json"):
                    continue
                for data in messages:               # rare (events) or 4 a second (diagnostics): every one
                    try:
                        self._send(topic, "json", json.loads(cdr_string(data, topic=topic)), now_ns)
                    except (ShapeError, ValueError) as err:
                        self.log.error(f"topic {topic}: not shown: {err}")
            else:
                self.show_array(topic, messages[-1], now_ns)
        changed = [p for event in self._take_all(self.parameter_events, raw=False)
                   for p in event_parameters(event, self.bridge.nodes)]
        if changed:
            self.server.publish_parameter_values(changed)

    def stop(self, *_: Any) -> None:
        self._stop = True

    def spin(self, stop_after_s: float = 0.0) -> None:
        """Discover and send until :meth:`stop` (a signal), or ``stop_after_s`` when > 0."""
        start = next_discovery = time.monotonic()
        next_tick = start
        while not self._stop:
            now = time.monotonic()
            if stop_after_s > 0 and now - start >= stop_after_s:
                break
            if now >= next_discovery:
                self.discover()
                next_discovery = now + (STARTUP_DISCOVERY_PERIOD_S if now - start < STARTUP_DISCOVERY_S
                                        else DISCOVERY_PERIOD_S)
            self.tick()
            next_tick = max(next_tick + self.period_s, time.monotonic())
            time.sleep(max(next_tick - time.monotonic(), 0.0))

    def close(self) -> None:
        self.server.stop()
        self.hub.close()


# --- command line ------------------------------------------------------------------------------------
def build_arg_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="live_view", description="the running loop in Foxglove (WebSocket server)")
    p.add_argument("--host", help="address to listen on (default 127.0.0.1; 0.0.0.0: every interface)")
    p.add_argument("--port", type=int, help=f"port (default {DEFAULT_PORT}; 0: any free port)")
    p.add_argument("--rate", dest="rate_hz", type=float, help=f"messages per topic per second (default {DEFAULT_RATE_HZ:g})")
    p.add_argument("--topics", type=lambda s: [t for t in s.split(",") if t],
                   help=f"topics to show, comma-separated (default {','.join(DEFAULT_TOPICS)})")
    p.add_argument("--nodes", type=lambda s: [n for n in s.split(",") if n],
                   help=f"nodes whose parameters are served (default {','.join(DEFAULT_NODES)})")
    p.add_argument("--histogram-bins", type=int, help=f"bins of the force histogram (default {DEFAULT_HISTOGRAM_BINS})")
    return p


_PARAMS: dict[str, Any] = {"host": "127.0.0.1", "port": DEFAULT_PORT, "rate_hz": DEFAULT_RATE_HZ,
                           "topics": list(DEFAULT_TOPICS), "nodes": list(DEFAULT_NODES),
                           "histogram_bins": DEFAULT_HISTOGRAM_BINS}


def options_from_node(node: Any) -> LiveViewOptions:
    """Declare the live view's parameters on ``node`` (read-only) and read them; the force limit comes
    from the loop's configuration (``config_file``, ``overrides``: the graph's common parameters)."""
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.parameter import Parameter

    from soul_ao.config import load_config

    ro = ParameterDescriptor(read_only=True)
    values = {name: node.declare_parameter(name, default, ro).value for name, default in _PARAMS.items()}
    config_file = str(node.declare_parameter("config_file", "", ro).value or "")
    overrides = node.declare_parameter("overrides", Parameter.Type.STRING_ARRAY, ro).value or []
    config = load_config(config_file or None, [o for o in overrides if o])
    options = LiveViewOptions(host=str(values["host"]), port=int(values["port"]), rate_hz=float(values["rate_hz"]),
                              topics=[str(t) for t in values["topics"]], nodes=[str(n) for n in values["nodes"]],
                              histogram_bins=int(values["histogram_bins"]), force_limit_n=config.asm.force_limit_n)
    options.check()
    return options


def main(args: Sequence[str] | None = None) -> NoReturn:
    """Entry point of ``ros2 run soul_ao live_view``; ends the process with the exit code."""
    from rclpy.utilities import remove_ros_args

    from soul_ao.nodes.base import DEFAULT_NAMESPACE
    from soul_ao.nodes.one_node import one_node, parameter_overrides

    argv = list(sys.argv if args is None else args)
    cli = build_arg_parser().parse_args(remove_ros_args(argv)[1:])
    code = 0
    with one_node("live_view", argv, namespace=DEFAULT_NAMESPACE, overrides=parameter_overrides(cli)) as node:
        view = None
        try:
            view = LiveView(options_from_node(node), node)
            signal.signal(signal.SIGINT, view.stop)
            signal.signal(signal.SIGTERM, view.stop)
            end_with_parent(view.stop)              # its launcher gone: stop as on SIGTERM
            host = view.options.host
            print(f"live_view: serving ws://{host}:{view.port} ({view.options.rate_hz:g} messages/s per topic, "
                  f"namespace {view.namespace or '/'}); in Foxglove: Open connection > Foxglove WebSocket", flush=True)
            view.spin()
            print("live_view: sent " + ", ".join(f"{t} {n}" for t, n in sorted(view.sent.items())), flush=True)
            exit_codes.arm_teardown_cut()           # served to the end: a hung ROS teardown is cut (exit 14)
        except SoulAOError as err:
            print(f"live_view: error: {err}", file=sys.stderr, flush=True)
            code = 2
        finally:
            if view is not None:
                view.close()
    exit_codes.leave(code)      # ROS is shut down: no interpreter finalization (see leave)


if __name__ == "__main__":
    sys.exit(main())
