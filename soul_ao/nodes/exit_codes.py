"""Exit codes of the node processes, for the launchers (``soul-ao up``, :class:`soul_ao.nodes.graph.LoopGraph`),
the teardown cut that gives one of them, and :func:`leave`, how a node process ends once its work is done.

No ROS import here: a launcher reads these without rclpy.
"""

from __future__ import annotations

import atexit
import faulthandler
import math
import os
import signal
import sys
from typing import NoReturn

from soul_ao.nodes.native_stacks import stop_watchers, watch_native_stacks

#: The run ended as asked (max_frames, or a stop signal): every frame published and acknowledged.
FINISHED = 0
#: A bad configuration or input, named on stderr.
ERROR = 2
#: The exit watchdog: the node did not leave within ``EXIT_WATCHDOG_S`` of its last frame (its log
#: has every thread's traceback); faulthandler's exit code.
EXIT_WATCHDOG = 1
#: The run was complete, but the node's ROS teardown hung and was cut (its log has the traceback).
#: Caught once with a traceback (a stress loop of ~200 four-node graphs, 2026-12-16): rclpy's
#: ``Node.destroy_node`` (the node's own finalizer, rcl_node_fini with its rosout publisher, after
#: every publisher and subscription was destroyed) never returned, with no other Python thread
#: alive, so the hang is inside rcl/rmw/Fast DDS. Before, a node exiting 1 (the exit watchdog) after
#: its last frame failed 2 of 7 full test-suite runs, where the phase was not logged. The frames
#: were all delivered; the peers see the node leave when its participant's lease ends. The cut is
#: SIGALRM, whose handler is libc's ``_exit(signum)``: 14. Cut 24 times more in a stress loop
#: (bench/stress_teardown.py, 2026-12-22, the 2-core VM beside another graph's SCHED_FIFO nodes, load
#: ~20): each in the interpreter's finalization, not in ROS (no Python frame, the main thread running,
#: its CPU time growing 10-30 ms a second: starved); the 11 native dumps that finished there all show
#: ``gc_collect_main``. Hence :func:`leave`.
TEARDOWN_CUT = int(signal.SIGALRM)
#: Exit codes of a node that finished its run (a launcher reports TEARDOWN_CUT as a warning).
FINISHED_CODES = (FINISHED, TEARDOWN_CUT)
#: The node did not reach its executor's first turn within its start cut (:func:`arm_start_cut`;
#: its log has every thread's traceback and native stack): SIGUSR2, whose handler is libc's
#: ``_exit(signum)``: 12. Seen on a loaded 2-core machine, about once in 250 node starts: a loop node
#: logged its scheduling line and then nothing, not even that its launcher had gone (its main
#: thread never came back from a C call). It had done no frame, so its launcher starts it once more
#: (:class:`soul_ao.nodes.graph.LoopGraph`): nothing is lost.
STUCK_AT_START = int(signal.SIGUSR2)
#: Seconds the ROS teardown of a process whose work is complete may take before every thread's
#: Python traceback (faulthandler) and native stack (:mod:`soul_ao.nodes.native_stacks`) go to its
#: log; TEARDOWN_CUT_S later it ends with TEARDOWN_CUT. Normal teardown takes 10-30 ms; a native
#: dump takes ~0.6 s (py-spy), ~5 s (gdb) on an idle machine.
TEARDOWN_WATCHDOG_S = 3.0
TEARDOWN_CUT_S = 9.0


def describe(code: int) -> str:
    """A few words on a node's exit code, for a launcher's message."""
    if code == FINISHED:
        return "finished"
    if code == TEARDOWN_CUT:
        return f"finished; its ROS teardown hung and was cut (exit code {code}; traceback in its log)"
    if code == EXIT_WATCHDOG:
        return f"did not leave in time or raised (exit code {code}; traceback in its log)"
    if code == ERROR:
        return f"refused its configuration or input (exit code {code})"
    if code == STUCK_AT_START:
        return f"stuck at start, short of its first turn (exit code {code}; its stacks in its log)"
    if code < 0:
        return f"killed by signal {-code}"
    return f"exit code {code}"


