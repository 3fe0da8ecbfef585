"""The ``main()`` of a loop-node process: one node (:func:`run_node`) or several composed
(:func:`run_nodes`), from ``rclpy.init`` to the process's end.

What it does around the nodes of :mod:`soul_ao.nodes.base`: one BLAS thread, the EventsExecutor,
SIGINT/SIGTERM and the launcher's death as a stop at the next frame boundary, SIGUSR1 for a
traceback, real-time scheduling (:mod:`soul_ao.nodes.scheduling`), the linger and acknowledgements
after the last frame, and bounded leaving (the exit watchdog, the teardown cut and
:func:`soul_ao.nodes.exit_codes.leave`).
"""

from __future__ import annotations

import faulthandler
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any, NoReturn

import rclpy

from soul_ao.errors import SoulAOError
from soul_ao.nodes import exit_codes, scheduling
from soul_ao.nodes.base import LoopNode
from soul_ao.nodes.intra_process import IntraProcessBus
from soul_ao.nodes.parent_watch import PARENT_DEATH_SIGNAL, end_with_parent

#: Seconds a node keeps its writers after max_frames, for readers that matched late: Fast DDS
#: announces a participant every 3 s, and a reader whose first discovery answers were dropped (a
#: busy machine) matches at the next announcement; it then still gets the history (transient-local).
FINISH_LINGER_S = 3.0
#: Seconds a node may take to leave once it stops spinning (linger, acknowledgements, teardown).
EXIT_WATCHDOG_S = 30.0
#: Seconds a node with ``wait_for_recorder`` holds its first frame for the recorder to read its
#: topics; then it goes on, and says which topics the bag may lack the first frames of.
RECORDER_HOLD_S = 20.0
#: Seconds from the node's scheduling line to the executor's first turn (the recorder's hold, at
#: most RECORDER_HOLD_S, included) after which the node writes every thread's Python traceback and
#: native stack to its log and ends with :data:`soul_ao.nodes.exit_codes.STUCK_AT_START`; its
#: launcher starts it once more. (Normal: under 2 s beside two CPU-bound processes.)
START_WATCH_S = 30.0


def run_node(node_class: type[LoopNode], args: Sequence[str] | None = None) -> int:
    """``main()`` of a loop node: init, build, spin (EventsExecutor) until max_frames or a signal.

    SIGINT/SIGTERM, or the death of the launcher (:mod:`soul_ao.nodes.parent_watch`), end the
    spinning at the next frame boundary; the node then publishes its partly
    filled telemetry batches and waits for its readers (a recorder) to acknowledge them, so a run
    stopped by Ctrl-C loses no telemetry. A second signal leaves at once. Leaving is bounded
    (:data:`EXIT_WATCHDOG_S`, to the process's end); SIGUSR1 writes every thread's traceback to the
    node's stderr (its log) and the node runs on. Once ROS is shut down the process ends with its
    exit code at once, without the interpreter's finalization (:func:`soul_ao.nodes.exit_codes.leave`).

    ``-h``/``--help`` before ``--ros-args`` prints the node's parameters, topics and defaults
    (:mod:`soul_ao.nodes.node_help`) and returns 0 without starting ROS.
    """
    argv = list(sys.argv if args is None else args)
    user_args = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    if "-h" in user_args or "--help" in user_args:
        from soul_ao.nodes.node_help import node_help
        print(node_help(node_class))
        return 0
    return run_nodes([node_class], argv)


