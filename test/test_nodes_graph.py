"""The ROS 2 node graph with real processes: it closes the loop, reproduces the in-process loop bit
for bit in lock-step, takes live parameter changes at a logged frame, refuses bad ones, rejoins after
a node restart, starts a node stuck at start once more, and its executables start the way ``ros2 run``
finds them.

A small configuration (20x20 sub-apertures, 150 KL modes, 120 controlled, 672 actuators, fast WFS
model) keeps the processes quick; every process gets OPENBLAS_NUM_THREADS=1 (as the reference does)
and this run's own ROS_DOMAIN_ID, and is killed by process group at the end.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from soul_ao.nodes import native_stacks  # noqa: E402
from soul_ao.nodes.graph import LoopGraph, LoopMonitor  # noqa: E402
from soul_ao.nodes.param_client import ParamClient  # noqa: E402
from soul_ao.nodes.ros_env import find_executable, ros_environment  # noqa: E402
from bag_validate import assert_doctor_clean  # noqa: E402
from graph_support import NAMESPACE, calibration_cache, domain, lockstep_reference  # noqa: E402

SMALL = ("wfs.n_subapertures=20", "wfs.pupil_separation_subap=24", "wfs.detector_pixels=60",
         "modes.n_modes=150", "controller.n_controlled=120")
N_FRAMES = 80
TOPICS = ("turbulence_modes", "slopes", "modal_command", "actuator_commands", "actuator_positions",
          "residual_modes", "strehl")


@pytest.fixture(scope="module")
def cache_env(tmp_path_factory):
    """A calibration cache for this module, built once here so that the nodes start fast."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"     # numpy was imported already: affects children only
    with calibration_cache(tmp_path_factory.mktemp("node-calibration"), SMALL) as env:
        yield env


def run_graph(cache_env, n_frames: int = N_FRAMES, **kw):
    """Run a lock-step graph for ``n_frames`` frames; return the monitor's arrays per topic."""
    d = domain()
    with LoopMonitor(TOPICS, namespace=NAMESPACE, domain_id=d) as monitor:
        with LoopGraph(overrides=SMALL, namespace=NAMESPACE, domain_id=d, max_frames=n_frames, env=cache_env,
                       observers=1, **kw) as graph:
            finished = graph.wait(90)
            finished_runs = graph.finished_runs()      # (a cut teardown: see exit_codes.TEARDOWN_CUT)
            report = graph.report()
        assert finished and finished_runs, report
        for topic in TOPICS:        # each topic is taken on its own: wait for every one
            assert monitor.wait_for(topic, n_frames + (2 if topic == "actuator_positions" else 0), 10), topic
        out = {t: monitor.array(t, sorted(monitor.values[t])) for t in TOPICS}
        out["_frames"] = {t: sorted(monitor.values[t]) for t in TOPICS}
        out["_events"] = list(monitor.events)
    return out


@pytest.fixture(scope="module")
def reference(cache_env):
    return lockstep_reference(SMALL, N_FRAMES)


@pytest.fixture(scope="module")
def graph_run(cache_env):
    return run_graph(cache_env)


def test_lockstep_graph_is_bit_identical_to_the_in_process_loop(graph_run, reference):
    for topic in TOPICS:
        frames = graph_run["_frames"][topic]
        expected = N_FRAMES + (2 if topic == "actuator_positions" else 0)
        assert frames == list(range(expected)), f"{topic}: frames {frames[:5]}..{frames[-3:]}"
        np.testing.assert_array_equal(graph_run[topic], reference[topic], err_msg=topic)
    # The loop closes: the residual falls well below the turbulence (open loop) after the transient.
    turbulence = np.sqrt((graph_run["turbulence_modes"][40:].astype(float) ** 2).sum(axis=1).mean())
    residual = np.sqrt((graph_run["residual_modes"][40:].astype(float) ** 2).sum(axis=1).mean())
    assert residual < 0.3 * turbulence, (residual, turbulence)
    # Loop delay of exactly d = 2 frames: positions of frame k+2 are the (limited) command of frame k.
    assert graph_run["strehl"][40:, 0].mean() > 0.5


@pytest.mark.parametrize("composed", [True, [("turbulence_source", "wfs_camera"), ("controller", "asm")]],
                         ids=["one-process", "two-processes"])
def test_composed_loop_nodes_are_bit_identical_to_the_in_process_loop(cache_env, reference, composed):
    """ROS 2 composition (loop nodes sharing a process and an executor) changes nothing in the numbers."""
    run = run_graph(cache_env, composed=composed)
    for topic in TOPICS:
        np.testing.assert_array_equal(run[topic], reference[topic], err_msg=topic)


