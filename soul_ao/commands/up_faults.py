"""What ``soul-ao up`` does when a node fails: name a silent node, respawn a dead one, run on without a recorder.

- :class:`SilenceWatch`: a node whose ``loop_diagnostics`` (one a second) stopped coming for
  :data:`SILENT_S` is named (stopped with SIGSTOP, hung in a call, its machine starved), and named
  again when it reports again. In lock-step one stopped node stalls the loop; the others still report.
- :class:`Respawner` (``up --respawn``): a loop process that dies (a signal, a crash; not a refused
  configuration, exit code 2, which would only die again, nor one that died at the run's last frame)
  is started again, at most :data:`MAX_RESPAWNS` times per process, as launch's ``respawn=True``. It
  rejoins from the topics' transient-local history (see :mod:`soul_ao.nodes.graph`); its state is
  new: a controller restarts from zero modal state, as a real RTC restart does (the loop reopens and
  closes). The restart goes on ``loop_events`` as a ``respawned`` event (the frame the loop had
  reached, the exit code), so that it is printed and recorded in the bag; the node's own ``started``
  event says where it rejoined.
- A recorder that dies (a full disk: it exits 2 naming the file) is named and the loop goes on
  unrecorded: losing the recording must not stop the telescope's loop.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from typing import Any

from soul_ao.nodes import exit_codes

#: Seconds without diagnostics from a node before ``up`` names it (they come once a second).
SILENT_S = 3.0
#: Seconds from the loop's first frame before a node never heard from is named.
NEVER_HEARD_S = 10.0
#: Restarts of one process at most (then ``up`` stops the graph, as without ``--respawn``).
MAX_RESPAWNS = 5
#: The ``loop_events`` entry of a restart.
RESPAWN_EVENT = "respawned"


class SilenceWatch:
    """Which nodes stopped reporting: fed the monitor's ``diagnostics`` (node -> last message) each poll
    once the loop runs. A node of ``nodes`` not heard from yet is named after :data:`NEVER_HEARD_S`
    from the first poll (discovery on a busy machine can take a few seconds).

    A message is new when the monitor holds another object for the node (it stores each message it
    receives as a new dict; the last one is kept here, so a new one cannot reuse its identity).
    """

    def __init__(self, nodes: Iterable[str] = (), silent_s: float = SILENT_S, last_frame: int | None = None) -> None:
        self.silent_s = silent_s
        self.nodes = tuple(nodes)
        self.last_frame = last_frame          #: a node past this frame has finished its run (``--frames``)
        self._last: dict[str, tuple[Any, float]] = {}     # node -> (its last message, when it came)
        self.silent: set[str] = set()

    def update(self, diagnostics: Mapping[str, Mapping[str, Any]], now: float) -> list[str]:
        """Lines to print: nodes gone silent, nodes reporting again."""
        lines = []
        for node in self.nodes:
            self._last.setdefault(node, (None, now))
        for node, message in {**{n: None for n in self.nodes}, **diagnostics}.items():
            seen = self._last.get(node)
            if seen is None or (message is not None and seen[0] is not message):
                self._last[node] = (message, now)
                if node in self.silent:
                    self.silent.discard(node)
                    lines.append(f"soul-ao up: node {node} reports again (frame {message.get('frame')})")
            elif message is not None and self.last_frame is not None and (message.get("frame") or 0) >= self.last_frame:
                continue                                        # finished, lingering: silent as it should be
            elif node not in self.silent and now - seen[1] >= (self.silent_s if message else NEVER_HEARD_S):
                self.silent.add(node)
                since = ("yet" if message is None else "since before its first frame" if message.get("frame") is None
                         else f"since frame {message.get('frame')}")
                lines.append(f"soul-ao up: node {node} SILENT for {now - seen[1]:.0f} s: no diagnostics {since} "
                             "(stopped? hung? kill -USR1 its pid writes where it is to its log)")
        return lines

    def forget(self, node: str) -> None:
        """A node that died (and may be respawned): its next message starts afresh."""
        self._last.pop(node, None)          # (counted again from the next poll)
        self.silent.discard(node)


class Respawner:
    """``up --respawn``: restart dead loop processes of a :class:`soul_ao.nodes.graph.LoopGraph` and say so
    on ``loop_events`` through the monitor's node (so the recorder records it)."""

    def __init__(self, graph: Any, monitor: Any, max_respawns: int = MAX_RESPAWNS) -> None:
        from soul_ao.nodes.base import EVENTS_QOS, EVENTS_TOPIC
        from std_msgs.msg import String  # noqa: F401  (the event type)

        self.graph, self.monitor, self.max_respawns = graph, monitor, max_respawns
        self._events = monitor.node.create_publisher(String, f"{monitor.namespace}/{EVENTS_TOPIC}", EVENTS_QOS)

    def can_respawn(self, name: str, code: int, frame: int | None) -> bool:
        """Not a node that refused its configuration, finished, or died once the loop had reached its
        last frame (``--frames``: the others have left; it would wait for them for ever)."""
        node = self.graph.node(name)
        at_end = bool(self.graph.max_frames) and frame is not None and frame >= self.graph.max_frames - 1
        return (code != exit_codes.ERROR and code not in exit_codes.FINISHED_CODES and not at_end
                and node.restarts < self.max_respawns)

    def respawn(self, name: str, code: int, frame: int | None) -> str:
        """Start ``name`` again, publish the ``respawned`` event; return the line to print."""
        from soul_ao.nodes.base import event_message

        node = self.graph.restart(name)
        fqn = ", ".join(f"{self.monitor.namespace}/{n}" for n in (node.hosted or (name,)))
        self._events.publish(event_message({"node": fqn, "event": RESPAWN_EVENT, "frame": frame,
                                            "stamp_ns": time.time_ns(), "exit_code": code,
                                            "restart": node.restarts, "pid": node.pid, "by": "soul-ao up"}))
        return (f"soul-ao up: node {name} DIED ({exit_codes.describe(code)}) with the loop at frame {frame}: "
                f"respawned (pid {node.pid}, restart {node.restarts} of at most {self.max_respawns})")


