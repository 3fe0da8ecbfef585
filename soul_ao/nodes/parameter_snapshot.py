"""Every node's parameters at the start of a run, asked of each node through its parameter services.

``/parameter_events`` is volatile: a recorder that subscribes after a node declared its parameters
never sees them, and which nodes it misses changes from run to run. :class:`ParameterSnapshot` asks
instead: a hidden node (``_recorder_parameters``) in the recorder's context (the same DDS
participant: no second discovery) looks, in a thread, at the nodes of the namespace as they appear
and asks each one ``list_parameters`` then ``get_parameters`` once. A node without parameter services
(an observer) is never answered and is left out; it costs nothing but a look every 0.1 s (every
1 s after the first 10 s).

The thread stops once every node seen (and at least the four loop nodes, or what ``expect`` names)
has answered and ``settle_s`` has passed, or at ``window_s``, whichever is first. ``on_change`` is
called in the thread once the expected nodes have answered, or when answers stopped coming for
``settle_s`` (the recorder builds its run record there, not in its take loop, which must not
stall: a publisher's history is all that waits for it).
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Sequence

from soul_ao.bag.events import parameter_value

#: Seconds the snapshot keeps looking for nodes at most (a node answers once it spins: after its
#: calibration, which a first run builds for ~100 s).
WINDOW_S = 300.0
#: Seconds it keeps looking after every expected node answered (a node that comes up just after).
SETTLE_S = 2.0
#: Seconds one request may take.
REQUEST_TIMEOUT_S = 5.0
EXPECTED_NODES = ("turbulence_source", "wfs_camera", "controller", "asm")


def _plain(value: Any) -> Any:
    """A parameter value as plain Python (lists, not arrays), for YAML."""
    return value.tolist() if hasattr(value, "tolist") else list(value) if isinstance(value, tuple) else value


class ParameterSnapshot:
    """Ask each node of ``namespace`` (every namespace when it is ``/``: a recorder started apart),
    but ``exclude``, for its parameters once, in a thread. ``expect``: node names (any namespace).

    Attributes (read under :attr:`lock`):
        parameters: fully qualified node name -> {parameter: value}.
        times_ns: node -> wall-clock time its answer came (ns since the epoch).
        version: increases with each node answered (to know when to write a new record).
    """

    def __init__(self, context: Any, namespace: str, *, exclude: Sequence[str] = (),
                 expect: Sequence[str] = EXPECTED_NODES, window_s: float = WINDOW_S, settle_s: float = SETTLE_S,
                 on_change: Callable[["ParameterSnapshot"], None] | None = None) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.namespace = "/" + namespace.strip("/") if namespace.strip("/") else "/"
        self.exclude = {self._fqn(n) for n in exclude}
        self.expect = set(expect)
        self.window_s, self.settle_s = float(window_s), float(settle_s)
        self.lock = threading.Lock()
        self.parameters: dict[str, dict[str, Any]] = {}
        self.times_ns: dict[str, int] = {}
        self.errors: dict[str, str] = {}
        self.version = 0
        self.on_change = on_change
        self._stop = threading.Event()
        self.node = rclpy.create_node("_recorder_parameters", namespace=self.namespace, context=context,
                                      start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self._clients: dict[str, tuple[Any, Any]] = {}
        self._thread = threading.Thread(target=self._run, name="parameter_snapshot", daemon=True)
        self._thread.start()

    def _fqn(self, name: str) -> str:
        return name if name.startswith("/") else f"{self.namespace.rstrip('/')}/{name}"

    @property
    def done(self) -> bool:
        return not self._thread.is_alive()

    def _nodes(self) -> list[str]:
        out = []
        for name, ns in self.node.get_node_names_and_namespaces():
            fqn = f"{ns.rstrip('/')}/{name}"
            mine = self.namespace == "/" or ns.rstrip("/") == self.namespace.rstrip("/")
            if mine and not name.startswith("_") and fqn not in self.exclude:
                out.append(fqn)
        return out

    def _call(self, client: Any, request: Any) -> Any:
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=REQUEST_TIMEOUT_S)
        if not future.done():
            client.remove_pending_request(future)
            raise TimeoutError(f"no answer from {client.srv_name} within {REQUEST_TIMEOUT_S:g} s")
        return future.result()

    def _ask(self, fqn: str) -> bool:
        """Ask node ``fqn`` for its parameters if its services are up; True once answered."""
        from rcl_interfaces.srv import GetParameters, ListParameters

        if fqn not in self._clients:
            self._clients[fqn] = (self.node.create_client(ListParameters, f"{fqn}/list_parameters"),
                                  self.node.create_client(GetParameters, f"{fqn}/get_parameters"))
        lister, getter = self._clients[fqn]
        if not (lister.service_is_ready() and getter.service_is_ready()):
            return False
        names = list(self._call(lister, ListParameters.Request()).result.names)
        values = self._call(getter, GetParameters.Request(names=names)).values
        got = {n: _plain(parameter_value(v)) for n, v in zip(names, values)}
        with self.lock:
            self.parameters[fqn] = dict(sorted(got.items()))
            self.times_ns[fqn] = time.time_ns()
            self.version += 1
        return True

    def _changed(self) -> None:
        if self.on_change is not None:
            try:
                self.on_change(self)
            except Exception as err:  # noqa: BLE001 - the caller's failure must not end the questions
                self.errors["on_change"] = repr(err)

    def _run(self) -> None:
        start = time.monotonic()
        all_answered_at: float | None = None
        last_answer: float | None = None      # answers not yet handed to on_change: their time
        try:
            while not self._stop.is_set() and time.monotonic() - start < self.window_s:
                seen = self._nodes()
                for fqn in seen:
                    if fqn in self.parameters or self._stop.is_set():
                        continue
                    try:
                        if self._ask(fqn):
                            last_answer = time.monotonic()
                    except Exception as err:  # noqa: BLE001 - one node's failure leaves the others
                        self.errors[fqn] = str(err)
                answered = set(self.parameters)
                complete = self.expect <= {n.rsplit("/", 1)[-1] for n in answered} and set(seen) <= answered
                # on_change once the expected nodes answered, or answers stopped coming for settle_s:
                # a few calls per run, not one per node (each costs the caller ~50 ms of CPU)
                if last_answer is not None and (complete or time.monotonic() - last_answer >= self.settle_s):
                    last_answer = None
                    self._changed()
                if complete:
                    all_answered_at = all_answered_at or time.monotonic()
                    if time.monotonic() - all_answered_at >= self.settle_s:
                        break
                else:
                    all_answered_at = None
                # a look every 0.1 s while the graph comes up, then every 1 s (nodes coming late)
                self.executor.spin_once(timeout_sec=0.1 if time.monotonic() - start < SETTLE_S * 5 else 1.0)
        except Exception as err:  # noqa: BLE001 - context shut down under the thread: stop
            self.errors["snapshot"] = str(err)

    def snapshot(self) -> tuple[int, dict[str, dict[str, Any]], dict[str, int]]:
        """(version, parameters, answer times) so far."""
        with self.lock:
            return self.version, {k: dict(v) for k, v in self.parameters.items()}, dict(self.times_ns)

    def close(self) -> None:
        """Stop the thread and destroy the helper node."""
        self._stop.set()
        self._thread.join(timeout=REQUEST_TIMEOUT_S + 1)
        try:
            self.executor.shutdown()
            self.node.destroy_node()
        except Exception:  # noqa: BLE001 - the context may be shut down already
            pass
