"""Real-time scheduling of a process (soul_ao.nodes.scheduling), without ROS: what is refused, in
words, and what the OS ends up doing to every thread of a real process."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from soul_ao.nodes import scheduling
from soul_ao.nodes.scheduling import SchedulingError

#: A child process with two extra threads asks for SCHED_FIFO (priority, pinned to CPU 0) and prints
#: the policy and priority of every one of its threads, then the line apply_scheduling returned.
CHILD = """
import os, sys, threading, time
from soul_ao.nodes import scheduling
stop = threading.Event()
threads = [threading.Thread(target=stop.wait) for _ in range(2)]
for t in threads: t.start()
said = scheduling.apply_scheduling(int(sys.argv[1]), (0,))
for tid in scheduling.process_threads():
    print(tid, os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority, sorted(os.sched_getaffinity(tid)))
late = threading.Thread(target=lambda: print("late", os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
late.start(); late.join()
print("said:", said)
stop.set()
"""


def run_child(priority: int, prefix: list[str] = ()) -> tuple[list[list[str]], str]:
    out = subprocess.run([*prefix, sys.executable, "-c", CHILD, str(priority)], capture_output=True, text=True,
                         timeout=60, check=True).stdout.splitlines()
    rows = [line.split(maxsplit=3) for line in out if line[0].isdigit()]
    late = next(line for line in out if line.startswith("late"))
    said = next(line for line in out if line.startswith("said:"))
    return rows + [late.split()], said


def test_bad_priorities_and_cpus_are_refused_in_words():
    low, high = scheduling.priority_range()
    assert scheduling.check_priority(0) == 0 and scheduling.check_priority(low) == low
    for bad in (-1, high + 1, 1000, True, "20"):
        with pytest.raises(SchedulingError, match=f"0 \\(normal scheduling\\) or {low}..{high}"):
            scheduling.check_priority(bad)
    assert scheduling.parse_cpus("0,2-3, 5") == (0, 2, 3, 5) and scheduling.parse_cpus("") == ()
    for bad in ("a", "3-1", "-2", "1-x"):
        with pytest.raises(SchedulingError, match="CPU list"):
            scheduling.parse_cpus(bad)
    missing = max(os.sched_getaffinity(0)) + 1
    with pytest.raises(SchedulingError, match=f"CPU {missing} not on this machine: .* may use are "
                                              f"{scheduling.format_cpus(os.sched_getaffinity(0))}"):
        scheduling.check_cpus([0, missing])
    assert scheduling.format_cpus([0, 1, 2, 5, 7, 8]) == "0-2,5,7-8"


def test_affinity_entries_name_a_process_of_the_graph():
    assert scheduling.parse_affinity(["controller=0", "asm=0"], ["controller", "asm"]) == {"controller": (0,),
                                                                                         "asm": (0,)}
    with pytest.raises(SchedulingError, match="no process 'controler' in this graph \\(processes: controller, asm\\)"):
        scheduling.parse_affinity(["controler=0"], ["controller", "asm"])
    with pytest.raises(SchedulingError, match="expected PROCESS=CPUS"):
        scheduling.parse_affinity(["controller"], ["controller"])


@pytest.mark.skipif(scheduling.realtime_refusal(20) is not None, reason="this user may not use SCHED_FIFO here")
def test_every_thread_of_the_process_runs_fifo_and_pinned_and_new_threads_inherit_it():
    rows, said = run_child(17)
    assert len(rows) >= 4, rows                           # main + 2 threads (+ any the interpreter has) + late
    for row in rows:
        policy, priority = int(row[-2] if row[0] == "late" else row[1]), int(row[-1] if row[0] == "late" else row[2])
        assert (policy, priority) == (os.SCHED_FIFO, 17), row
    assert all(row[3] == "[0]" for row in rows if row[0] != "late"), rows
    assert "SCHED_FIFO priority 17" in said and "pinned to CPU 0" in said


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None,
                    reason="needs root and setpriv to run a child as an unprivileged user")
def test_without_permission_one_line_says_how_to_permit_it_and_the_process_goes_on_normally():
    nobody = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "--inh-caps=-all", "--bounding-set=-all"]
    env_ok = subprocess.run([*nobody, sys.executable, "-c", "import soul_ao"], capture_output=True, timeout=60)
    if env_ok.returncode != 0:
        pytest.skip(f"the unprivileged user cannot import soul_ao from this venv: {env_ok.stderr[-200:]!r}")
    if subprocess.run([*nobody, "sh", "-c", "test $(ulimit -r) -lt 20"], timeout=10).returncode != 0:
        pytest.skip("the unprivileged user has an rtprio limit >= 20 here")
    rows, said = run_child(20, nobody)
    assert all(int(row[1]) == os.SCHED_OTHER for row in rows), rows
    assert "not permitted" in said and "rtprio" in said and "limits.conf" in said and "normal priority" in said, said


@pytest.mark.parametrize("args,words", [
    (["--rt-priority", "100"], "real-time priority must be 0 (normal scheduling) or 1..99"),
    (["--cpu", "controller=4096"], "CPU 4096 not on this machine"),
    (["--cpu", "controler=0"], "no process 'controler' in this graph"),
    (["--pacing", "fast"], "invalid choice: 'fast' (choose from 'lockstep', 'paced', 'realtime')"),
])
def test_up_refuses_bad_scheduling_and_pacing_in_words_before_anything_starts(tmp_path, args, words):
    got = subprocess.run([sys.executable, "-m", "soul_ao.cli", "up", "--frames", "10", *args], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path, env={**os.environ, "SOUL_AO_CACHE": str(tmp_path)})
    assert got.returncode == 2 and words in got.stderr, got.stderr
    assert "soul-ao up: profile" not in got.stdout and not list(tmp_path.iterdir())    # nothing built or started