def arm_teardown_cut(watchdog_s: float = TEARDOWN_WATCHDOG_S, cut_s: float = TEARDOWN_CUT_S) -> bool:
    """Bound the ROS teardown of a process whose work is complete, whatever holds the GIL.

    After ``watchdog_s`` faulthandler writes every thread's traceback to stderr (it needs no GIL)
    and a watcher process started now writes every thread's native stack there (py-spy or gdb,
    where installed: :func:`soul_ao.nodes.native_stacks.watch_native_stacks`); ``cut_s`` later
    SIGALRM, whose handler is libc's ``_exit`` itself (no Python code runs, so a C call that holds
    the GIL cannot stop it), ends the process with :data:`TEARDOWN_CUT` (the signal's number). This
    also bounds the interpreter's own exit, where faulthandler is already off (the native watcher
    still sees it). Any earlier faulthandler watchdog is replaced. Returns True once armed.
    """
    if not _exit_on(signal.SIGALRM):
        faulthandler.dump_traceback_later(watchdog_s + cut_s, exit=True)     # (not seen on Linux)
        return True
    faulthandler.cancel_dump_traceback_later()
    faulthandler.dump_traceback_later(watchdog_s, exit=False)
    watch_native_stacks(watchdog_s, "in its ROS teardown")
    signal.alarm(int(math.ceil(watchdog_s + cut_s)))
    return True


def arm_start_cut(after_s: float) -> None:
    """Bound a node's start, whatever holds the GIL: if :func:`disarm_start_cut` is not called within
    ``after_s``, faulthandler writes every thread's traceback to stderr, a watcher process writes
    every native stack there, then sends SIGUSR2, whose handler is libc's ``_exit``: the process
    ends with :data:`STUCK_AT_START` (no Python code runs, so a C call that never returns cannot
    stop it)."""
    global _start_cut_armed
    faulthandler.dump_traceback_later(after_s, exit=False)
    then = int(signal.SIGUSR2) if _exit_on(signal.SIGUSR2) else None
    watch_native_stacks(after_s, "short of its executor's first turn", then_signal=then)
    _start_cut_armed = True


def disarm_start_cut() -> None:
    """The node has started (or stops before it did): stand the start cut down, SIGUSR2 back to its
    default action. Once disarmed, a no-op: the exit watchdog and teardown cut armed later stay."""
    global _start_cut_armed
    if _start_cut_armed:
        _start_cut_armed = False
        faulthandler.cancel_dump_traceback_later()
        stop_watchers()
        signal.signal(signal.SIGUSR2, signal.SIG_DFL)


_start_cut_armed = False


def _exit_on(sig: int) -> bool:
    """Make libc's ``_exit`` the C handler of ``sig``: the process ends with the signal's number,
    from whichever thread takes it, without the GIL. False where the handler cannot be set."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    libc.signal.restype = ctypes.c_void_p
    libc.signal.argtypes = [ctypes.c_int, ctypes.c_void_p]
    return libc.signal(int(sig), ctypes.cast(libc._exit, ctypes.c_void_p).value) != ctypes.c_void_p(-1).value


def leave(code: int) -> NoReturn:
    """End this process now with ``code``, without the interpreter's finalization: the atexit
    callbacks run, Python's stdout and stderr and C's stdio buffers (rcutils logs through them) are
    flushed, then ``os._exit``.

    For the main() of a node process once its ROS teardown is done (context shut down, its log
    written): the finalization left would only free memory, at a cost of 0.23-0.26 s of CPU per
    loop node (measured on the 2-core VM: 0.012 s with ``os._exit``). Starved of CPU there (beside
    a real-time graph whose SCHED_FIFO processes took most of both cores, load ~20), it took up to
    14 s of wall time, and 24 of 132 node exits were cut (exit 14): the cut counted the
    interpreter's exit, not a ROS hang (see :data:`TEARDOWN_CUT`).
    """
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):       # (closed, or its reader gone: nothing more to say)
            pass
    import ctypes

    ctypes.CDLL(None).fflush(None)
    os._exit(code)
