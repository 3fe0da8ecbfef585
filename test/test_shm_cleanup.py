"""The tests remove the Fast DDS /dev/shm files that node processes they SIGKILL leave (issue 8, item 18)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from shm_cleanup import SHM_DIR, ShmTracker, files_of, held_segments

pytest.importorskip("rclpy", reason="ROS wheels not installed")

NODE = textwrap.dedent(
    """
    import time, rclpy
    from std_msgs.msg import String
    rclpy.init()
    node = rclpy.create_node(f"shm_probe_{__import__('os').getpid()}")
    pub = node.create_publisher(String, "/shm_probe", 10)
    print("ready", flush=True)
    while True:
        pub.publish(String(data="x"))
        time.sleep(0.05)
    """
)


def _start(env: dict[str, str]) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", NODE], env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True, start_new_session=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


def _wait_held(pid: int, timeout_s: float = 60.0) -> set[str]:
    """The segments ``pid`` holds once it holds its own (not only the port segments): Fast DDS's
    default transports include shared memory on one host, so a node that opens none is a failure."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        names, _ = held_segments(pid)
        if any(not n.startswith("fastdds_port") for n in names):
            return names
        time.sleep(0.1)
    raise AssertionError(f"node {pid} opened no Fast DDS shared-memory segment within {timeout_s} s")


def _shm_transport() -> bool:
    """Whether this environment leaves Fast DDS its shared-memory transport (the default)."""
    chosen = os.environ.get("FASTDDS_BUILTIN_TRANSPORTS", "DEFAULT").upper()
    return "SHM" in chosen or chosen.startswith("DEFAULT") or chosen.startswith("LARGE_DATA")


@pytest.mark.skipif(not SHM_DIR.is_dir(), reason="no /dev/shm")
@pytest.mark.skipif(not _shm_transport(), reason="FASTDDS_BUILTIN_TRANSPORTS leaves out shared memory")
def test_files_of_a_killed_node_are_removed_and_a_live_nodes_kept() -> None:
    from graph_support import domain
    from soul_ao.nodes.ros_env import ros_environment

    env = ros_environment(domain())
    tracker = ShmTracker(period_s=0.1).start()
    killed = _start(env)
    live = _start(env)
    try:
        killed_names = _wait_held(killed.pid)
        live_names = _wait_held(live.pid)
        tracker.sample()  # (the background thread samples too; this makes sure it saw both now)
        os.killpg(killed.pid, signal.SIGKILL)
        killed.wait(timeout=10)
        assert all((SHM_DIR / n).exists() for n in killed_names)  # SIGKILL left them behind
        removed = tracker.clean()
        gone = killed_names - live_names
        assert gone, (killed_names, live_names)
        for name in gone:
            for path in files_of(name):
                assert not path.exists(), f"{path} of the killed node still there"
        assert {p.name for p in removed} >= gone
        for name in live_names:  # the live node's files are untouched
            assert (SHM_DIR / name).exists(), name
    finally:
        tracker.stop()
        os.killpg(live.pid, signal.SIGINT)
        try:
            live.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(live.pid, signal.SIGKILL)
            live.wait(timeout=10)
        tracker.clean()
