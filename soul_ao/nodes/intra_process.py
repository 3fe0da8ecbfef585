"""Intra-process delivery of frames between loop nodes composed in one process.

rclcpp has intra-process communication; rclpy has not: two rclpy nodes of one process still pass
each message through the middleware (serialise, write, wake the executor, take, deserialise), and
in a composed loop that is about a third of the process's time (py-spy, 4 nodes + recorder). The
:class:`IntraProcessBus` gives rclpy composition the same shortcut, for the frame-tagged array topics
of :class:`soul_ao.nodes.base.LoopNode`:

- a subscription whose topic a node of the same process publishes gets that node's frames directly
  (a float32 copy, checked for shape and NaN as a decoded message is), and no DDS reader is made
  for it;
- every other subscription is an ordinary DDS one (a topic published by another process);
- the publisher still writes every frame to DDS for the readers of other processes (recorder,
  monitor, ``ros2 topic echo``), with the topic's QoS and history unchanged.

A recorder composed into the process (``recorder`` among the composed nodes) is the bus's
:attr:`IntraProcessBus.recorder`: every message a node of the process publishes (loop frames,
telemetry batches, images) is handed to it as the CDR bytes written to DDS, at its publication, so
the loop's topics reach the bag with no DDS reader and no wake-up of another process.

Delivery is asynchronous, as through DDS: a published frame is queued and handed over from an
executor task (``executor.create_task``; Kilted's EventsExecutor has no guard conditions), one queue
snapshot per task, so a lock-step chain of handlers never recurses and timers, parameter services
and signals are served between frames. Frames published before the executor runs (the ASM's
initial flat shape) wait in the queue for it. The numbers are the same bits as through DDS
(float32 in, float32 out), so a composed graph stays bit-identical to the in-process loop.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from soul_ao.errors import NonFiniteError, ShapeError
from soul_ao.frame_messages import check_frame_array

#: handler(frame, array copy, received_ns), as for a DDS subscription of LoopNode.subscribe_array.
FrameHandler = Callable[[int, np.ndarray, int], None]


@dataclass
class LocalSubscription:
    """One node's wish to receive a topic: served by the bus or, at :meth:`IntraProcessBus.connect`,
    by a DDS reader (``subscribe_dds``) when no node of this process publishes the topic."""

    topic: str                                  # resolved name
    expected_shape: tuple[int, ...] | None
    handler: FrameHandler
    on_refused: Callable[[Exception], None]     # log and count a refused frame (the node's way)
    subscribe_dds: Callable[[], Any]            # creates the ordinary DDS subscription instead

    def deliver(self, frame: int, values: np.ndarray) -> None:
        """Check one frame as a decoded message is checked and hand it to the node (its own copy)."""
        try:
            check_frame_array(values, topic=self.topic, frame=frame, expected_shape=self.expected_shape,
                              check_finite=True)
        except (ShapeError, NonFiniteError) as err:
            self.on_refused(err)
            return
        self.handler(frame, values, time.time_ns())


class IntraProcessBus:
    """Hands frames between the loop nodes of one process (see the module docstring)."""

    def __init__(self) -> None:
        self.published: set[str] = set()        # resolved topics a node of this process publishes
        self.requests: list[LocalSubscription] = []
        self.local: dict[str, list[LocalSubscription]] = {}
        self.connected = False
        self.queue: deque[tuple[str, int, np.ndarray]] = deque()
        self.executor: Any = None
        self.scheduled = False
        #: a recorder of this process (``records(topic)``, ``record_local(topic, data, ns)``), or None
        self.recorder: Any = None
        #: messages published before the recorder was attached (:meth:`expect_recorder`), for it
        self._before_recorder: list[tuple[str, bytes, int]] | None = None

    # --- wiring (while the nodes are built) -------------------------------------------------------
    def advertise(self, topic: str) -> None:
        """A node of this process publishes ``topic`` (resolved name)."""
        self.published.add(topic)

    def subscribe(self, subscription: LocalSubscription) -> None:
        if self.connected:
            raise RuntimeError("IntraProcessBus: subscribe after connect()")
        self.requests.append(subscription)

    def connect(self) -> list[Any]:
        """Once every node is built: serve locally what is published here, the rest through DDS
        (returns the DDS subscriptions made)."""
        made = []
        for request in self.requests:
            if request.topic in self.published:
                self.local.setdefault(request.topic, []).append(request)
            else:
                made.append(request.subscribe_dds())
        self.connected = True
        return made

    def local_readers(self, topic: str) -> int:
        """Readers of ``topic`` (resolved) served by the bus, which DDS does not count (0 before
        :meth:`connect`: nodes ask once the executor runs)."""
        return len(self.local.get(topic, ()))

    def start(self, executor: Any) -> None:
        """Deliver from ``executor``'s tasks from now on (and what was queued before)."""
        self.executor = executor
        self._schedule()

    # --- frames ----------------------------------------------------------------------------------
    def publish(self, topic: str, frame: int, values: np.ndarray) -> None:
        """Queue one frame of ``topic`` for this process's readers (nothing when it has none)."""
        if self.connected and topic not in self.local:
            return
        self.queue.append((topic, frame, np.array(values, dtype=np.float32)))   # a copy: the publisher may reuse its buffer
        self._schedule()

    def expect_recorder(self) -> None:
        """A recorder will join this process: keep what is published until it does (as a writer's
        transient-local history keeps the first frames, the ASM's initial shape, for a late reader)."""
        self._before_recorder = []

    def attach_recorder(self, recorder: Any) -> None:
        """Hand every message of this process to ``recorder`` from now on, and what came before."""
        self.recorder = recorder
        before, self._before_recorder = self._before_recorder or [], None
        for topic, data, published_ns in before:
            recorder.record_local(topic, data, published_ns)

    def record(self, topic: str, data: bytes) -> None:
        """Hand one published message (its CDR bytes) to this process's recorder, if it records ``topic``."""
        if self.recorder is not None:
            self.recorder.record_local(topic, data, time.time_ns())
        elif self._before_recorder is not None:
            self._before_recorder.append((topic, data, time.time_ns()))

    def recorded(self, topic: str) -> bool:
        """Whether this process's recorder records ``topic`` (resolved)."""
        return self.recorder is not None and self.recorder.records(topic)

    def _schedule(self) -> None:
        if self.executor is not None and self.queue and not self.scheduled:
            self.scheduled = True
            self.executor.create_task(self._drain)

    def _drain(self) -> None:
        """Hand over what is queued now; frames the handlers publish wait for the next task."""
        self.scheduled = False
        for _ in range(len(self.queue)):
            topic, frame, values = self.queue.popleft()
            readers = self.local.get(topic, ())
            for i, subscription in enumerate(readers):
                subscription.deliver(frame, values if i == len(readers) - 1 else values.copy())
        self._schedule()