#: A launch prefix that makes the node's first start stick, as seen on a loaded machine (a C call
#: that keeps the GIL and never returns), under the node's own start cut; its second start is the node.
STUCK_ONCE = """
import ctypes, os, sys
marker = sys.argv[1]
if not os.path.exists(marker):
    open(marker, "w").close()
    from soul_ao.nodes import exit_codes
    exit_codes.arm_start_cut(1.0)
    ctypes.PyDLL(None).sleep(120)
os.execv(sys.argv[2], sys.argv[2:])
"""


def test_a_node_stuck_at_start_is_started_once_more_and_the_loop_is_bit_identical(cache_env, reference, tmp_path,
                                                                                   capfd):
    """A node that ends stuck at start (exit 12, its stacks in its log) had done no frame: the graph
    starts it again, says so, and the lock-step loop gives the same bits as without the fault."""
    marker, logs = tmp_path / "stuck_once", tmp_path / "logs"
    run = run_graph(cache_env, log_dir=logs,
                    launch_prefix={"controller": [sys.executable, "-c", STUCK_ONCE, str(marker)]})
    assert marker.exists()
    said = re.search(r"^soul_ao: node controller \(pid \d+\) was stuck at start.*: started again \(pid \d+; ",
                     capfd.readouterr().err, re.M)
    assert said, "the graph did not say it started the stuck node again"
    log = (logs / "controller.log").read_text()
    assert native_stacks.HEADER in log and "Timeout (0:00:01)" in log, log
    for topic in TOPICS:
        np.testing.assert_array_equal(run[topic], reference[topic], err_msg=topic)


def test_waiting_for_the_loop_nodes_waits_for_the_processes_that_host_them():
    """``wait(t, LOOP_NODES)`` of a composed graph waits for its processes (named ``a+b``), not for
    processes named as the loop nodes, which it has none of (it used to return at once)."""
    from soul_ao.nodes.graph import LOOP_NODES

    graph = LoopGraph(overrides=SMALL, composed=[("turbulence_source", "wfs_camera"), ("controller", "asm")],
                      with_recorder=True, recorder_composed=True)
    assert [n.hosted for n in graph.nodes] == [("turbulence_source", "wfs_camera", "recorder"), ("controller", "asm")]
    sleepers = []
    try:
        for node in graph.nodes:                  # stand-ins for the node processes: real processes
            node.process = subprocess.Popen(["sleep", "30"])
            sleepers.append(node.process)
        assert not graph.wait(0.3, LOOP_NODES)
        assert graph._running(["asm"]) == ["controller+asm"]
        sleepers[0].kill()
        sleepers[0].wait(5)
        assert graph._running(LOOP_NODES) == ["controller+asm"]
        sleepers[1].kill()
        assert graph.wait(5, LOOP_NODES)
    finally:
        for p in sleepers:
            p.kill()
            p.wait(5)


@pytest.mark.parametrize("composed,recorder_composed", [
    ([("turbulence_source", "wfs_camera"), ("controller", "asm")], False),
    ([("turbulence_source", "wfs_camera"), ("controller", "asm")], True),
    (True, True)], ids=["recorder-apart", "recorder-with-turbulence-and-wfs", "recorder-in-the-one-process"])
def test_a_composed_graph_records_every_frame_as_the_in_process_loop_computes_it(cache_env, reference, tmp_path,
                                                                                 composed, recorder_composed):
    """Composed, the nodes hand frames over in process: the recorder, in a process of its own, still
    gets every frame of every topic through DDS, in order, with the same bits; composed with loop
    nodes, it gets theirs from the intra-process bus, the same bytes, and the bag is as valid."""
    from soul_ao.bag.reader import read_arrays

    bag = tmp_path / "composed"
    d = domain()
    with LoopGraph(overrides=SMALL, domain_id=d, max_frames=N_FRAMES, env=cache_env, with_recorder=True,
                   composed=composed, recorder_composed=recorder_composed,
                   node_parameters={"recorder": {"output": str(bag)}}) as graph:
        finished = graph.wait(90, [n.name for n in graph.nodes if n.name != "recorder"])
        if recorder_composed:                      # the recorder ends with its process: bag closed, report said
            assert graph.finished_runs(), graph.report()
            assert "recorder: bag" in graph.log("recorder") and "closed" in graph.log("recorder")
        report = graph.report()
    assert finished, report
    assert_doctor_clean(bag)
    for topic in TOPICS:
        series = read_arrays(bag, f"/soul/{topic}")
        expected = reference[topic]
        assert series.frames.tolist() == list(range(len(expected))), topic   # every frame, in order
        np.testing.assert_array_equal(series.data, expected, err_msg=topic)


