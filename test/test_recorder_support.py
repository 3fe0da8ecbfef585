"""Helpers of the recorder/player tests: bounded ROS processes killed by process group, a test publisher.

Holds no test: imported by test_recorder.py and test_player.py.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

REPO = Path(__file__).resolve().parents[1]

#: Topics the fake loop publishes: name -> (shape, labels), sizes as the graph's.
FAKE_TOPICS = {
    "actuator_forces": ((672,), ("actuators",)),
    "mirror_opd": ((80, 80), ("rows", "columns")),
    "modal_measurement": ((500,), ("modes",)),
}

#: A publisher of the frame convention: argv n_frames rate_hz; values = arange + frame (exactly known).
FAKE_LOOP = textwrap.dedent(
    """
    import sys, time, numpy as np, rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, DurabilityPolicy
    from rclpy.task import Future
    from rclpy.experimental import EventsExecutor
    from std_msgs.msg import Float32MultiArray
    from soul_ao.frame_messages import make_array_message
    n_frames, rate = int(sys.argv[1]), float(sys.argv[2])
    specs = {specs!r}
    rclpy.init()
    node = Node('fake_loop', namespace='/soul')
    # 1 s of history (1000 frames at 1 kHz): a reliable reader that falls behind by less loses
    # nothing, so "recorded = published" tests the recorder, not the machine's load (16 frames did)
    qos = QoSProfile(depth=1000, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pubs = {{name: node.create_publisher(Float32MultiArray, name, qos) for name in specs}}
    deadline = time.monotonic() + 30
    while any(p.get_subscription_count() < 1 for p in pubs.values()):
        if time.monotonic() > deadline:
            sys.exit('fake_loop: no subscriber in 30 s')
        time.sleep(0.02)
    print('matched', flush=True)
    base = {{name: np.arange(int(np.prod(shape)), dtype=np.float32).reshape(shape) for name, (shape, _) in specs.items()}}
    done = Future()
    state = [0]
    def tick():
        k = state[0]
        if k >= n_frames:
            if not done.done():
                done.set_result(True)
            return
        for name, (shape, labels) in specs.items():
            pubs[name].publish(make_array_message(k, base[name] + k, labels))
        state[0] = k + 1
        if (k + 1) % 100 == 0:
            print('frame', k + 1, flush=True)
    ex = EventsExecutor()
    ex.add_node(node)
    timer = node.create_timer(1.0 / rate, tick)
    ex.spin_until_future_complete(done, timeout_sec=3600.0)
    print('published', state[0], flush=True)
    t = time.monotonic() + 1.0
    while time.monotonic() < t:  # let reliable QoS deliver the tail
        ex.spin_until_future_complete(Future(), timeout_sec=0.1)
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    """
).format(specs=FAKE_TOPICS)


def expected_array(topic: str, frame: int):
    """The array FAKE_LOOP publishes on ``topic`` (short name) at ``frame``."""
    import numpy as np

    shape, _ = FAKE_TOPICS[topic]
    return np.arange(int(np.prod(shape)), dtype=np.float32).reshape(shape) + frame


def ros_env(domain_id: int) -> dict[str, str]:
    from soul_ao.nodes.ros_env import ros_environment

    env = ros_environment(domain_id)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["OPENBLAS_NUM_THREADS"] = "1"
    return env


def start(cmd: Sequence[str], env: dict[str, str], **kw) -> subprocess.Popen:
    """Start ``cmd`` in its own process group, stdout/stderr captured as text."""
    return subprocess.Popen(list(cmd), env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, **kw)


def kill_group(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass


@contextmanager
def processes() -> Iterator[list[subprocess.Popen]]:
    """Collect started processes; every one still running is SIGKILLed by group on exit."""
    procs: list[subprocess.Popen] = []
    try:
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                kill_group(p)
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    pass


def wait_line(proc: subprocess.Popen, needle: str, timeout_s: float) -> str:
    """Read ``proc``'s stdout (raw fd, unbuffered) until a line contains ``needle``; return that line.

    Raises AssertionError on timeout or end of output. Lines read after the match are kept for the
    next call (on ``proc._pending``).
    """
    import select

    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    pending: list[str] = getattr(proc, "_pending", [])
    partial: str = getattr(proc, "_partial", "")
    deadline = time.monotonic() + timeout_s
    seen: list[str] = []
    try:
        while True:
            while pending:
                line = pending.pop(0)
                seen.append(line)
                if needle in line:
                    return line
            left = deadline - time.monotonic()
            if left <= 0:
                break
            ready, _, _ = select.select([fd], [], [], min(left, 0.2))
            if not ready:
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            lines = (partial + chunk.decode(errors="replace")).split("\n")
            partial = lines.pop()
            pending.extend(lines)
    finally:
        proc._pending = pending  # type: ignore[attr-defined]
        proc._partial = partial  # type: ignore[attr-defined]
    raise AssertionError(f"no line with {needle!r} in {timeout_s} s; last lines {seen[-5:]}")


def recorder_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "soul_ao.nodes.recorder", *args]


def start_recorder(procs: list[subprocess.Popen], env: dict[str, str], *args: str, **kw) -> subprocess.Popen:
    """The recorder (``recorder_cmd(*args)``) started among ``procs``, returned once it records."""
    rec = start(recorder_cmd(*args), env, **kw)
    procs.append(rec)
    wait_line(rec, "recording to", 30)
    return rec


def stop_recorder(rec: subprocess.Popen, timeout_s: float) -> str:
    """Ctrl-C: SIGINT ``rec``; its stdout (the report) once it has finished the bag and exited as
    finished (0, or 14 after a hung ROS teardown was cut: the bag was whole before it)."""
    from soul_ao.nodes import exit_codes

    rec.send_signal(signal.SIGINT)
    out, err = rec.communicate(timeout=timeout_s)
    assert rec.returncode in exit_codes.FINISHED_CODES, err
    return out


def fake_loop_cmd(n_frames: int, rate_hz: float) -> list[str]:
    return [sys.executable, "-c", FAKE_LOOP, str(n_frames), str(rate_hz)]
