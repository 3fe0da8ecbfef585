"""parent_watch without ROS: a process ends with its parent process, not with the thread that started it.

Each case runs a small "launcher" process that starts a "node" (a Python process that arms
:func:`soul_ao.nodes.parent_watch.end_with_parent` and prints ``parent gone`` when it fires), then
the launcher is SIGKILLed or its thread ends; every process is bounded in time and killed at the end.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

NODE = textwrap.dedent("""
    import sys, time
    from soul_ao.nodes.parent_watch import end_with_parent
    gone = []
    armed = end_with_parent(lambda: gone.append(1))
    print("armed" if armed else "not armed", flush=True)
    deadline = time.monotonic() + float(sys.argv[1])
    while not gone and time.monotonic() < deadline:
        time.sleep(0.02)
    print("parent gone" if gone else "timed out", flush=True)
""")

#: The launcher: starts the node (stdout to a file), prints its pid, then waits to be killed. With
#: ``thread``, it starts the node from a worker thread that ends at once (the kernel's parent-death
#: signal fires when that thread ends; the node must not stop).
LAUNCHER = textwrap.dedent("""
    import os, subprocess, sys, threading, time
    node_code, out_path, mode = sys.argv[1], sys.argv[2], sys.argv[3]
    env = {**os.environ, "SOUL_AO_LAUNCHER_PID": str(os.getpid())}
    started = []
    def start():
        with open(out_path, "w") as out:
            started.append(subprocess.Popen([sys.executable, "-c", node_code, sys.argv[4]], stdout=out, env=env))
    if mode == "thread":
        t = threading.Thread(target=start)
        t.start()
        t.join()
    else:
        start()
    print(started[0].pid, flush=True)
    time.sleep(60)
""")


def wait_output(path, text: str, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = path.read_text() if path.exists() else ""
        if text in got:
            return got
        time.sleep(0.02)
    return path.read_text() if path.exists() else ""


def launch(tmp_path, mode: str, node_timeout_s: float) -> tuple[subprocess.Popen, int]:
    out = tmp_path / "node.out"
    launcher = subprocess.Popen([sys.executable, "-c", LAUNCHER, NODE, str(out), mode, str(node_timeout_s)],
                                stdout=subprocess.PIPE, text=True, start_new_session=True)
    pid = int(launcher.stdout.readline())
    assert "armed" in wait_output(out, "armed", 30)
    return launcher, pid


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_node_stops_within_a_second_of_its_launcher_killed(tmp_path):
    launcher, node = launch(tmp_path, "plain", 30)
    try:
        assert wait_output(tmp_path / "node.out", "armed\n", 5) == "armed\n"
        os.kill(launcher.pid, signal.SIGKILL)
        launcher.wait(timeout=10)
        out = wait_output(tmp_path / "node.out", "parent gone", 5)       # (the node waits up to 30 s)
        assert out == "armed\nparent gone\n", out
    finally:
        with_kill(launcher, node)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_node_started_from_a_thread_that_ends_keeps_running(tmp_path):
    """The kernel signals the node when the launcher's thread ends; the node sees its parent process
    alive and runs on (until its own 3 s are up); it still stops when the launcher then dies."""
    launcher, node = launch(tmp_path, "thread", 3)
    try:
        assert wait_output(tmp_path / "node.out", "timed out", 10) == "armed\ntimed out\n"
    finally:
        with_kill(launcher, node)
    launcher, node = launch(tmp_path, "thread", 30)
    try:
        os.kill(launcher.pid, signal.SIGKILL)
        assert wait_output(tmp_path / "node.out", "parent gone", 5) == "armed\nparent gone\n"
    finally:
        with_kill(launcher, node)


def test_a_launcher_gone_before_the_node_armed_the_watch_stops_it_at_once(tmp_path):
    """The race: the launcher named in the environment is dead when the node starts."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait(timeout=30)
    env = {**os.environ, "SOUL_AO_LAUNCHER_PID": str(dead.pid)}
    done = subprocess.run([sys.executable, "-c", NODE, "30"], env=env, capture_output=True, text=True, timeout=60)
    assert done.stdout == "armed\nparent gone\n", done.stdout + done.stderr


def test_under_nohup_the_node_outlives_its_launcher(tmp_path):
    """SIGHUP ignored (``nohup``): the user asked for a process that outlives its shell."""
    code = "import signal; signal.signal(signal.SIGHUP, signal.SIG_IGN)\n" + NODE
    done = subprocess.run([sys.executable, "-c", code, "0.1"], capture_output=True, text=True, timeout=60)
    assert done.stdout == "not armed\ntimed out\n", done.stdout + done.stderr


def with_kill(launcher: subprocess.Popen, node: int) -> None:
    for pid in (launcher.pid, node):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    launcher.wait(timeout=10)
    launcher.stdout.close()