def test_two_lockstep_runs_with_one_seed_are_identical(graph_run, cache_env):
    again = run_graph(cache_env, n_frames=40)
    for topic in TOPICS:
        n = len(again[topic])
        np.testing.assert_array_equal(again[topic], graph_run[topic][:n], err_msg=topic)


def test_live_parameters_take_effect_at_a_logged_frame_and_bad_ones_are_refused(cache_env):
    d = domain()
    with LoopMonitor(("residual_modes", "turbulence_modes", "actuator_positions"), namespace=NAMESPACE,
                     domain_id=d) as monitor, \
            LoopGraph(overrides=SMALL, namespace=NAMESPACE, domain_id=d, env=cache_env, observers=1) as graph:
        assert monitor.wait_for("residual_modes", 60, 60), graph.log("wfs_camera")
        with ParamClient("controller", namespace=NAMESPACE, domain_id=d) as client:
            before = client.get(["gain", "gain_scale", "forgetting_factor"])
            n = len(before["gain"])
            refused = {
                "gain": [0.4] * (n - 1),                                   # wrong length
                "forgetting_factor": [1.5] * n,                             # f outside (0, 1]
                "gain_scale": float("nan"),
            }
            for name, value in refused.items():
                [(_, ok, reason)] = client.set({name: value})
                assert not ok and reason, (name, reason)
            [(_, ok, reason)] = client.set({"gain": [1.2] * n})           # beyond the 2-frame limit (1.0)
            assert not ok and "stability limit" in reason, reason
            # As a whole: a valid gain_scale with an unstable gain is refused together, nothing applied.
            results = client.set({"gain_scale": 0.9, "gain": [1.2] * n})   # 1.08 > 1
            assert [ok for _, ok, _ in results] == [False, False], results
            assert client.get(["gain", "gain_scale", "forgetting_factor"]) == before     # nothing changed
            assert not [e for e in monitor.events if e["event"] == "parameters"]
            # Open the loop live: from the frame it takes effect m = 0, so from d frames later the
            # mirror is flat and the residual equals the turbulence exactly.
            [(_, ok, reason)] = client.set({"loop_closed": False})
            assert ok, reason
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not [e for e in monitor.events if e["event"] == "parameters"]:
            time.sleep(0.05)
        [event] = [e for e in monitor.events if e["event"] == "parameters"]
        assert event["changes"] == {"loop_closed": False} and event["node"] == f"{NAMESPACE}/controller"
        k = event["frame"]
        # (the monitor takes each topic on its own: telemetry batches can overtake the per-frame topics)
        for topic in ("residual_modes", "turbulence_modes", "actuator_positions"):
            assert monitor.wait_for(topic, k + 32, 30), topic
        frames_after = list(range(k + 2, k + 30))
        np.testing.assert_array_equal(monitor.array("residual_modes", frames_after),
                                      monitor.array("turbulence_modes", frames_after))
        assert not np.any(monitor.array("actuator_positions", frames_after))
        closed = list(range(max(k - 20, 40), k))
        res = np.sqrt((monitor.array("residual_modes", closed).astype(float) ** 2).sum(axis=1).mean())
        turb = np.sqrt((monitor.array("turbulence_modes", closed).astype(float) ** 2).sum(axis=1).mean())
        assert res < 0.3 * turb                           # closed before the change
        check_live_parameters_of_the_other_loop_nodes(monitor, d)


#: Per node: changes it must refuse (with words of its reason), and one it takes.
OTHER_NODES_PARAMETERS = {
    "turbulence_source": ({"seeing_arcsec": (0.0, "seeing_arcsec must be finite and > 0"),
                           "wind_speed_m_s": ([5.0, 5.0, 5.0], "expected 4 values (one per layer)"),
                           "wind_direction_deg": ([0.0, float("inf"), 0.0, 0.0], "NaN or infinity")},
                          {"seeing_arcsec": 1.0}),
    "wfs_camera": ({"magnitude_r": (30.0, "magnitude_r must be in [-5, 25] mag"),
                    "read_noise_e": (-1.0, "read_noise_e must be finite and >= 0")},
                   {"magnitude_r": 12.0}),
    "asm": ({"stroke_limit_nm": (0.0, "stroke_limit_nm must be finite and > 0 nm"),
             "force_limit_n": (float("nan"), "force_limit_n must be finite and > 0 N"),
             "limit_action": ("explode", "limit_action must be one of")},
            {"force_limit_n": 2.0}),
}


