"""Real-time scheduling of the graph's processes: SCHED_FIFO priority and CPU affinity, as an RTC does.

On a shared machine a frame is late because the loop's threads wait for a core behind other work
(a test, a browser), not because the work is slow: measured on the project's 2-core VM, a 250 Hz
real-time graph beside two CPU-bound processes missed or was late on 325 of 6000 frames at normal
priority and on none under SCHED_FIFO. Real RTCs (CACAO, DARC, pyRTC) pin and prioritise their loop
threads for this reason; this module does it for a node process:

- :func:`apply_scheduling` gives every thread of the calling process (the Python thread and the
  middleware's receive threads, all of which carry a frame) SCHED_FIFO at ``priority`` and, when
  asked, pins them to ``cpus``. Threads created afterwards inherit both.
- Nothing of soul_ao busy-waits: every loop node sleeps in its executor between frames (the
  EventsExecutor is always spun with a timeout), the recorder sleeps :data:`soul_ao.nodes.recorder.TAKE_PERIOD_S`
  between take rounds, so a real-time thread leaves its core whenever it has nothing to do. The
  kernel's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 950000 of 1000000 us by
  default) keeps 5 % of every core for normal processes even if something went wrong.
- The loop nodes run at ``priority``; the recorder at :data:`RECORDER_BELOW` below it (it preempts
  everything but the loop, so it keeps up with what the loop publishes whenever the loop leaves it
  a core) and the live view at normal priority (it shows a rate-limited sample and may lag).
- Where the OS does not permit it (no root, no CAP_SYS_NICE, ``ulimit -r`` below the priority),
  :func:`realtime_refusal` says why and how to permit it in one line, and the process goes on at
  normal priority.

No ROS here: ``soul-ao up`` checks the request (:func:`check_request`) before anything starts.
"""

from __future__ import annotations

import os
import resource
from collections.abc import Iterable, Sequence
from pathlib import Path

from soul_ao.errors import SoulAOError

#: 0 = normal scheduling (SCHED_OTHER); 1..99 = SCHED_FIFO at that priority.
NORMAL = 0
#: The recorder runs this many priority levels below the loop nodes (never below 1).
RECORDER_BELOW = 5
#: CAP_SYS_NICE's bit in /proc/self/status's CapEff.
_CAP_SYS_NICE = 23


class SchedulingError(SoulAOError):
    """A priority or CPU set that cannot be asked for on this machine."""


def priority_range() -> tuple[int, int]:
    """(lowest, highest) SCHED_FIFO priority of this OS (1, 99 on Linux)."""
    return os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)


def check_priority(priority: int) -> int:
    """``priority`` if it is 0 (normal) or a SCHED_FIFO priority of this OS, else SchedulingError."""
    low, high = priority_range()
    if isinstance(priority, bool) or not isinstance(priority, int) or not (priority == NORMAL or low <= priority <= high):
        raise SchedulingError(f"real-time priority must be {NORMAL} (normal scheduling) or {low}..{high} "
                              f"(SCHED_FIFO), got {priority!r}")
    return priority


def parse_cpus(text: str) -> tuple[int, ...]:
    """``"0,2-3"`` -> (0, 2, 3); ``""`` -> () (no pinning). SchedulingError on anything else."""
    cpus: set[int] = set()
    for part in (p.strip() for p in str(text).split(",")):
        if not part:
            continue
        first, _, last = part.partition("-")
        try:
            lo, hi = int(first), int(last or first)
        except ValueError:
            raise SchedulingError(f"CPU list {text!r}: {part!r} is not a CPU number or range (e.g. 0,2-3)") from None
        if lo < 0 or hi < lo:
            raise SchedulingError(f"CPU list {text!r}: {part!r} is not a valid range")
        cpus.update(range(lo, hi + 1))
    return tuple(sorted(cpus))


def check_cpus(cpus: Iterable[int]) -> tuple[int, ...]:
    """``cpus`` if this process may run on every one of them, else SchedulingError naming the ones it may."""
    cpus = tuple(sorted(set(cpus)))
    allowed = os.sched_getaffinity(0)
    missing = [c for c in cpus if c not in allowed]
    if missing:
        raise SchedulingError(f"CPU {', '.join(map(str, missing))} not on this machine: the CPUs this process may "
                              f"use are {format_cpus(allowed)}")
    return cpus


