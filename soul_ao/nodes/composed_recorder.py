"""The recorder composed into a process of loop nodes (``python -m soul_ao.nodes.composed ... recorder``).

rosbag2's recorder is a composable node for the reason this exists: a recorder in its own process
takes every message of every loop topic through the middleware, one wake-up of another process
each (on the project's 2-core VM that wake-up, ~0.1 ms, is what a message costs, not its bytes).
Composed, the recorder gets the loop's messages from the :class:`~soul_ao.nodes.intra_process.IntraProcessBus`
as the CDR bytes the publisher writes to DDS, at their publication (log time = publish time), and
takes only the other topics (events, diagnostics, ``/rosout``, ``/parameter_events``, topics of
other processes) from DDS, in take rounds every :data:`soul_ao.nodes.recorder.TAKE_PERIOD_S` on the
process's executor (one thread: no lock, no GIL hand-over). The bag, its report and its options
(ROS parameters of the node ``recorder``) are those of the recorder alone.

A write error (disk full) stops the recording, says so with the bag's path, and the loop goes on.
"""

from __future__ import annotations

import sys
from typing import Any

from soul_ao.errors import SoulAOError
from soul_ao.nodes.intra_process import IntraProcessBus


class ComposedRecorder:
    """The recorder node of a composed process: built after the loop nodes, driven by a timer of
    ``host`` (a loop node of the process)."""

    NODE_NAME = "recorder"

    def __init__(self, bus: IntraProcessBus) -> None:
        from rclpy.node import Node

        from soul_ao.nodes.recorder import Recorder, options_from_node

        self.bus = bus
        self.node = Node(self.NODE_NAME)
        self.recorder = Recorder(options_from_node(self.node), self.node, local_topics=bus.published)
        from soul_ao.nodes.recorder import REPORT_KEY
        from soul_ao.nodes.recorder_run import RunCapture

        self.recorder.run = RunCapture(self.node, self.recorder.report_rows, REPORT_KEY)   # the bag's run record
        self.timer: Any = None
        self.closed = False

    def start(self, host: Any) -> None:
        """First discovery, then a take round every TAKE_PERIOD_S on ``host``'s executor."""
        from soul_ao.nodes.recorder import TAKE_PERIOD_S

        self.recorder.start()
        self.bus.attach_recorder(self.recorder)
        self.timer = host.create_timer(TAKE_PERIOD_S, self.take_round)

    def take_round(self) -> None:
        try:
            self.recorder.take_round(0)
        except SoulAOError as err:
            self.fail(err)

    def fail(self, err: Exception) -> None:
        """Stop recording after a write error; the loop goes on."""
        self.bus.recorder = None
        if self.timer is not None:
            self.timer.cancel()
        self.recorder.error = err
        print(f"recorder: error: {err}; recording stopped, the loop goes on (what was written stays "
              f"readable: soul-ao bag repair {self.recorder.output})", file=sys.stderr, flush=True)

    def close(self) -> bool:
        """Write what is left, finish the bag and print the report; True if the bag is whole."""
        from soul_ao.nodes.recorder import print_report

        if self.closed:
            return self.recorder.error is None
        self.closed = True
        self.bus.recorder = None
        if self.timer is not None:
            self.timer.cancel()
        try:
            if self.recorder.error is None:
                self.recorder.drain()
            print_report(self.recorder, self.recorder.close())
        except Exception as err:        # after a write error the writer may fail in other ways: say it
            print(f"recorder: error: cannot finish bag {self.recorder.output}: {err}", file=sys.stderr, flush=True)
            return False
        return self.recorder.error is None

    def destroy(self) -> None:
        self.node.destroy_node()
