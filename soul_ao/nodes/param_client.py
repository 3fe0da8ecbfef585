"""Get, set and load a node's parameters through the standard ROS 2 parameter services.

What ``ros2 param get/set/load/list`` do, without ros2cli (not on PyPI): the clients of
``<node>/get_parameters``, ``set_parameters``, ``set_parameters_atomically``, ``list_parameters`` and
``describe_parameters`` (rcl_interfaces). A refused change comes back with the node's reason; a
parameter the node does not have, or a value of the wrong type, is refused here, in words, before
anything is sent (:class:`UnknownParameterError`, :class:`ParameterTypeError`).

Where a direct call's time goes (measured here, 2 cores, rclpy 9.1.2 + Fast DDS 3.2.3, a loop graph
running; ``bench/bench_param.py``): Python and rclpy start ~0.3 s, participant and node ~0.06 s, the
requests ~10-70 ms (the node's response writer first matches the new client's reader). The rest,
0-3 s, bimodal, was the wait until the node is seen, and its cause is a start-up race in Fast DDS,
seen in a packet capture of the domain's discovery traffic: a new participant announces itself
(``RTPSParticipantImpl::enable`` calls ``BuiltinProtocols::enable``, which sends the first DATA(p))
*before* it registers its receivers; every running participant answers a participant it has not
seen at once (its DATA(p), unicast, 0.5-1 ms later), and on two busy cores those answers often arrive
before the receivers are registered and are dropped. A participant it already knows is never answered
again, so the new one then learns of each node only at that node's next periodic announcement (every
3 s). More initial announcements (20 every 50 ms), UDP only, or ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
change nothing (measured), as the race is the answer's, not the announcement's. So:

- a direct call that has not seen the node within :data:`RETRY_S` starts another participant (a
  new GUID, answered anew); the first to see the node serves the call;
- the wait is on ``service_is_ready`` every 5 ms (rclpy's ``Client.wait_for_service`` polls every
  0.25 s), and the node's parameter list is asked only when a name is not found;
- :class:`~soul_ao.nodes.param_gateway.ParamGateway`, run by ``soul-ao up``, is a participant the nodes
  discovered at start-up (what ros2cli's daemon is to ``ros2 param``); ``soul-ao param`` asks it over a Unix socket first
  (~0.1 s a call, Python start-up included) and talks DDS itself only where no gateway runs
  (``--direct`` forces that).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

import yaml

from soul_ao.errors import ParameterError

SERVICE_TIMEOUT_S = 10.0
#: Seconds between two looks at whether the node's service is discovered.
POLL_S = 0.005
#: Seconds a direct call waits on one participant for the node's services before it starts another
#: (a participant that lost the start-up race of the module docstring sees the node only at the
#: node's next periodic announcement, up to 3 s later; one that won sees it in ~0.05-0.2 s).
RETRY_S = 0.25
#: Most participants a direct call starts; past that it waits for the nodes' periodic announcements.
MAX_PARTICIPANTS = 6
#: Seconds after which a node that is not seen, while a node of a name close to it is, is taken for a
#: misspelt name (``controler``): the call stops there and names the nodes, instead of waiting for the
#: whole timeout. (Discovery of the nodes of one graph by a participant takes 0.05-3 s, so a node
#: that exists and has a near-namesake may, rarely, be refused so; the message says it waited.)
MISSPELT_AFTER_S = 2.0

#: rcl_interfaces/msg/ParameterType -> (ROS type name, what it takes, in words)
TYPE_WORDS = {
    0: ("not set", "no value"),
    1: ("bool", "a boolean (true or false)"),
    2: ("integer", "an integer"),
    3: ("double", "a floating-point number"),
    4: ("string", "a string"),
    5: ("byte_array", "a list of bytes"),
    6: ("bool_array", "a list of booleans"),
    7: ("integer_array", "a list of integers"),
    8: ("double_array", "a list of floating-point numbers"),
    9: ("string_array", "a list of strings"),
}


class UnknownParameterError(ParameterError):
    """The node has no parameter of that name (the message lists those it has)."""


class ParameterTypeError(ParameterError):
    """A value of the wrong type for the parameter (the message says which type it takes)."""


def type_words(type_id: int) -> str:
    """``'a floating-point number (double)'`` for a ParameterType value."""
    name, words = TYPE_WORDS.get(int(type_id), (f"type {type_id}", f"type {type_id}"))
    return f"{words} ({name})"


def describe_value(value: Any) -> str:
    """What a user gave, in words: ``'abc' (a string)``."""
    if isinstance(value, bool):
        kind = "a boolean"
    elif isinstance(value, int):
        kind = "an integer"
    elif isinstance(value, float):
        kind = "a floating-point number"
    elif isinstance(value, str):
        kind = "a string"
    elif isinstance(value, (list, tuple)):
        kind = "a list" if value else "an empty list"
    elif value is None:
        kind = "nothing (null)"
    else:
        kind = type(value).__name__
    return f"{value!r} ({kind})"


def _number(value: Any) -> float | None:
    """``value`` as a float if it is a number or a string float() reads (``nan``, ``1e-3``), else None.

    (YAML 1.1 reads ``nan``, ``inf`` and ``1e-3`` as strings; for a double parameter they are numbers.)
    """
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError:
            return None
    return None


def coerce_value(value: Any, type_id: int) -> Any:
    """``value`` converted to what a parameter of ``type_id`` holds, or None when it cannot be.

    Ints become floats for doubles, numeric strings (``nan``, ``1e-3``) become floats, scalars become
    strings for a string; a bool is never a number.
    """
    if type_id == 1:
        return value if isinstance(value, bool) else None
    if type_id == 2:
        return value if isinstance(value, int) and not isinstance(value, bool) else None
    if type_id == 3:
        return _number(value)
    if type_id == 4:
        return value if isinstance(value, str) else (str(value) if isinstance(value, (int, float)) else None)
    if type_id in (6, 7, 8, 9):
        if not isinstance(value, (list, tuple)):
            return None
        items = [coerce_value(v, type_id - 5) for v in value]
        return None if any(v is None for v in items) else items
    if type_id == 5:
        return list(value) if isinstance(value, (bytes, list)) else None
    return value


def _parameter_message(name: str, value: Any, type_id: int | None) -> Any:
    """An rcl_interfaces/msg/Parameter of ``name`` = ``value`` (typed as ``type_id`` when given)."""
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterValue
    from rclpy.parameter import Parameter

    if type_id is None or type_id == 0:
        return Parameter(name, value=_python_value(value)).to_parameter_msg()
    field = {1: "bool_value", 2: "integer_value", 3: "double_value", 4: "string_value", 5: "byte_array_value",
             6: "bool_array_value", 7: "integer_array_value", 8: "double_array_value", 9: "string_array_value"}[type_id]
    return ParameterMsg(name=name, value=ParameterValue(type=type_id, **{field: value}))


class Participant:
    """One DDS participant of this process: an rclpy context, a node (no parameter services, no
    rosout) and the executor that spins it. The node sits in the graph's ``namespace``, so that two
    graphs in one domain (``/a``, ``/b``) do not give ``ros2 node list`` two nodes of one name."""

    def __init__(self, name: str, domain_id: int | None = None, namespace: str = "/") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.started = time.monotonic()
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id, args=[], signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context, namespace=namespace or "/",
                                      start_parameter_services=False, enable_rosout=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


class ParamClient:
    """Parameter client of one node (``/soul/controller`` or ``controller`` under ``namespace``).

    Args:
        node: node name, absolute (``/soul/controller``) or relative to ``namespace``.
        namespace: namespace of a relative node name.
        domain_id: ROS_DOMAIN_ID (None = this process's).
        timeout_s: how long to wait for the services and each answer.
        shared: a long-lived participant to make the clients on (the gateway's); default: this client's
            own, and more of them while the node is not seen (see :data:`RETRY_S`).
    """

    def __init__(self, node: str, *, namespace: str = "/soul", domain_id: int | None = None,
                 timeout_s: float = SERVICE_TIMEOUT_S, shared: Participant | None = None) -> None:
        self.target = node if node.startswith("/") else f"{namespace.rstrip('/')}/{node}"
        self.namespace = namespace
        self.timeout_s = timeout_s
        self.domain_id = domain_id
        self.timings: dict[str, float] = {}
        t0 = time.perf_counter()
        self._owned = shared is None
        #: (participant, {service: client}) of each participant tried; the first to see the node is used
        self._tried: list[tuple[Participant, dict[str, Any]]] = []
        self._add_participant(shared)
        self._participant, self._clients = self._tried[0]
        self.timings["start"] = time.perf_counter() - t0
        self._names: list[str] | None = None
        #: parameter name -> length, for each array parameter of the last set given one value for all
        self.expanded: dict[str, int] = {}

    def _add_participant(self, shared: Participant | None = None) -> None:
        """Clients of the node's five services on ``shared``, or on a new participant of this process."""
        from rcl_interfaces.srv import (DescribeParameters, GetParameters, ListParameters, SetParameters,
                                        SetParametersAtomically)

        types = {"get_parameters": GetParameters, "set_parameters": SetParameters,
                 "set_parameters_atomically": SetParametersAtomically, "list_parameters": ListParameters,
                 "describe_parameters": DescribeParameters}
        participant = shared if shared is not None else \
            Participant("soul_ao_param_client", self.domain_id, self.namespace)
        # All clients at once: their endpoints are announced to the node in one discovery round.
        clients = {name: participant.node.create_client(kind, f"{self.target}/{name}") for name, kind in types.items()}
        self._tried.append((participant, clients))

    def forget(self) -> None:
        """Forget what was learnt of the node (its parameter names): before each request of a gateway."""
        self._names = None
        self.timings = {}

    def nodes_with_parameters(self) -> list[str]:
        """The nodes (fully qualified) whose parameter services the participants of this client see."""
        names: set[str] = set()
        for participant, _ in self._tried:
            try:
                services = participant.node.get_service_names_and_types()
            except Exception:  # noqa: BLE001 - a participant shut down meanwhile: it sees nothing
                continue
            # (the names include services that only have clients, such as those of this client: servers only)
            names.update(name[: -len("/get_parameters")] for name, _ in services
                         if name.endswith("/get_parameters") and participant.node.count_services(name) > 0)
        return sorted(names)

    def _absent(self, service: str, waited_s: float, seen: list[str]) -> ParameterError:
        """The error for a node not seen: the nodes that are, and the names close to the one asked."""
        import difflib

        close = difflib.get_close_matches(self.target, seen, n=3, cutoff=0.75)
        where = f"nodes with parameters seen: {', '.join(seen)}" if seen else \
            "no node with parameter services seen at all (is the graph running, in this ROS domain?)"
        guess = f"; did you mean {' or '.join(close)}?" if close else ""
        return ParameterError(f"node {self.target}: parameter service {self.target}/{service} not available "
                              f"within {waited_s:.3g} s; {where}{guess}")

    def _wait_for_service(self, service: str) -> Any:
        """The client of ``service`` once the node's service is seen (on whichever participant sees it
        first; a direct call starts another participant every :data:`RETRY_S`, see the module docstring).

        A node that is not seen while one of a close name is (:data:`MISSPELT_AFTER_S`), or not within
        the timeout, is refused with the nodes that are seen named."""
        import difflib

        t0 = time.perf_counter()
        started = time.monotonic()
        deadline = started + self.timeout_s
        next_look = started + MISSPELT_AFTER_S
        while True:
            for participant, clients in self._tried:
                if clients[service].service_is_ready():
                    self._participant, self._clients = participant, clients
                    self.timings.setdefault("discovery", time.perf_counter() - t0)
                    self.timings.setdefault("participants", len(self._tried))
                    return clients[service]
            now = time.monotonic()
            if now >= deadline or not self._participant.context.ok():
                raise self._absent(service, self.timeout_s, self.nodes_with_parameters())
            if now >= next_look:                 # (the graph's names, every 0.1 s once MISSPELT_AFTER_S passed)
                next_look = now + 0.1
                seen = self.nodes_with_parameters()
                if self.target not in seen and difflib.get_close_matches(self.target, seen, n=1, cutoff=0.75):
                    raise self._absent(service, now - started, seen)
            if self._owned and len(self._tried) < MAX_PARTICIPANTS and now - self._tried[-1][0].started >= RETRY_S:
                self._add_participant()
            time.sleep(POLL_S)

    def _call(self, service: str, request: Any) -> Any:
        client = self._wait_for_service(service)
        future = client.call_async(request)
        self._participant.executor.spin_until_future_complete(future, timeout_sec=self.timeout_s)
        if not future.done() or future.result() is None:
            raise ParameterError(f"node {self.target}: no answer from {client.srv_name} within {self.timeout_s:g} s")
        return future.result()

    def list(self) -> list[str]:
        """Names of every parameter the node has, sorted."""
        from rcl_interfaces.srv import ListParameters
        if self._names is None:
            self._names = sorted(self._call("list_parameters", ListParameters.Request()).result.names)
        return list(self._names)

    def unknown_error(self, unknown: Sequence[str]) -> UnknownParameterError:
        """The error for parameters the node does not have, listing those it has."""
        names = self.list()
        which = ", ".join(repr(n) for n in unknown)
        plural = "s" if len(unknown) > 1 else ""
        return UnknownParameterError(
            f"node {self.target} has no parameter{plural} {which}; its parameters are: {', '.join(names)}")

    def check_names(self, names: Sequence[str]) -> None:
        """Raise UnknownParameterError naming what ``names`` holds that the node lacks."""
        have = set(self.list())
        unknown = [n for n in names if n not in have]
        if unknown:
            raise self.unknown_error(unknown)

    def get_typed(self, names: Sequence[str]) -> dict[str, tuple[int, Any]]:
        """``{name: (ParameterType, python value)}``; UnknownParameterError for a name the node lacks."""
        from rcl_interfaces.msg import ParameterType
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        response = self._call("get_parameters", GetParameters.Request(names=list(names)))
        if len(response.values) != len(names):
            # rclpy answers a request naming an undeclared parameter with no values at all
            self.check_names(names)
            raise ParameterError(f"node {self.target}: get_parameters answered {len(response.values)} values "
                                 f"for {len(names)} names")
        out: dict[str, tuple[int, Any]] = {}
        for name, value in zip(names, response.values):
            if value.type == ParameterType.PARAMETER_NOT_SET:
                out[name] = (0, None)
                continue
            python = parameter_value_to_python(value)
            python = list(python) if not isinstance(python, (str, bytes)) and hasattr(python, "__len__") else python
            out[name] = (int(value.type), python)
        unset = [n for n, (t, _) in out.items() if t == 0]
        if unset:
            have = set(self.list())
            unknown = [n for n in unset if n not in have]
            if unknown:
                raise self.unknown_error(unknown)
        return out

    def get(self, names: Sequence[str]) -> dict[str, Any]:
        """Values of ``names`` (None for a declared parameter without a value).

        Raises:
            UnknownParameterError: the node has no parameter of one of the names.
        """
        return {name: value for name, (_, value) in self.get_typed(names).items()}

    def describe(self, names: Sequence[str]) -> dict[str, Any]:
        """``{name: rcl_interfaces/msg/ParameterDescriptor}`` of parameters the node has."""
        from rcl_interfaces.srv import DescribeParameters
        response = self._call("describe_parameters", DescribeParameters.Request(names=list(names)))
        return dict(zip(names, response.descriptors))

    def typed_values(self, values: dict[str, Any]) -> dict[str, tuple[Any, int | None]]:
        """Check ``values`` against the node's parameters: ``{name: (converted value, type)}``.

        Raises:
            UnknownParameterError: a parameter the node does not have (its parameters listed).
            ParameterTypeError: a value that is not of the parameter's type, or a read-only parameter.
        """
        self.check_names(list(values))
        self.expanded = {}
        current = self.get_typed(list(values))
        descriptors = self.describe(list(values))
        out: dict[str, tuple[Any, int | None]] = {}
        for name, value in values.items():
            descriptor = descriptors.get(name)
            type_id = current[name][0] or (int(descriptor.type) if descriptor is not None else 0)
            if descriptor is not None and descriptor.read_only:
                raise ParameterTypeError(f"parameter {name!r} of node {self.target} is read-only "
                                         "(set at start-up: restart the node with a new value)")
            if type_id == 0 or (descriptor is not None and descriptor.dynamic_typing):
                out[name] = (value, None)
                continue
            converted = coerce_value(value, type_id)
            length = len(current[name][1] or ()) if type_id in (6, 7, 8, 9) else 0
            if converted is None and length and (item := coerce_value(value, type_id - 5)) is not None:
                converted = [item] * length           # a scalar for a per-mode (per-layer) array: every one
                self.expanded[name] = length
            if converted is None:
                raise ParameterTypeError(
                    f"parameter {name!r} of node {self.target} takes {type_words(type_id)}; "
                    f"got {describe_value(value)}")
            out[name] = (converted, type_id)
        return out

    def set(self, values: dict[str, Any], *, atomic: bool = True, check: bool = True) -> list[tuple[str, bool, str]]:
        """Set parameters; returns (name, accepted, reason) per parameter.

        ``atomic`` (default): one SetParametersAtomically request, validated by the node as a whole
        and applied all or nothing; else SetParameters, where each parameter stands alone.
        ``check`` (default): names and types are checked first (UnknownParameterError,
        ParameterTypeError) and values converted to the parameter's type (ints to floats for a double);
        a scalar given for an array parameter (``gain 0.3``) sets every element (:attr:`expanded`).
        """
        from rcl_interfaces.srv import SetParameters, SetParametersAtomically

        self.expanded = {}
        if check:
            typed = self.typed_values(values)
            params = [_parameter_message(name, value, type_id) for name, (value, type_id) in typed.items()]
        else:
            params = [_parameter_message(name, value, None) for name, value in values.items()]
        if atomic:
            result = self._call("set_parameters_atomically", SetParametersAtomically.Request(parameters=params)).result
            return [(name, result.successful, explain_reason(result.reason)) for name in values]
        response = self._call("set_parameters", SetParameters.Request(parameters=params))
        return [(name, r.successful, explain_reason(r.reason)) for name, r in zip(values, response.results)]

    def load(self, path: str | Path) -> list[tuple[str, bool, str]]:
        """Set the parameters a ``ros2 param dump``-style YAML file gives for this node."""
        return self.set(parameters_for_node(path, self.target))

    def close(self) -> None:
        if not self._owned:
            participant, clients = self._tried[0]
            for client in clients.values():
                participant.node.destroy_client(client)
            return
        for participant, _ in self._tried:
            participant.close()

    def __enter__(self) -> "ParamClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def explain_reason(reason: str) -> str:
    """rcl's ``Wrong parameter type, expected '3' got '4'`` in words; other reasons unchanged."""
    import re

    m = re.search(r"Wrong parameter type, expected '(\d+)' got '(\d+)'", reason or "")
    if not m:
        return reason
    return (f"wrong parameter type: the parameter takes {type_words(int(m.group(1)))}, "
            f"the value given was {type_words(int(m.group(2)))}")


def _python_value(value: Any) -> Any:
    """A value rclpy can type: lists of ints stay ints, mixed int/float lists become floats."""
    if isinstance(value, (list, tuple)):
        if value and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value) \
                and any(isinstance(v, float) for v in value):
            return [float(v) for v in value]
        return list(value)
    return value


def parameters_for_node(path: str | Path, node: str) -> dict[str, Any]:
    """The ``ros__parameters`` of ``node`` in a parameter YAML file (``/**``, full or short name keys)."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as err:
        raise ParameterError(f"{path}: cannot read the parameter file: {err}") from err
    if not isinstance(data, dict):
        raise ParameterError(f"{path}: expected a mapping of node names to ros__parameters")
    short = node.rsplit("/", 1)[-1]
    merged: dict[str, Any] = {}
    for key in ("/**", short, node.lstrip("/"), node):
        entry = data.get(key)
        if isinstance(entry, dict):
            merged.update(entry.get("ros__parameters", {}) or {})
    if not merged:
        raise ParameterError(f"{path}: no ros__parameters for node {node} (keys: {', '.join(map(str, data))})")
    return merged
