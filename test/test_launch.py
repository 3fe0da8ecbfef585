"""``ros2 launch soul_ao loop.launch.py`` starts the graph ``soul-ao up`` starts: the same nodes, the
same parameters, and (where launch_ros is installed) the same bits in lock-step.

The launch file's nodes come from :func:`soul_ao.commands.up_graph.launched_nodes`; here they are held
to what ``up`` writes for the same options: its parser (the ``soul-ao`` command line), its graph, and
the parameter file that graph gives its node processes, read back as rcl reads it (``/**`` first,
then the node's full name over it). The executables are held to the modules ``up`` runs.
"""

from __future__ import annotations

import importlib.metadata
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from soul_ao.cli import build_parser
from soul_ao.commands.up_graph import launched_nodes, loop_graph, rt_priority
from soul_ao.commands.up_recording import recording_parameters, recording_plan

REPO = Path(__file__).resolve().parents[1]
LAUNCH_FILE = REPO / "launch" / "loop.launch.py"
SKIP_NO_LAUNCH_ROS = "launch_ros is not on PyPI: built from its sources (docs/launch.md)"


def up_graph(words: list[str], observers: int = 0):
    """The graph ``soul-ao up WORDS`` plans, as its main does: parsed by the soul-ao command line
    (``observers``: subscribers of the test's own that the loop waits for)."""
    args = build_parser("up").parse_args(["up", *words])
    args.rt_priority = rt_priority(args)
    recording = recording_plan(args)
    parameters = recording_parameters(recording, args.namespace) if recording is not None else {}
    return loop_graph(args, {}, parameters, observers=observers)


def parameters_as_rcl_reads_them(graph, tmp_path: Path) -> dict[str, dict]:
    """Each node's parameters from the parameter file ``graph`` writes for its processes."""
    graph.log_dir = tmp_path
    graph._write_parameters()
    document = yaml.safe_load(graph.parameters_file.read_text())
    common = document["/**"]["ros__parameters"]
    return {n.name: {**common, **document.get(f"{graph.namespace}/{n.name}", {}).get("ros__parameters", {})}
            for n in graph.nodes}