def format_cpus(cpus: Iterable[int]) -> str:
    """(0, 1, 2, 5) -> ``"0-2,5"``."""
    ordered, parts = sorted(set(cpus)), []
    for c in ordered:
        if parts and c == parts[-1][1] + 1:
            parts[-1][1] = c
        else:
            parts.append([c, c])
    return ",".join(str(a) if a == b else f"{a}-{b}" for a, b in parts)


def parse_affinity(entries: Sequence[str], processes: Sequence[str]) -> dict[str, tuple[int, ...]]:
    """``["controller=1", "wfs_camera=0,1"]`` -> {process: cpus}, each process among ``processes``
    and each CPU one this machine has; SchedulingError naming the entry otherwise."""
    affinity: dict[str, tuple[int, ...]] = {}
    for entry in entries:
        name, sep, cpus = entry.partition("=")
        if not sep or not name:
            raise SchedulingError(f"--cpu {entry!r}: expected PROCESS=CPUS, e.g. controller=1 or wfs_camera=0-1")
        if name not in processes:
            raise SchedulingError(f"--cpu {entry!r}: no process {name!r} in this graph (processes: {', '.join(processes)})")
        parsed = check_cpus(parse_cpus(cpus))
        if not parsed:
            raise SchedulingError(f"--cpu {entry!r}: names no CPU")
        affinity[name] = parsed
    return affinity


def realtime_refusal(priority: int) -> str | None:
    """Why this process may not use SCHED_FIFO at ``priority`` (with how to permit it), or None if it may."""
    if priority == NORMAL or os.geteuid() == 0 or _has_cap_sys_nice():
        return None
    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if soft == resource.RLIM_INFINITY or soft >= priority:
        return None
    return (f"real-time scheduling (SCHED_FIFO {priority}) not permitted: not root, no CAP_SYS_NICE, rtprio limit "
            f"{soft} (`ulimit -r`); permit it with a line `{os.environ.get('USER', 'user')} - rtprio 99` in "
            f"/etc/security/limits.conf (then log in again), or `sudo setcap cap_sys_nice+ep <python>`; "
            f"running at normal priority")


def _has_cap_sys_nice() -> bool:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> _CAP_SYS_NICE & 1)
    except (OSError, ValueError, IndexError):
        pass
    return False


def process_threads() -> list[int]:
    """Thread ids of this process (Linux: ``/proc/self/task``), the calling thread's at least."""
    try:
        return sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return [0]


def apply_scheduling(priority: int = NORMAL, cpus: Sequence[int] = ()) -> str:
    """Give every thread of this process SCHED_FIFO at ``priority`` (0: leave the scheduling as it is)
    and pin them to ``cpus`` (empty: leave the affinity); returns one line saying what was done, or
    why real time was not permitted (the process then goes on at normal priority).
    """
    check_priority(priority)
    cpus = check_cpus(cpus)
    said = []
    if cpus:
        for tid in process_threads():
            os.sched_setaffinity(tid, cpus)
        said.append(f"pinned to CPU {format_cpus(cpus)}")
    if priority != NORMAL:
        refusal = realtime_refusal(priority)
        if refusal is None:
            try:
                for tid in process_threads():
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
                said.append(f"SCHED_FIFO priority {priority}, every thread")
            except PermissionError as err:
                refusal = (f"real-time scheduling (SCHED_FIFO {priority}) refused by the OS ({err}); "
                           f"running at normal priority")
        if refusal is not None:
            said.append(refusal)
    return "; ".join(said) if said else "normal scheduling"


def describe_current() -> dict[str, object]:
    """This process's scheduling now (for the diagnostics): policy, priority, CPUs."""
    policy = os.sched_getscheduler(0)
    return {"policy": {os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr"}.get(policy, "other"),
            "priority": os.sched_getparam(0).sched_priority, "cpus": format_cpus(os.sched_getaffinity(0))}