#: Processes of the graph whose death leaves the loop running (named, and the run goes on).
NOT_VITAL = ("recorder", "live_view")


class FaultHandler:
    """What ``up`` does with each process that exited: :meth:`survive` says whether the run goes on."""

    def __init__(self, graph: Any, monitor: Any, *, respawn: bool) -> None:
        self.respawner = Respawner(graph, monitor) if respawn else None
        self.monitor = monitor
        self.silence = SilenceWatch((f"{monitor.namespace}/{n}" for p in graph.nodes if p.name not in NOT_VITAL
                                     for n in (p.hosted or (p.name,))),
                                    last_frame=graph.max_frames - 1 if graph.max_frames else None)
        #: processes that ended and were let go, with their exit codes (the recorder after a full
        #: disk: 2); ``up`` exits 1 at the end if one of them failed
        self.lost: dict[str, int] = {}

    def survive(self, name: str, code: int, log_tail: str) -> str | None:
        """The line to print when the run goes on after process ``name`` exited with ``code``
        (respawned, or not vital), else None (``up`` stops the graph and names it)."""
        if name in NOT_VITAL:
            self.lost[name] = code
            return (f"soul-ao up: {name} {'DIED' if code else 'ended'} (exit code {code}); the loop goes on without "
                    f"it. Last log lines:\n{log_tail}")
        frame = self.monitor.last["strehl"][0] if "strehl" in self.monitor.last else None
        if self.respawner is not None and self.respawner.can_respawn(name, code, frame):
            for hosted in (self.respawner.graph.node(name).hosted or (name,)):
                self.silence.forget(f"{self.monitor.namespace}/{hosted}")
            return self.respawner.respawn(name, code, frame)
        return None
