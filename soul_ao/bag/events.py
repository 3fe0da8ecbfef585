"""Parameter changes recorded in a bag: ``/parameter_events`` and the graph's ``loop_events`` topic.

``/parameter_events`` (``rcl_interfaces/msg/ParameterEvent``) carries every declaration and change of
every node's parameters, stamped in ROS time; ``<ns>/loop_events`` (``std_msgs/msg/String``, one
JSON object per message, ``{"node", "event", "frame", "stamp_ns", ...}``) carries the loop frame at
which a change took effect (``event == "parameters"``, ``changes = {name: value}``). Both are read
into one timeline of :class:`ParameterChange`, sorted by time, from which :func:`controller_state`
gives the controller's gain and forgetting factor in effect at a frame or at the end.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from soul_ao.errors import BagError

PARAMETER_EVENTS = "/parameter_events"
#: Source of the parameters the recorder asked each node for at the start (the bag's run record).
RECORDED_AT_START = "recorder:start"
#: Sources of a node's starting values: the recorder's question, or a declaration it saw.
START_SOURCES = (RECORDED_AT_START, "parameter_events:new")
CONTROLLER_PARAMETERS = ("gain", "forgetting_factor", "gain_scale", "n_controlled", "loop_closed")

# rcl_interfaces/msg/ParameterType
_PARAMETER_VALUE_FIELDS = {
    1: "bool_value", 2: "integer_value", 3: "double_value", 4: "string_value", 5: "byte_array_value",
    6: "bool_array_value", 7: "integer_array_value", 8: "double_array_value", 9: "string_array_value",
}


@dataclass(frozen=True)
class ParameterChange:
    """One parameter declared or changed.

    Attributes:
        time_ns: log time of the message carrying it (ns since the epoch).
        node: fully qualified node name.
        name: parameter name.
        value: the new value (python scalar or list).
        frame: loop frame at which it took effect (loop_events), or None (parameter_events).
        source: ``'parameter_events'`` (declared: ``'parameter_events:new'``), ``'loop_events'``, or
            ``'recorder:start'`` (the value the node gave the recorder at the start, :mod:`soul_ao.bag.run_info`).
    """

    time_ns: int
    node: str
    name: str
    value: Any
    frame: int | None
    source: str

    def value_summary(self, max_items: int = 4) -> str:
        """The value, arrays shortened to their first items, length and range."""
        v = self.value
        if isinstance(v, (list, tuple, np.ndarray)):
            a = np.asarray(v)
            if a.size > max_items and a.dtype.kind in "fiu":
                return f"[{a.size} values, {a.min():.4g}..{a.max():.4g}]"
            return "[" + ", ".join(str(x) for x in list(v)[:max_items]) + (", ..." if len(v) > max_items else "") + "]"
        return repr(v)


def parameter_value(value: Any) -> Any:
    """The Python value of an rcl_interfaces/msg/ParameterValue (None when not set)."""
    field = _PARAMETER_VALUE_FIELDS.get(int(value.type))
    if field is None:
        return None
    v = getattr(value, field)
    if isinstance(v, np.ndarray):
        return v.tolist()
    return list(v) if isinstance(v, (list, tuple)) else v


def read_parameter_timeline(path: str | os.PathLike[str]) -> list[ParameterChange]:
    """All parameter declarations and changes in the bag, sorted by log time.

    Read when present: the parameters of every node at the start from the bag's run record
    (:data:`RECORDED_AT_START`, stamped with the time each node answered), ``/parameter_events`` and
    every topic ending in ``loop_events``. A bag with none of them gives an empty list.

    Raises:
        BagError: the bag is unreadable.
    """
    from soul_ao.bag.cdr import decode_message
    from soul_ao.bag.reader import iter_raw, open_bag
    from soul_ao.bag.run_info import read_run

    info = open_bag(path)
    topics = [t for t in info.topics if t == PARAMETER_EVENTS or t.endswith("/loop_events")]
    out: list[ParameterChange] = []
    run = read_run(path)
    if run is not None:
        for node, values in run.parameters.items():
            t = int(run.parameters_time_ns.get(node, info.start_time_ns))
            out.extend(ParameterChange(t, node, name, value, None, RECORDED_AT_START) for name, value in values.items())
    if not topics:
        out.sort(key=lambda c: c.time_ns)
        return out
    for topic, log_ns, raw in iter_raw(path, topics):
        if topic == PARAMETER_EVENTS:
            msg = decode_message(raw, info.topics[topic].type_name)
            node = msg.node
            for kind, params in (("new", msg.new_parameters), ("changed", msg.changed_parameters)):
                for p in params:
                    out.append(ParameterChange(int(log_ns), node, p.name, parameter_value(p.value), None,
                                               f"parameter_events:{kind}"))
        else:
            msg = decode_message(raw, info.topics[topic].type_name)
            try:
                event = json.loads(msg.data)
            except (ValueError, AttributeError):
                continue
            if not isinstance(event, dict) or event.get("event") != "parameters":
                continue
            for name, value in (event.get("changes") or {}).items():
                frame = event.get("frame")
                out.append(ParameterChange(int(log_ns), str(event.get("node", "")), str(name), value,
                                           int(frame) if frame is not None else None, "loop_events"))
    out.sort(key=lambda c: c.time_ns)
    return out


@dataclass(frozen=True)
class ControllerState:
    """Controller parameters in effect: per-mode effective gain (gain x gain_scale), f, where from."""

    gain: np.ndarray
    forgetting_factor: np.ndarray
    source: str
    last_change_frame: int | None = None
    last_change_time_ns: int | None = None


def controller_state(
    timeline: list[ParameterChange],
    default_gain: np.ndarray | None,
    default_forgetting: np.ndarray | None,
    *,
    node_suffix: str = "controller",
) -> ControllerState:
    """Gain and forgetting factor of the controller at the end of the timeline.

    Starts from the defaults (the configuration) and applies, in time order, the controller node's
    ``gain``, ``forgetting_factor`` and ``gain_scale`` values of ``timeline``.

    Raises:
        BagError: no value at all (neither recorded nor given as default).
    """
    gain = None if default_gain is None else np.asarray(default_gain, np.float64)
    ff = None if default_forgetting is None else np.asarray(default_forgetting, np.float64)
    scale = 1.0
    sources = {"config"} if gain is not None else set()
    last_frame = last_time = None
    for c in timeline:
        if not c.node.rstrip("/").endswith(node_suffix):
            continue
        if c.name == "gain" and isinstance(c.value, (list, tuple)):
            gain = np.asarray(c.value, np.float64)
        elif c.name == "forgetting_factor" and isinstance(c.value, (list, tuple)):
            ff = np.asarray(c.value, np.float64)
        elif c.name == "gain_scale" and isinstance(c.value, (int, float)):
            scale = float(c.value)
        else:
            continue
        sources.add(c.source.split(":")[0])
        if c.frame is not None:
            last_frame = c.frame
        last_time = c.time_ns
    if gain is None or ff is None:
        raise BagError("no controller gain/forgetting factor recorded and none given (use --config/--profile)")
    n = min(gain.size, ff.size)
    return ControllerState(gain[:n] * scale, ff[:n], "+".join(sorted(sources)), last_frame, last_time)


#: Parameters every rclpy node declares for ROS itself (not the loop's).
ROS_INTERNAL_PARAMETERS = ("use_sim_time", "start_type_description_service")


@dataclass(frozen=True)
class RunChange:
    """A parameter change made during the run: when it was set and the frame it took effect at.

    Attributes:
        node, name, value: what changed.
        set_time_ns: log time of the ``/parameter_events`` change (the set), or None if not recorded.
        effect_time_ns: log time of the ``loop_events`` entry (the frame boundary), or None.
        frame: loop frame at which it took effect, or None (not a loop parameter, or not recorded).
    """

    node: str
    name: str
    value: Any
    set_time_ns: int | None
    effect_time_ns: int | None
    frame: int | None

    @property
    def time_ns(self) -> int:
        return self.set_time_ns if self.set_time_ns is not None else int(self.effect_time_ns or 0)

    def value_summary(self) -> str:
        return ParameterChange(0, self.node, self.name, self.value, self.frame, "").value_summary()


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(np.array_equal(np.asarray(a, dtype=object), np.asarray(b, dtype=object))) or a == b
    except Exception:  # noqa: BLE001 - unlike values
        return False


def split_timeline(timeline: list[ParameterChange]) -> tuple[list[ParameterChange], list[RunChange]]:
    """(starting values, changes during the run) of a timeline.

    Starting values: what each node gave the recorder at the start, else the declarations
    (``parameter_events:new``), once per node and name, ROS-internal parameters (:data:`ROS_INTERNAL_PARAMETERS`)
    left out. Changes: each ``/parameter_events`` change paired with
    the ``loop_events`` entry of the same node, name and value that followed it (the frame it took
    effect at); a loop_events entry without a recorded set, or a set never applied, stands alone.
    """
    seen: set[tuple[str, str]] = set()
    starting = []
    for c in sorted((c for c in timeline if c.source in START_SOURCES and c.name not in ROS_INTERNAL_PARAMETERS),
                    key=lambda c: START_SOURCES.index(c.source)):
        if (c.node.rstrip("/"), c.name) not in seen:
            seen.add((c.node.rstrip("/"), c.name))
            starting.append(c)
    starting.sort(key=lambda c: c.time_ns)
    sets = [c for c in timeline if c.source == "parameter_events:changed"]
    effects = [c for c in timeline if c.source == "loop_events"]
    used: set[int] = set()
    changes: list[RunChange] = []
    for e in effects:
        match = None
        for i, s in enumerate(sets):
            if i in used or s.time_ns > e.time_ns or s.name != e.name:
                continue
            if s.node.rstrip("/") == e.node.rstrip("/") and _same(s.value, e.value):
                match = i
        if match is not None:
            used.add(match)
            s = sets[match]
            changes.append(RunChange(e.node, e.name, e.value, s.time_ns, e.time_ns, e.frame))
        else:
            changes.append(RunChange(e.node, e.name, e.value, None, e.time_ns, e.frame))
    for i, s in enumerate(sets):
        if i not in used:
            changes.append(RunChange(s.node, s.name, s.value, s.time_ns, None, None))
    changes.sort(key=lambda c: c.time_ns)
    return starting, changes


def read_loop_events(path: str | os.PathLike[str], suffix: str = "/loop_events") -> list[dict[str, Any]]:
    """Every ``loop_events`` entry of the bag (any event type), in log-time order (``suffix``
    ``/loop_diagnostics``: the nodes' diagnostics)."""
    from soul_ao.bag.cdr import decode_message
    from soul_ao.bag.reader import iter_raw, open_bag

    info = open_bag(path)
    topics = [t for t in info.topics if t.endswith(suffix)]
    out: list[tuple[int, dict[str, Any]]] = []
    for topic, log_ns, raw in iter_raw(path, topics) if topics else ():
        try:
            event = json.loads(decode_message(raw, info.topics[topic].type_name).data)
        except (ValueError, AttributeError):
            continue
        if isinstance(event, dict):
            out.append((int(log_ns), event))
    out.sort(key=lambda x: x[0])
    return [e for _, e in out]


def recorded_pacing(path: str | os.PathLike[str]) -> tuple[str | None, float | None]:
    """(pacing, rate reached in Hz) of a run from its recorded ``loop_diagnostics``: the pacing the nodes
    report and, in real time, the median over the run of the slowest node's rate; (None, None) without
    diagnostics."""
    diagnostics = [d for d in read_loop_events(path, "/loop_diagnostics") if isinstance(d.get("node"), str)]
    if not diagnostics:
        return None, None
    pacing = next((str(d["pacing"]) for d in diagnostics if d.get("pacing")), None)
    rates: dict[str, list[float]] = {}
    for d in diagnostics:
        if d.get("rate_hz") and int(d.get("frames") or 0) > 0:
            rates.setdefault(d["node"], []).append(float(d["rate_hz"]))
    # each node's steady rate: the median of its reports without the first (start-up) and last (finish)
    steady = [float(np.median(r[1:-1])) for r in rates.values() if len(r) >= 3]
    return pacing, (min(steady) if steady and pacing == "realtime" else None)


def loop_opened(path: str | os.PathLike[str], timeline: list[ParameterChange]) -> tuple[int, str] | None:
    """(first frame, reason) at which the recorded loop was open: a ``loop_opened`` event (the safety,
    the ASM's limits), the controller's ``loop_closed`` set false (frame it took effect, or 0 when it
    started open); None if it stayed closed."""
    found: list[tuple[int, str]] = []
    for e in read_loop_events(path):
        if e.get("event") == "loop_opened" and e.get("frame") is not None:
            found.append((int(e["frame"]), f"{e.get('node', '?')}: {e.get('reason', 'loop opened')}"))
    for c in timeline:
        if c.name == "loop_closed" and c.value is False and c.node.rstrip("/").endswith("controller"):
            if c.source in START_SOURCES:
                found.append((0, "the controller started with loop_closed false"))
            elif c.frame is not None:
                found.append((int(c.frame), "loop_closed set false"))
    return min(found) if found else None
