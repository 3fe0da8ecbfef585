"""Native stacks of a stuck process, taken from outside: the C frames under a Python call that never returns.

faulthandler writes where each thread is in Python; a hang inside rcl/rmw/Fast DDS needs the C
frames below that call too, which only a debugger attached from another process can read.
:func:`watch_native_stacks` starts that other process in advance (a hung C call may hold the GIL,
so nothing in this process could start it then): one ``bash`` that waits on a pipe whose write end
only this process holds. If the pipe closes (the process is gone) it leaves at once; if it is
still open ``after_s`` later, it writes the state of every thread (from /proc) and runs ``py-spy
dump --native`` (Python and C frames of every thread; gdb's ``thread apply all bt`` where py-spy is
not installed) on this process, into this process's stderr (a node's log). No ROS import here.
"""

from __future__ import annotations

import ctypes
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

#: Seconds one dump may take (py-spy: ~0.6 s on the 2-core VM; gdb: ~5 s, it loads the symbols).
DUMP_TIMEOUT_S = 60
#: The line the watcher writes before the stacks (a launcher or a stress loop can grep for it).
HEADER = "native stacks of every thread"
#: A shell loop writing, for each thread of ``pid``: id, name, state (R running, S sleeping, D in
#: I/O...), the kernel function it waits in and its CPU time in clock ticks (user, system): whether
#: a stuck thread waits (futex) or spins, even where no dump tool is installed or it fails.
THREAD_STATES = ("for t in /proc/{pid}/task/*; do s=$(sed 's/.*) //' $t/stat) && set -- $s && "
                 "echo \"thread ${{t##*/}} $(cat $t/comm): state $1, waits in $(cat $t/wchan), "
                 "cpu ticks ${{12}}+${{13}}\"; done")
_PR_SET_PTRACER = 0x59616D61           # Yama: let the given process (and its children) attach to this one

#: The watchers started in this process (each holds its pipe until the process ends).
_watchers: list[tuple[subprocess.Popen, int]] = []


def dump_command(pid: int) -> list[str] | None:
    """The command that writes every thread's native stack of ``pid`` to stdout: py-spy (beside this
    interpreter or on PATH), else gdb; None if neither is installed."""
    beside = Path(sys.executable).with_name("py-spy")
    py_spy = str(beside) if beside.is_file() else shutil.which("py-spy")
    if py_spy:
        return [py_spy, "dump", "--native", "--pid", str(pid)]
    gdb = shutil.which("gdb")
    if gdb:
        return [gdb, "-p", str(pid), "-batch", "-ex", "thread apply all bt"]
    return None


def watch_native_stacks(after_s: float, what: str, then_signal: int | None = None) -> bool:
    """Have this process's thread states and native stacks written to its stderr if it is still alive
    ``after_s`` from now (the states alone where neither py-spy nor gdb is installed); ``what`` says
    what it is doing (for the header line); ``then_signal``: sent to the process once they are
    written. Returns False (and writes why) when the watcher cannot start; the process goes on
    either way."""
    pid = os.getpid()
    command = dump_command(pid)
    tool = Path(command[0]).name if command else "no py-spy or gdb installed: thread states only"
    header = f"soul_ao: pid {pid} still {what} after {after_s:g} s: {HEADER} ({tool}):"
    script = (f"read -r -t {after_s:g} _; [ $? -gt 128 ] || exit 0\n"      # (> 128: timed out; 1: EOF, pid gone)
              f"echo {shlex.quote(header)} >&2\n"
              f"{THREAD_STATES.format(pid=pid)} >&2\n")
    if command:
        script += f"timeout --foreground {DUMP_TIMEOUT_S} {shlex.join(command)} >&2\n"
    if then_signal is not None:
        script += f"kill -{int(then_signal)} {pid}\n"
    read_end, write_end = os.pipe()             # (both non-inheritable: no other child keeps it open)
    try:
        watcher = subprocess.Popen(["bash", "-c", script], stdin=read_end, stdout=subprocess.DEVNULL)
    except OSError as err:
        os.close(write_end)
        print(f"soul_ao: pid {pid}: the native-stack watcher did not start: {err}", file=sys.stderr, flush=True)
        return False
    finally:
        os.close(read_end)
    ctypes.CDLL(None).prctl(_PR_SET_PTRACER, watcher.pid, 0, 0, 0)   # (EINVAL without Yama: nothing to do)
    _watchers.append((watcher, write_end))
    return True


def stop_watchers() -> None:
    """Stand down every watcher this process started (what it watched for is over): each sees its
    pipe close and leaves without writing."""
    while _watchers:
        _, write_end = _watchers.pop()
        os.close(write_end)
