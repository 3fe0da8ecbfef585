"""A node process ends with its launcher.

A node whose launcher (``soul-ao up``, :class:`soul_ao.nodes.graph.LoopGraph`, a test harness) dies
without stopping it, e.g. killed with SIGKILL, would otherwise run on, idle, for ever (seen: orphans
idle for 50-80 min). :func:`end_with_parent` asks Linux to signal the node when its parent goes
(``prctl(PR_SET_PDEATHSIG)``, as ``ros2 launch`` nodes are not, but systemd units are), and the node
then stops as on SIGTERM: it publishes its last telemetry and leaves; the recorder finishes its bag.

The kernel sends that signal when the parent *thread* that started the process ends, not only the
parent process: a launcher that starts nodes from a worker thread would stop them when the thread
returns. So the signal is :data:`PARENT_DEATH_SIGNAL` (SIGHUP, which nothing else sends a node
started in its own session), and its handler stops the node only when the parent process is really
gone (``os.getppid()`` changed: the node was reparented); otherwise it ignores it and stays armed.

A launcher that names itself in the environment (:func:`launcher_environment`) also closes the race
of a launcher that died before the node armed the watch: the node then stops at once.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Callable

#: Environment variable holding the launcher's pid (set by :func:`launcher_environment`).
LAUNCHER_PID_ENV = "SOUL_AO_LAUNCHER_PID"
#: The signal the kernel sends the node when its parent thread ends.
PARENT_DEATH_SIGNAL = signal.SIGHUP
_PR_SET_PDEATHSIG = 1


def launcher_environment() -> dict[str, str]:
    """Environment a launcher gives the processes it starts: its own pid."""
    return {LAUNCHER_PID_ENV: str(os.getpid())}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def end_with_parent(on_parent_death: Callable[[], None]) -> bool:
    """Call ``on_parent_death()`` (in the main thread, from a signal handler) when this process's
    parent dies; at once if the launcher named by :data:`LAUNCHER_PID_ENV` is gone already.

    Must be called from the main thread. Returns False where the kernel offers no parent-death signal
    (not Linux), or where SIGHUP is ignored (``nohup``: the user asked the process to outlive its
    shell): the process then outlives its launcher.
    """
    if not sys.platform.startswith("linux") or signal.getsignal(PARENT_DEATH_SIGNAL) == signal.SIG_IGN:
        return False                    # (SIGHUP ignored: started under nohup, to outlive its shell)
    parent = os.getppid()

    def on_signal(_signum: int, _frame: object) -> None:
        if os.getppid() != parent:      # reparented: the parent process is gone (not just its thread)
            on_parent_death()

    signal.signal(PARENT_DEATH_SIGNAL, on_signal)
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(PARENT_DEATH_SIGNAL), 0, 0, 0) != 0:
        return False
    launcher = int(os.environ.get(LAUNCHER_PID_ENV) or 0)
    # the launcher died before the prctl (this process was reparented already)
    if launcher and parent != launcher and not _alive(launcher):
        on_parent_death()
    return True
