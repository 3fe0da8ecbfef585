"""``soul-ao up`` and ``soul-ao param`` as a user runs them: real processes, own ROS_DOMAIN_ID."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("rclpy")

from soul_ao.config import load_config  # noqa: E402
from soul_ao.nodes.ros_env import ros_environment, unique_domain_id  # noqa: E402
from soul_ao.system import SoulSystem  # noqa: E402
from test_nodes_graph import SMALL  # noqa: E402  (the small system of the graph tests)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = tmp_path_factory.mktemp("up-calibration")
    old = os.environ.get("SOUL_AO_CACHE")
    os.environ["SOUL_AO_CACHE"] = str(cache)
    try:
        SoulSystem.build(load_config(None, SMALL))
    finally:
        if old is None:
            os.environ.pop("SOUL_AO_CACHE")
        else:
            os.environ["SOUL_AO_CACHE"] = old
    return {**ros_environment(unique_domain_id(500)), "SOUL_AO_CACHE": str(cache)}


def soul_ao(*args: str) -> list[str]:
    return [sys.executable, "-m", "soul_ao.cli", *args]


def overrides() -> list[str]:
    return [arg for o in SMALL for arg in ("--set", o)]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_up_runs_n_frames_and_leaves_nothing_running(env, tmp_path):
    done = subprocess.run(soul_ao("up", "--frames", "300", "--period", "0.5", *overrides()), env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "done: 300 frames" in done.stdout
    pids = [int(p) for p in re.findall(r"\(pid (\d+)\)", done.stderr)]
    assert len(pids) == 4 and not any(alive(p) for p in pids)


def test_param_set_is_refused_with_its_reason_then_applied_and_sigterm_stops_everything(env, tmp_path):
    up = subprocess.Popen(soul_ao("up", "--period", "0.5", *overrides()), env=env, cwd=tmp_path,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        line = ""
        while time.monotonic() < deadline and not line.startswith("frame"):
            line = up.stdout.readline()
        assert line.startswith("frame"), "soul-ao up showed no loop state"
        refused = subprocess.run(soul_ao("param", "set", "controller", "gain_scale", "-1.0"), env=env,
                                 capture_output=True, text=True, timeout=60)
        assert refused.returncode == 1 and "gain_scale" in refused.stdout + refused.stderr
        accepted = subprocess.run(soul_ao("param", "set", "controller", "gain_scale", "0.5"), env=env,
                                  capture_output=True, text=True, timeout=60)
        assert accepted.returncode == 0, accepted.stdout + accepted.stderr
        got = subprocess.run(soul_ao("param", "get", "controller", "gain_scale"), env=env,
                             capture_output=True, text=True, timeout=60)
        assert got.returncode == 0 and "0.5" in got.stdout, got.stdout + got.stderr
    finally:
        up.send_signal(signal.SIGTERM)
        out, err = up.communicate(timeout=60)
    assert up.returncode == 0, err
    pids = [int(p) for p in re.findall(r"\(pid (\d+)\)", err)]
    assert len(pids) == 4 and not any(alive(p) for p in pids)