def check_live_parameters_of_the_other_loop_nodes(monitor: LoopMonitor, domain_id: int) -> None:
    """In the running graph the turbulence source, the camera and the ASM refuse bad values with
    their reason, changing nothing, and take a good one at a frame their parameters event names."""
    for node, (refused, accepted) in OTHER_NODES_PARAMETERS.items():
        with ParamClient(node, namespace=NAMESPACE, domain_id=domain_id) as client:
            before = client.get(list({**refused, **accepted}))
            for name, (value, words) in refused.items():
                [(_, ok, reason)] = client.set({name: value})
                assert not ok and words in reason, (node, name, reason)
            assert client.get(list(before)) == before, node
            assert [(name, ok) for name, ok, _ in client.set(accepted)] == [(name, True) for name in accepted]
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not _parameter_events(monitor, node):
            time.sleep(0.05)
        [event] = _parameter_events(monitor, node)
        assert event["changes"] == accepted and event["frame"] > 0, event


def _parameter_events(monitor: LoopMonitor, node: str) -> list[dict]:
    return [e for e in list(monitor.events) if e["event"] == "parameters" and e["node"] == f"{NAMESPACE}/{node}"]


def test_killed_node_restarts_and_rejoins_bad_messages_are_refused_and_sigusr1_shows_where_a_node_is(cache_env):
    import rclpy
    from std_msgs.msg import Float32MultiArray

    from soul_ao.nodes.base import LOOP_QOS
    from soul_ao.frame_messages import make_array_message

    d = domain()
    with LoopMonitor(("slopes", "strehl"), namespace=NAMESPACE, domain_id=d) as monitor, \
            LoopGraph(overrides=SMALL, namespace=NAMESPACE, domain_id=d, env=cache_env) as graph:
        assert monitor.wait_for("slopes", 40, 60), graph.log("wfs_camera")
        graph.kill("controller")                          # returns once the process is reaped
        killed_ns = time.time_ns()
        assert ("controller", -9) in graph.poll()
        graph.restart("controller")
        # Lock-step: a dead peer stalls the loop. Told from the clocks, not from a wait: between the
        # kill and the moment the restarted controller starts its executor (its process start and
        # calibration load: seconds; the time of its log line), the camera publishes (DDS source
        # timestamps) only the frames already in flight: at most d = 2, the positions of the
        # commands sent before the kill.
        restarted = _log_time_ns(graph, "controller", "scheduling: ", 2, 60)
        assert restarted, graph.log("controller")
        slopes_sent = monitor.publish_times("slopes")
        between = sorted(k for k, sent in slopes_sent.items() if killed_ns < sent < restarted)
        assert len(between) <= 2, (between, graph.log("wfs_camera")[-1000:])
        stalled = max(k for k, sent in slopes_sent.items() if sent < restarted)
        assert monitor.wait_for("slopes", stalled + 40, 60), graph.log("controller")
        assert not graph.poll()
        late = sorted(monitor.values["strehl"])[-20:]
        assert monitor.array("strehl", late)[:, 0].mean() > 0.3          # closed again
        # A wrong-size and a NaN message: refused with a log line naming topic and frame.
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=d)
        node = rclpy.create_node("bad_publisher", context=context)
        pub = node.create_publisher(Float32MultiArray, f"{NAMESPACE}/actuator_commands", LOOP_QOS)
        pub.publish(make_array_message(999_999, np.zeros(5), ("actuators",)))
        bad = np.zeros(672)
        bad[3] = np.nan
        pub.publish(make_array_message(999_998, bad, ("actuators",), check_finite=False))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and "999998" not in graph.log("asm"):
            time.sleep(0.1)
        node.destroy_node()
        context.try_shutdown()
        log = graph.log("asm")
        assert f"topic '{NAMESPACE}/actuator_commands' frame 999999: expected shape (672,), got (5,)" in log
        assert f"topic '{NAMESPACE}/actuator_commands' frame 999998: non-finite value nan" in log
        # SIGUSR1: every thread's traceback into the node's log (faulthandler), and the node runs on
        os.kill(graph.node("controller").pid, signal.SIGUSR1)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and "in run_nodes" not in graph.log("controller"):
            time.sleep(0.1)
        assert re.search(r"Current thread 0x[0-9a-f]+ \(most recent call first\):\n(  File .*\n)*"
                         r"  File \".*soul_ao/nodes/node_process\.py\", line \d+ in run_nodes", graph.log("controller"))
        assert monitor.wait_for("slopes", monitor.count("slopes") + 20, 30), graph.log("controller")
        assert not graph.poll()


