"""The paced lock-step and real-time scheduling with real node processes (small system, fast WFS).

- ``paced``: the frames are the in-process loop's, bit for bit, whatever the machine does; no frame
  is released before its wall-clock time; above the machine's capacity the loop slows down and the
  turbulence source counts the frames it released late (``behind``), with the same bits.
- No node busy-waits at real-time priority: an idle node at SCHED_FIFO takes almost no CPU.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from soul_ao.nodes import scheduling  # noqa: E402
from soul_ao.nodes.graph import SINGLE_THREAD_ENV, LoopGraph, LoopMonitor  # noqa: E402
from soul_ao.nodes.ros_env import ros_environment  # noqa: E402
from graph_support import (NAMESPACE, busy_processes, calibration_fixture, cpu_seconds, domain,  # noqa: E402
                           lockstep_reference)

SMALL = ("wfs.n_subapertures=20", "wfs.pupil_separation_subap=24", "wfs.detector_pixels=60",
         "modes.n_modes=150", "controller.n_controlled=120", "wfs.model=fast")
TOPICS = ("turbulence_modes", "slopes", "modal_command", "actuator_commands", "actuator_positions",
          "residual_modes", "strehl")
N_FRAMES = 150
REALTIME_PERMITTED = scheduling.realtime_refusal(20) is None

cache_env = calibration_fixture("paced-calibration", SMALL)


def reference(rate_hz: float) -> dict[str, np.ndarray]:
    """The in-process loop at ``rate_hz`` (the rate is physics: the wind moves the screens per frame)."""
    return lockstep_reference([*SMALL, f"loop.frame_rate_hz={rate_hz}"], N_FRAMES)


def run_paced(cache_env, rate_hz: float, **kw) -> dict:
    d = domain()
    with LoopMonitor(TOPICS, namespace=NAMESPACE, domain_id=d) as monitor:
        with LoopGraph(overrides=[*SMALL, f"loop.frame_rate_hz={rate_hz}"], pacing="paced", namespace=NAMESPACE,
                       domain_id=d, max_frames=N_FRAMES, env=cache_env, observers=1, **kw) as graph:
            finished = graph.wait(120)
            report = graph.report()
        assert finished and graph.finished_runs(), report
        for topic in TOPICS:
            frames = N_FRAMES + (2 if topic == "actuator_positions" else 0)   # (the ASM's 2 frames ahead)
            if not monitor.wait_for(topic, frames, 10):
                seen = monitor.publish_times(topic)
                missing = [k for k in range(frames) if k not in seen]
                pytest.fail(f"{topic}: the monitor lacks {len(missing)} frames, {missing[:5]} ... {missing[-5:]}"
                            f"\n{report}")
        out = {t: monitor.array(t, sorted(monitor.values[t])) for t in TOPICS}
        stamps = monitor.stamps["turbulence_modes"]
        out["publish_s"] = np.array([stamps[k][0] for k in range(N_FRAMES)], dtype=np.float64) * 1e-9
        out["diagnostics"] = {n: dict(v) for n, v in monitor.diagnostics.items()}
    return out


@pytest.mark.parametrize("rate_hz", [100.0, 20000.0], ids=["inside-capacity", "far-above-capacity"])
def test_paced_graph_is_bit_identical_and_never_early(cache_env, rate_hz):
    run = run_paced(cache_env, rate_hz)
    expected = reference(rate_hz)
    for topic in TOPICS:
        np.testing.assert_array_equal(run[topic], expected[topic], err_msg=topic)
    period = 1.0 / rate_hz
    since_first = run["publish_s"] - run["publish_s"][0]
    # Frame k goes no earlier than k periods after frame 0's scheduled tick, which is at most the
    # tick's latency before frame 0's publication: allow one period of that, never more.
    early = np.arange(N_FRAMES) * period - since_first
    assert early.max() < period + 1e-3, (early.max(), period)
    source = next(d for n, d in run["diagnostics"].items() if n.endswith("turbulence_source"))
    if rate_hz > 1000:          # far above what the graph can do: it ran slower than asked and said so
        assert source["behind"] > 0, source
        assert since_first[-1] > 2 * (N_FRAMES - 1) * period
    else:                       # and never faster than asked: the frames' intervals hold a period
        # (each interval is a period plus the difference of two frames' latencies: their median is a
        # period; the span is no measure, frame 0's latency shortens it)
        assert np.median(np.diff(since_first)) >= period - 1e-3, np.diff(since_first)


@pytest.mark.skipif(not REALTIME_PERMITTED, reason="SCHED_FIFO is not permitted to this user here")
def test_paced_graph_at_realtime_priority_holds_its_rate_beside_two_busy_processes(cache_env):
    rate_hz = 100.0
    expected = reference(rate_hz)
    with busy_processes(2):
        run = run_paced(cache_env, rate_hz, rt_priority=20)
    for topic in TOPICS:
        np.testing.assert_array_equal(run[topic], expected[topic], err_msg=topic)
    # the loop at its rate once started (the first frames pay the processes' first BLAS calls and page
    # faults): the last 100 frames within 10 % of 99 periods although two cores were busy
    span = run["publish_s"][-1] - run["publish_s"][-100]
    assert span < 1.10 * 99 / rate_hz, span
    source = next(d for n, d in run["diagnostics"].items() if n.endswith("turbulence_source"))
    assert source["scheduling"]["policy"] == "fifo" and source["scheduling"]["priority"] == 20, source


@pytest.mark.skipif(not REALTIME_PERMITTED, reason="SCHED_FIFO is not permitted to this user here")
@pytest.mark.parametrize("module,extra", [("soul_ao.nodes.wfs_camera", []),
                                          # (paced: its frame clock ticks at the loop rate, 250 Hz here)
                                          ("soul_ao.nodes.turbulence_source", ["-p", "pacing:=paced"]),
                                          ("soul_ao.nodes.recorder", [])],
                         ids=["wfs_camera", "paced_turbulence_source", "recorder"])
def test_an_idle_node_at_realtime_priority_sleeps(cache_env, tmp_path, module, extra):
    """A node with nothing to do (no inputs, no readers) at SCHED_FIFO leaves its core: a busy-wait
    would take a whole core at real-time priority."""
    env = {**os.environ, **ros_environment(domain()), **SINGLE_THREAD_ENV, **cache_env}
    overrides = "[" + ",".join(f"'{o}'" for o in (*SMALL, "loop.frame_rate_hz=250")) + "]"
    params = ["-p", f"overrides:={overrides}"] if "recorder" not in module else ["-p", f"output:={tmp_path / 'bag'}"]
    process = subprocess.Popen([sys.executable, "-m", module, "--ros-args", "-r", f"__ns:={NAMESPACE}idle",
                                "-p", "rt_priority:=20", *params, *extra], env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        lines = []
        while time.monotonic() < deadline:           # until it says it is scheduled (then it is set up)
            lines.append(process.stdout.readline())
            if "scheduling:" in lines[-1] or process.poll() is not None:
                break
        assert "SCHED_FIFO priority 20" in lines[-1], "".join(lines)
        time.sleep(2.0)                              # start-up work done (discovery, first timers)
        before, t0 = cpu_seconds(process.pid), time.monotonic()
        time.sleep(3.0)
        share = (cpu_seconds(process.pid) - before) / (time.monotonic() - t0)
        assert share < 0.25, f"{module} took {share:.0%} of a core while idle at real-time priority"
    finally:
        process.terminate()
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)


def test_realtime_source_stops_reading_positions_once_it_knows_where_the_loop_stands(cache_env):
    """In real time the turbulence source needs the ASM's positions only to know its first frame:
    after that it has no reader of them (a wake-up per frame saved); lock-step keeps its reader."""
    d = domain()
    readers = {}
    for pacing in ("realtime", "lockstep"):
        with LoopMonitor(["strehl"], namespace=NAMESPACE, domain_id=d) as monitor:
            with LoopGraph(overrides=[*SMALL, "loop.frame_rate_hz=100"], pacing=pacing, namespace=NAMESPACE,
                           domain_id=d, max_frames=100_000, env=cache_env) as graph:
                assert monitor.wait_for("strehl", 100, 60), graph.report()
                time.sleep(1.0)
                infos = monitor.node.get_subscriptions_info_by_topic(f"{NAMESPACE}/actuator_positions")
                readers[pacing] = sorted(i.node_name for i in infos)
    assert readers["realtime"] == ["wfs_camera"], readers
    assert readers["lockstep"] == ["turbulence_source", "wfs_camera"], readers
