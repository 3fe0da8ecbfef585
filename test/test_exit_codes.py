"""The start and teardown cuts: a node cannot hang short of its first executor turn, nor in its ROS
teardown once its run is complete, even in a C call that holds the GIL; it leaves with exit code 12
(stuck at start) or 14 (teardown cut), its Python tracebacks and native stacks in the log."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

from soul_ao.nodes import exit_codes, native_stacks

HANG_HOLDING_THE_GIL = """
import ctypes
from soul_ao.nodes.exit_codes import arm_teardown_cut
arm_teardown_cut(0.5, 2.0)
ctypes.PyDLL(None).sleep(60)          # PyDLL keeps the GIL: no Python thread or handler can run
print("not cut")
"""


def test_a_hung_teardown_is_cut_with_its_own_code_and_a_traceback():
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-c", HANG_HOLDING_THE_GIL], capture_output=True, text=True, timeout=30)
    took = time.monotonic() - start
    assert done.returncode == exit_codes.TEARDOWN_CUT == 14, (done.returncode, done.stderr)
    assert "not cut" not in done.stdout
    assert took < 20, took                                  # cut after 0.5 + 2 s, not the 60 s sleep
    assert "Timeout (0:00:00.5" in done.stderr and 'File "<string>", line 5 in <module>' in done.stderr, done.stderr
    assert exit_codes.TEARDOWN_CUT in exit_codes.FINISHED_CODES and "cut" in exit_codes.describe(14)


TEARDOWN_BLOCKED_ON_A_LOCK = """
import threading
from soul_ao.nodes.exit_codes import arm_teardown_cut

held = threading.Lock()
taken = threading.Event()
def keep_the_lock():
    with held:
        taken.set()
        threading.Event().wait()
threading.Thread(target=keep_the_lock, name="keeper", daemon=True).start()
taken.wait()

def destroy_shared_handle():
    held.acquire()                    # never returns: the keeper never lets go
arm_teardown_cut(1.0, 8.0)
destroy_shared_handle()
print("not cut")
"""


def test_a_teardown_blocked_on_a_lock_leaves_both_stacks_naming_the_blocking_frame():
    """A real deadlock (the main thread waits for a lock another thread keeps): past the threshold
    the log names the blocked call in Python (faulthandler) and in native frames (py-spy, a dev
    requirement, or gdb), the lock's C wait below it, before the cut ends the process with 14."""
    assert native_stacks.dump_command(0) is not None, "neither py-spy (requirements-dev.txt) nor gdb is installed"
    done = subprocess.run([sys.executable, "-c", TEARDOWN_BLOCKED_ON_A_LOCK], capture_output=True, text=True,
                          timeout=60)
    log = done.stderr
    assert done.returncode == exit_codes.TEARDOWN_CUT, (done.returncode, log)
    assert "not cut" not in done.stdout
    # (faulthandler and the watcher both write at the threshold, in either order: each is found by its format)
    blocked, caller, keeper = (line_of(TEARDOWN_BLOCKED_ON_A_LOCK, text) for text in
                               ("held.acquire()", "destroy_shared_handle()\nprint", "threading.Event().wait()"))
    # faulthandler: the main thread stands in the blocking call, the keeper in its wait
    assert re.search(rf'File "<string>", line {blocked} in destroy_shared_handle\n\s+File "<string>", line {caller} in <module>',
                     log), log
    assert f'line {keeper} in keep_the_lock' in log, log
    header = re.search(rf"^.*{native_stacks.HEADER}.*$", log, re.M)
    assert header, log                                        # the watcher wrote its header, then the stacks
    if "py-spy" in header.group(0):
        # the C frames of the lock's wait, directly under the Python frame that asked for it
        assert re.search(r"PyThread_acquire_lock_timed.*\n.*lock_PyThread_acquire_lock.*\n\s+"
                         rf"destroy_shared_handle \(<string>:{blocked}\)", log), log
    else:
        assert re.search(r"in PyThread_acquire_lock_timed", log), log


A_START_CUT = """
import ctypes, sys
from soul_ao.nodes import exit_codes
exit_codes.arm_start_cut(1.0)
if sys.argv[1] == "stand-down":
    exit_codes.disarm_start_cut()
ctypes.PyDLL(None).sleep(int(sys.argv[2]))     # a C call that keeps the GIL: no Python code runs
"""


def test_a_start_cut_stood_down_lets_the_node_run_one_left_armed_ends_it_with_its_stacks_and_code_12():
    """The start cut of a node process (node_process.START_WATCH_S): once the executor turns it
    stands down, the process runs on and its log stays clean; a process still short of its first
    turn past the time, stuck in a C call that holds the GIL, gets its Python and native stacks
    written and ends with exit_codes.STUCK_AT_START, which its launcher starts once more."""
    runs = {}
    for how, sleep_s in (("stand-down", 3), ("armed", 60)):
        start = time.monotonic()
        done = subprocess.run([sys.executable, "-c", A_START_CUT, how, str(sleep_s)], capture_output=True, text=True,
                              timeout=90)
        runs[how] = (done.returncode, done.stderr, time.monotonic() - start)
    code, log, _ = runs["stand-down"]
    assert code == 0 and native_stacks.HEADER not in log and "Timeout" not in log, runs["stand-down"]
    code, log, took = runs["armed"]
    assert code == exit_codes.STUCK_AT_START == 12, runs["armed"]
    assert took < 45, took                                 # cut after 1 s and the dump, not the 60 s sleep
    assert "Timeout (0:00:01)" in log and "still short of its executor's first turn after 1 s" in log, log
    assert native_stacks.HEADER in log and "stuck at start" in exit_codes.describe(12), log


def line_of(source: str, text: str) -> int:
    """Line number (1-based, as tracebacks count in ``python -c``) where ``text`` starts in ``source``."""
    return source[: source.index(text)].count("\n") + 1


LEAVING_A_FINISHED_PROCESS = """
import atexit, ctypes, sys
from soul_ao.nodes.exit_codes import leave

class Finalized:
    def __del__(self):
        print("finalized", flush=True)
kept = Finalized()                                  # freed only by the interpreter's finalization
atexit.register(lambda: print("atexit ran"))
print("buffered line")                              # (stdout is a pipe: block-buffered, not yet written)
sys.stderr.write("stderr line")
ctypes.CDLL(None).printf(b"C line\\n")               # (C's stdout: its own buffer, as rcutils' log lines)
leave(3)
"""


def test_a_finished_process_leaves_with_its_code_its_output_flushed_and_no_finalization():
    buffered = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}     # (which unbuffers C's too)
    done = subprocess.run([sys.executable, "-c", LEAVING_A_FINISHED_PROCESS], capture_output=True, text=True,
                          timeout=60, env=buffered)
    assert done.returncode == 3, done
    assert sorted(done.stdout.splitlines()) == ["C line", "atexit ran", "buffered line"], done.stdout
    assert done.stderr == "stderr line", done.stderr
    # the control: the same process ending normally is finalized
    normal = subprocess.run([sys.executable, "-c", LEAVING_A_FINISHED_PROCESS.replace("leave(3)", "")],
                            capture_output=True, text=True, timeout=60, env=buffered)
    assert normal.returncode == 0 and "finalized" in normal.stdout.splitlines(), normal