def _log_time_ns(graph: LoopGraph, node: str, words: str, nth: int, timeout_s: float) -> int | None:
    """When node ``node`` logged its ``nth`` line holding ``words`` (ns of the system clock, from the
    ROS log line's stamp; its log holds every process of the node, restarts appended), once it has
    (None after ``timeout_s``)."""
    pattern = re.compile(r"^\[\w+\] \[(\d+)\.(\d{9})\] \[[^]]*\]: " + re.escape(words), re.M)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        stamps = pattern.findall(graph.log(node))
        if len(stamps) >= nth:
            seconds, nanoseconds = stamps[nth - 1]
            return int(seconds) * 1_000_000_000 + int(nanoseconds)
        time.sleep(0.05)
    return None


def start_asm_and_see_it_publish(exe, env, command_prefix=()):
    """Start the ``asm`` program with remaps and a parameter; it must publish its flat frames 0, 1."""
    d = domain()
    env = {**env, "ROS_DOMAIN_ID": str(d)}
    overrides = "[" + ",".join(f"'{o}'" for o in SMALL) + "]"
    with LoopMonitor(("actuator_positions",), namespace="/bench", domain_id=d) as monitor:
        proc = subprocess.Popen([*command_prefix, str(exe), "--ros-args", "-r", "__ns:=/bench", "-r", "__node:=asm_a",
                                 "-p", f"overrides:={overrides}", "-p", "stroke_limit_nm:=20000.0"],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            assert monitor.wait_for("actuator_positions", 2, 60)
            assert sorted(monitor.values["actuator_positions"]) == [0, 1]          # the flat frames 0..d-1
            with ParamClient("/bench/asm_a", domain_id=d) as client:
                assert client.get(["stroke_limit_nm"]) == {"stroke_limit_nm": 20000.0}
        finally:
            os.killpg(proc.pid, 2)
            out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, out


def test_executable_found_as_ros2_run_finds_it_starts_and_publishes(cache_env, tmp_path):
    """`ros2 run soul_ao asm` resolution (ament index + lib/soul_ao), then start it and see it publish."""
    from soul_ao.nodes.ros_env import RosLookupError

    try:
        exe = find_executable("soul_ao", "asm")
    except RosLookupError as err:          # (any other error is a failure, not a skip)
        pytest.skip(f"soul_ao not installed as a ROS package in this prefix: {err}")
    start_asm_and_see_it_publish(exe, {**ros_environment(), **cache_env, "OPENBLAS_NUM_THREADS": "1"})


def test_colcon_built_node_found_as_ros2_run_finds_it_starts_and_publishes(cache_env, tmp_path):
    """After `colcon build` and `source install/setup.bash`, the node ros2run finds starts and publishes."""
    from test_packaging import _colcon, _copy_sources

    if _colcon() is None:
        pytest.skip("colcon not installed (pip install colcon-common-extensions)")
    _copy_sources(tmp_path)
    env = {k: v for k, v in os.environ.items() if k != "AMENT_PREFIX_PATH"}
    built = subprocess.run([_colcon(), "--log-base", "log", "build", "--base-paths", "src", "--build-base", "build",
                            "--install-base", "install"], cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=180)
    assert built.returncode == 0, built.stdout + built.stderr
    setup = tmp_path / "install" / "setup.bash"
    search_path = subprocess.run(["bash", "-c", f'source "{setup}" && printf %s "$AMENT_PREFIX_PATH"'], env=env,
                                 capture_output=True, text=True, timeout=30).stdout
    exe = find_executable("soul_ao", "asm", search_path=search_path)
    assert exe == tmp_path / "install" / "soul_ao" / "lib" / "soul_ao" / "asm"
    # run it as a user would: in a shell that sourced the install (PYTHONPATH, AMENT_PREFIX_PATH)
    start_asm_and_see_it_publish(exe, {**ros_environment(), **cache_env, "OPENBLAS_NUM_THREADS": "1"},
                                 ("bash", "-c", f'source "{setup}" && exec "$0" "$@"'))