def run_nodes(node_classes: Sequence[type[LoopNode]], args: Sequence[str] | None = None, *,
              with_recorder: bool = False) -> NoReturn:
    """Several loop nodes composed in one process: one system built once and shared (each stage
    uses its own part of it, as in :class:`soul_ao.loop.LockstepLoop`), one executor; otherwise as
    :func:`run_node`, which is the one-node case. ``with_recorder``: the recorder joins them
    (:mod:`soul_ao.nodes.composed_recorder`): it gets this process's messages without DDS, and
    closes its bag once the loop nodes have published their last frame.

    BLAS is limited to one thread (:func:`soul_ao.threads.limit_blas_threads`, at run time: numpy is
    already imported here, so ``OPENBLAS_NUM_THREADS`` would come too late) before anything is
    computed, so that a node gives the same bits however it was started.
    """
    from soul_ao.threads import limit_blas_threads
    limit_blas_threads()
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=list(sys.argv if args is None else args), signal_handler_options=SignalHandlerOptions.NO)
    stop_signal: list[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        if stop_signal:
            raise KeyboardInterrupt
        stop_signal.append(signum)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    end_with_parent(lambda: _launcher_gone(node_classes, stop_signal))     # (stops as on SIGTERM)
    faulthandler.register(signal.SIGUSR1, all_threads=True)    # kill -USR1: where is it now (into its log)
    nodes: list[LoopNode] = []
    recorder = None
    executor = None
    code = exit_codes.FINISHED
    watchdog = False
    try:
        bus = IntraProcessBus() if len(node_classes) > 1 or with_recorder else None
        if with_recorder:
            bus.expect_recorder()
        for node_class in node_classes:
            nodes.append(node_class(system=nodes[0].system if nodes else None, bus=bus))
        if bus is not None:
            bus.connect()
        if with_recorder:
            from soul_ao.nodes.composed_recorder import ComposedRecorder
            recorder = ComposedRecorder(bus)
        nodes[0].get_logger().info(apply_process_scheduling(nodes))
        exit_codes.arm_start_cut(START_WATCH_S)
        executor = EventsExecutor()
        for node in nodes:
            executor.add_node(node)
            node.start_timers()
        if recorder is not None:
            recorder.start(nodes[0])
        if bus is not None:
            bus.start(executor)
        hold_for_recorder(nodes, stop_signal)
        started = False
        while not stop_signal and (waiting := [n for n in nodes if not n.finished.done()]):
            # (with a timeout: without one, Kilted's EventsExecutor busy-waits)
            executor.spin_until_future_complete(waiting[0].finished, timeout_sec=0.2)
            if not started:                         # the executor turns: the start cut stands down
                started = True
                exit_codes.disarm_start_cut()
        exit_codes.disarm_start_cut()               # (stopped before its first turn: down too)
        watchdog = _arm_exit_watchdog()
        if not stop_signal:
            # Stay a moment after the last frame: an observer whose reader matched these nodes'
            # writers late (discovery is asynchronous) still gets the history (transient-local).
            time.sleep(FINISH_LINGER_S)
        for node in nodes:
            node.flush_telemetry()                  # (nothing left after max_frames)
            node.wait_all_acked(timeout_s=1.0 if stop_signal else 2.0)
        if recorder is not None:                    # (the last events came by DDS: its readers drain them)
            if not recorder.close():
                code = exit_codes.ERROR
        nodes[0].get_logger().info("run complete: every frame published; leaving ROS")
        watchdog = exit_codes.arm_teardown_cut()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SoulAOError as err:
        names = ", ".join(c.NODE_NAME for c in node_classes)
        print(f"{names}: error: {err}", file=sys.stderr)
        code = exit_codes.ERROR
    finally:
        exit_codes.disarm_start_cut()
        watchdog = watchdog or _arm_exit_watchdog()
        if recorder is not None:
            if not recorder.close():                # (a no-op once closed above)
                code = exit_codes.ERROR
        if executor is not None:
            executor.shutdown()
        if recorder is not None:
            recorder.destroy()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    # run_nodes is the main() of its process: it leaves here, skipping the interpreter's finalization
    # (see exit_codes.leave); the watchdog stays armed until then.
    exit_codes.leave(code)


def _launcher_gone(node_classes: Sequence[type[LoopNode]], stop_signal: list[int]) -> None:
    """The process that started these nodes died (:mod:`soul_ao.nodes.parent_watch`): stop as on SIGTERM."""
    if not stop_signal:
        names = ", ".join(c.NODE_NAME for c in node_classes)
        print(f"{names}: the launcher (parent process) is gone: stopping", file=sys.stderr, flush=True)
        stop_signal.append(int(PARENT_DEATH_SIGNAL))


def apply_process_scheduling(nodes: Sequence[LoopNode]) -> str:
    """Real-time scheduling of this process from its nodes' ``rt_priority`` (the highest) and ``cpus``
    (their union); one line saying what was done, or why the OS did not permit it."""
    priority = max(n.rt_priority for n in nodes)
    cpus = sorted({c for n in nodes for c in n.cpus})
    return f"scheduling: {scheduling.apply_scheduling(priority, cpus)}"


def hold_for_recorder(nodes: Sequence[LoopNode], stop_signal: Sequence[int], timeout_s: float = RECORDER_HOLD_S) -> None:
    """Before the first frame, while the executor does not spin yet: wait until the recorder reads
    every recorded topic that the nodes with ``wait_for_recorder`` publish, from their writers'
    side (:meth:`LoopNode.unrecorded_writers`). Messages that come in meanwhile wait in the
    readers' queues. A fresh loop is held at frame 0 by the turbulence source anyway; a node
    respawned into a running loop is not, and would otherwise run through the frames the loop
    missed before the recorder has matched its writers: they would be lost to the bag. (The source
    holds frame 0 itself, spinning, and says what it waits for: ``HOLDS_FRAME_ZERO``.)"""
    holding = [n for n in nodes if n.wait_for_recorder and not n.HOLDS_FRAME_ZERO]
    deadline = time.monotonic() + timeout_s
    while holding and not stop_signal:
        unread = [t for n in holding for t in n.unrecorded_writers()]
        if not unread:
            return
        if time.monotonic() >= deadline:
            holding[0].get_logger().warning(
                f"wait_for_recorder: after {timeout_s:g} s the recorder does not read {', '.join(unread)}: "
                "going on (the bag may lack their first frames)")
            return
        time.sleep(0.02)


def _arm_exit_watchdog() -> bool:
    """Bound the time left to the process: after :data:`EXIT_WATCHDOG_S` a C-level watchdog writes
    every thread's traceback (to the node's log) and ends the process with exit code 1.

    Armed from the last frame until the run is complete (linger, acknowledgements); then
    :func:`soul_ao.nodes.exit_codes.arm_teardown_cut` takes over. The hang this watchdog was made
    for was found with the traceback it writes: see :data:`soul_ao.nodes.exit_codes.TEARDOWN_CUT`."""
    faulthandler.dump_traceback_later(EXIT_WATCHDOG_S, exit=True)
    return True


def install_sigterm_as_interrupt() -> None:
    """Make SIGTERM raise KeyboardInterrupt (for processes that are not rclpy-signal-handled)."""
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
