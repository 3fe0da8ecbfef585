"""The player with real processes: identical bytes at a subscriber, recorded timing, rate factor."""

from __future__ import annotations

import pickle
import re
import signal
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from soul_ao.bag.cdr import encode_frame
from soul_ao.bag.writer import BagWriter
from graph_support import domain
from test_recorder_support import processes, ros_env, start, wait_line

N_MSG = 100
STEP_NS = 10_000_000  # recorded at 100 Hz: 99 intervals = 0.99 s
TOPIC = "/soul/modal_measurement"

SUBSCRIBER = textwrap.dedent(
    """
    import pickle, sys, time, rclpy
    from rclpy.node import Node
    from rclpy.task import Future
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float32MultiArray
    out, n, topic = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    rclpy.init()
    node = Node('probe_subscriber')
    got, done = [], Future()
    def cb(data, info):     # (the single-threaded executor hands over the message info)
        got.append((int(info["source_timestamp"]), bytes(data)))     # the player's publish time
        if len(got) >= n and not done.done():
            done.set_result(True)
    node.create_subscription(Float32MultiArray, topic, cb, 1000, raw=True)
    ex = SingleThreadedExecutor(); ex.add_node(node)
    print('ready', flush=True)
    ex.spin_until_future_complete(done, timeout_sec=90.0)
    with open(out, 'wb') as f:
        pickle.dump(got, f)
    print('received', len(got), flush=True)
    ex.shutdown(); node.destroy_node(); rclpy.try_shutdown()
    """
)


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> tuple[Path, list[bytes]]:
    path = tmp_path_factory.mktemp("play") / "recorded"
    rng = np.random.default_rng(3)
    payloads = [encode_frame(k, rng.normal(0, 10, 500), ["modes"]) for k in range(N_MSG)]
    with BagWriter(path) as w:
        w.add_topic(TOPIC)
        w.add_topic("/soul/other")
        for k, data in enumerate(payloads):
            w.write(TOPIC, data, 1_700_000_000_000_000_000 + k * STEP_NS)
            w.write("/soul/other", data, 1_700_000_000_000_000_000 + k * STEP_NS)
    return path, payloads


def test_player_republishes_identical_bytes_with_timing_and_rate(bag, tmp_path: Path) -> None:
    path, payloads = bag
    env = ros_env(domain())
    out = tmp_path / "received.pkl"
    with processes() as procs:
        sub = start([sys.executable, "-c", SUBSCRIBER, str(out), str(2 * N_MSG), TOPIC], env)
        procs.append(sub)
        wait_line(sub, "ready", 30)
        # rate 1 through `ros2 run soul_ao player` (the node's main), rate 2 through `soul-ao play`
        lateness = []
        for cmd in ([sys.executable, "-m", "soul_ao.nodes.player", str(path), "--include", "modal_measurement",
                     "--wait-subscribers", "20"],
                    [sys.executable, "-m", "soul_ao.cli", "play", str(path), "--rate", "2", "--exclude", "other",
                     "--wait-subscribers", "20"]):
            player = start(cmd, env)
            procs.append(player)
            p_out, p_err = player.communicate(timeout=60)
            assert player.returncode == 0, p_err
            assert f"{TOPIC}: {N_MSG}" in p_out and "/soul/other" not in p_out
            lateness.append(float(re.search(r"max lateness ([0-9.]+) ms", p_out).group(1)) * 1e6)
        s_out, s_err = sub.communicate(timeout=30)
        assert f"received {2 * N_MSG}" in s_out, s_err
    got = pickle.loads(out.read_bytes())
    first, second = got[:N_MSG], got[N_MSG:]
    assert [b for _, b in first] == payloads and [b for _, b in second] == payloads  # identical bytes, in order
    # recorded timing, scaled by 1 / rate: the player publishes message k at its start + k STEP_NS / rate
    # plus its own lateness (>= 0, at most the max lateness it reports), so, whatever the machine's
    # load, each message's publish time (its DDS source timestamp) after the first one's is within
    # that lateness of k STEP_NS / rate, + 5 ms: what the player cannot see, the time between its
    # lateness reading and DDS's stamp inside publish() (the call, a preemption on a loaded machine)
    for received, rate, late_ns in ((first, 1.0, lateness[0]), (second, 2.0, lateness[1])):
        published = np.array([t for t, _ in received], dtype=np.int64)
        due = np.arange(N_MSG) * STEP_NS / rate
        error = (published - published[0]) - due
        assert np.abs(error).max() <= late_ns + 5e6, (rate, late_ns, error)


def test_player_loop_replays_the_bag_again_and_again_until_stopped(bag, tmp_path: Path) -> None:
    """``--loop``: pass after pass, the same bytes in the same order (2.5 passes seen by a subscriber),
    until SIGINT; the report counts the passes and every message published."""
    path, payloads = bag
    env = ros_env(domain())
    out = tmp_path / "received.pkl"
    n = 5 * N_MSG // 2
    with processes() as procs:
        sub = start([sys.executable, "-c", SUBSCRIBER, str(out), str(n), TOPIC], env)
        procs.append(sub)
        wait_line(sub, "ready", 30)
        player = start([sys.executable, "-m", "soul_ao.cli", "play", str(path), "--loop", "--rate", "4",
                        "--include", "modal_measurement", "--wait-subscribers", "20"], env)
        procs.append(player)
        s_out, s_err = sub.communicate(timeout=90)
        assert f"received {n}" in s_out, s_err
        assert player.poll() is None, player.communicate()          # still replaying: it loops until stopped
        player.send_signal(signal.SIGINT)
        p_out, p_err = player.communicate(timeout=30)
    assert player.returncode == 0, p_err
    got = pickle.loads(out.read_bytes())
    assert [b for _, b in got] == (payloads * 3)[:n]                  # pass after pass, identical, in order
    said = re.search(r"published (\d+) messages in [0-9.]+ s \((\d+) pass\(es\)\)", p_out)
    assert said, p_out
    published, passes = int(said.group(1)), int(said.group(2))
    assert passes >= 3 and n <= published <= passes * N_MSG, p_out
    assert f"{TOPIC}: {published}" in p_out


def test_player_bad_bag_exit_2(tmp_path: Path) -> None:
    env = ros_env(domain())
    with processes() as procs:
        p = start([sys.executable, "-m", "soul_ao.nodes.player", str(tmp_path / "missing")], env)
        procs.append(p)
        _, err = p.communicate(timeout=30)
    assert p.returncode == 2
    assert f"bag {tmp_path / 'missing'} does not exist" in err