# (launch arguments, the `soul-ao up` words that mean the same)
CASES = {
    "defaults": ({}, []),
    "lockstep-namespace-overrides": (
        {"pacing": "lockstep", "namespace": "/x", "overrides": "modes.n_modes=60 wfs.model=fast", "frames": "50",
         "config": "config/default.yaml"},
        ["--pacing", "lockstep", "--namespace", "/x", "--set", "modes.n_modes=60", "--set", "wfs.model=fast",
         "--frames", "50", "--config", "config/default.yaml"]),
    "realtime": ({"pacing": "realtime"}, ["--pacing", "realtime"]),
    "record-and-view": ({"output": "BAG", "view": "true", "view_port": "0", "record": "false"},
                        ["-o", "BAG", "--view", "--view-port", "0"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_the_launch_file_starts_the_nodes_of_up_with_its_parameters(case, tmp_path, monkeypatch):
    values, words = CASES[case]
    monkeypatch.chdir(REPO)
    bag = str(tmp_path / "bag")
    values = {k: bag if v == "BAG" else v for k, v in values.items()}
    words = [bag if w == "BAG" else w for w in words]
    launched = launched_nodes(values)
    graph = up_graph(words)
    assert [n.executable for n in launched] == [n.name for n in graph.nodes]
    assert all(not n.hosted for n in graph.nodes)                  # one process a node, as ros2 run starts them
    expected = parameters_as_rcl_reads_them(graph, tmp_path)
    for node in launched:
        assert node.namespace == graph.namespace, node
        assert node.parameters == expected[node.executable], node.executable
        assert node.env == {k: v for k, v in graph.env.items() if k.endswith("_NUM_THREADS")}
    names = [n.executable for n in launched]
    assert names[:4] == ["turbulence_source", "wfs_camera", "controller", "asm"]
    if case == "record-and-view":
        assert names[4:] == ["recorder", "live_view"]
        assert expected["recorder"]["output"] == bag and expected["live_view"]["port"] == 0
    if case == "realtime":                              # up's default priority for real-time pacing
        assert expected["controller"]["rt_priority"] == 20


def test_a_recording_with_excluded_topics_gives_each_loop_node_the_recorded_topics_without_yaml_aliases(
        tmp_path, monkeypatch):
    """Each loop node waits for the recorder on the topics it records (wait_for_recorder): the same
    list for the four, written out in full for each (rcl's parser refuses a YAML alias: "Will not
    support aliasing", and the node does not start)."""
    monkeypatch.chdir(REPO)
    graph = up_graph(["-o", str(tmp_path / "bag"), "--exclude", "turbulence_opd|_forces$"])
    parameters = parameters_as_rcl_reads_them(graph, tmp_path)
    text = graph.parameters_file.read_text()
    assert not re.search(r"[&*]id\d+", text), text
    recorded = [parameters[n]["recorded_topics"] for n in ("turbulence_source", "wfs_camera", "controller", "asm")]
    assert all(r == recorded[0] for r in recorded), recorded
    assert "slopes" in recorded[0] and "turbulence_opd" not in recorded[0] and "actuator_forces" not in recorded[0]
    assert all(parameters[n]["wait_for_recorder"] for n in ("turbulence_source", "wfs_camera", "controller", "asm"))


def test_ros2_run_starts_the_module_up_runs_for_each_launched_node():
    """The launch file starts ``soul_ao``'s executables (``lib/soul_ao/<node>``, pip's console
    scripts), up runs ``python -m <module>``: the same ``main`` for each node."""
    scripts = {e.name: e.value for e in importlib.metadata.entry_points(group="console_scripts")
               if e.dist is not None and e.dist.name == "soul_ao"}
    if not scripts:
        pytest.skip("soul_ao is not pip-installed in this environment")
    graph = up_graph(["--record", "-o", "/nonexistent/bag", "--view"])
    for node in graph.nodes:
        assert scripts[node.name] == f"{node.module}:main", node.name


@pytest.mark.parametrize("values, message", [
    ({"pacing": "fast"}, "invalid choice: 'fast'"),
    ({"record": "yes"}, "record:=yes: true or false"),
    ({"frames": "ten"}, "invalid int value: 'ten'"),
    ({"gain": "0.5"}, "unknown launch argument(s) ['gain']"),
    ({"observers": "one"}, "observers:=one: a number of subscribers"),
])
def test_a_launch_argument_up_refuses_is_refused_with_its_name(values, message):
    with pytest.raises(ValueError) as refused:
        launched_nodes(values)
    assert message in str(refused.value)


# --- the launched graph (real processes) ---------------------------------------------------------
def launch_graph(arguments: dict[str, str], env: dict[str, str], log: Path, timeout_s: float) -> int:
    """Run the launch file with ``arguments`` in a launch service of its own process; its exit code."""
    script = ("import sys, launch\n"
              "from launch.actions import IncludeLaunchDescription\n"
              "from launch.launch_description_sources import PythonLaunchDescriptionSource\n"
              "service = launch.LaunchService()\n"
              f"service.include_launch_description(IncludeLaunchDescription(PythonLaunchDescriptionSource("
              f"{str(LAUNCH_FILE)!r}), launch_arguments={sorted(arguments.items())!r}))\n"
              "sys.exit(service.run())\n")
    with open(log, "wb") as out:
        process = subprocess.Popen([sys.executable, "-c", script], env=env, stdout=out, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            return process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return -1
        finally:
            for sig in (signal.SIGINT, signal.SIGKILL):       # the service, then whatever is left of its group
                try:
                    os.killpg(process.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    pass


def test_the_launched_graph_runs_in_lockstep_bit_identical_to_up(tmp_path):
    if not _launch_ros():
        pytest.skip(SKIP_NO_LAUNCH_ROS)
    from soul_ao.nodes.graph import LoopMonitor
    from soul_ao.nodes.ros_env import ros_environment
    from graph_support import NAMESPACE, calibration_cache, domain, lockstep_reference
    from test_nodes_graph import SMALL, TOPICS

    n_frames = 60
    arguments = {"pacing": "lockstep", "frames": str(n_frames), "namespace": NAMESPACE,
                 "overrides": " ".join(SMALL), "observers": "1"}
    with calibration_cache(tmp_path / "calibration", SMALL) as cache_env:
        d = domain()
        env = {**ros_environment(d), **cache_env}
        with LoopMonitor(TOPICS, namespace=NAMESPACE, domain_id=d) as monitor:
            rc = launch_graph(arguments, env, tmp_path / "launch.log", timeout_s=120)
            log = (tmp_path / "launch.log").read_text(errors="replace")
            assert rc == 0, log[-4000:]
            for topic in TOPICS:
                assert monitor.wait_for(topic, n_frames + (2 if topic == "actuator_positions" else 0), 10), topic
            launched = {t: monitor.array(t, sorted(monitor.values[t])) for t in TOPICS}
        d = domain()
        graph = up_graph(["--pacing", "lockstep", "--frames", str(n_frames), "--namespace", NAMESPACE,
                          "--domain-id", str(d), *(w for o in SMALL for w in ("--set", o))], observers=1)
        with LoopMonitor(TOPICS, namespace=NAMESPACE, domain_id=d) as monitor, graph:   # up's, watched the same way
            assert graph.wait(120), graph.report()
            for topic in TOPICS:
                assert monitor.wait_for(topic, n_frames + (2 if topic == "actuator_positions" else 0), 10), topic
            up = {t: monitor.array(t, sorted(monitor.values[t])) for t in TOPICS}
        reference = lockstep_reference(SMALL, n_frames)
    assert "process has finished cleanly" in log
    for topic in TOPICS:
        np.testing.assert_array_equal(launched[topic], up[topic], err_msg=topic)
        np.testing.assert_array_equal(launched[topic], reference[topic], err_msg=topic)


def _launch_ros() -> bool:
    try:
        import launch_ros  # noqa: F401
    except ImportError:
        return False
    return True
