"""Who the loop waits for before frame 0, and what a reader that comes late gets: real node processes.

- Every array topic's writer keeps the last ``HISTORY_FRAMES`` frames for a late reader (loop
  topics, telemetry batches and images alike): ``ros2 topic echo --once strehl`` 20 s into a run
  printed frame 0 while telemetry writers kept 2000 frames and more.
- With ``wait_for_recorder``, a replacement node that does not publish a recorded topic holds frame
  0: the turbulence source says what it waits for, topic by topic, and who publishes each.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

from soul_ao.commands.calibrate import export_calibration  # noqa: E402
from soul_ao.config import load_config  # noqa: E402
from soul_ao.frame_messages import HISTORY_FRAMES  # noqa: E402
from soul_ao.nodes.graph import LoopGraph, LoopMonitor  # noqa: E402
from soul_ao.nodes.turbulence_source import AUDIENCE_REPORT_S  # noqa: E402
from soul_ao.system import SoulSystem  # noqa: E402
from graph_support import NAMESPACE, calibration_fixture, domain  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SMALL = ("wfs.n_subapertures=20", "wfs.pupil_separation_subap=24", "wfs.detector_pixels=60",
         "modes.n_modes=150", "controller.n_controlled=120")
cache_env = calibration_fixture("audience-calibration", SMALL)
#: loop topic, telemetry batches (WFS), image every 10 frames (ASM)
LATE_TOPICS = ("slopes", "strehl", "residual_modes", "mirror_opd")


def test_a_late_reader_gets_the_last_frames_of_every_topic_not_the_start_of_the_run(cache_env):
    d = domain()
    with LoopGraph(overrides=SMALL, namespace=NAMESPACE, domain_id=d, env=cache_env) as graph, \
            LoopMonitor(["strehl"], namespace=NAMESPACE, domain_id=d, keep_values=False) as progress:
        deadline = time.monotonic() + 90
        while ("strehl" not in progress.last or progress.last["strehl"][0] < 4 * HISTORY_FRAMES) \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "strehl" in progress.last and progress.last["strehl"][0] >= 4 * HISTORY_FRAMES, graph.report()
        newest = progress.last["strehl"][0]
        # a transient-local reader that comes now, as `ros2 topic echo` subscribes to these writers
        with LoopMonitor(LATE_TOPICS, namespace=NAMESPACE, domain_id=d, keep_values=False) as late:
            for topic in LATE_TOPICS:
                assert late.wait_for(topic, 1, 30), (topic, graph.report())
            with late._lock:
                first = {t: min(late.stamps[t]) for t in LATE_TOPICS}
    # what the writers still held when it matched: at most HISTORY_FRAMES frames older than the newest
    # frame measured before it subscribed (before: frame 0 on telemetry and images, 5000 and 1000 frames kept)
    assert all(first[t] > newest - HISTORY_FRAMES for t in LATE_TOPICS), (newest, first)


def test_a_replacement_that_leaves_out_recorded_topics_is_named_with_what_frame_0_waits_for(
        cache_env, tmp_path):
    """The example controller publishes actuator_commands only: with the recorder, the loop holds
    frame 0 for a reader of modal_measurement and modal_command, which nobody publishes."""
    export = tmp_path / "export"
    export_calibration(SoulSystem.build(load_config(None, list(SMALL))), export)
    env = {**cache_env, "PYTHONPATH": os.pathsep.join([str(REPO / "examples"), os.environ.get("PYTHONPATH", str(REPO))])}
    d = domain()
    graph = LoopGraph(overrides=SMALL, namespace=NAMESPACE, domain_id=d, env=env, with_recorder=True,
                      node_parameters={"recorder": {"output": str(tmp_path / "bag")}})
    graph.nodes = [n for n in graph.nodes if n.name != "controller"]
    graph.add_node("controller", module="modal_integrator", parameters={"calibration_dir": str(export)})
    expected = {f"{NAMESPACE}/modal_measurement", f"{NAMESPACE}/modal_command"}
    lines: list[str] = []
    with graph:
        # (said every AUDIENCE_REPORT_S; an early report may also list topics not discovered yet)
        deadline = time.monotonic() + 60 + 3 * AUDIENCE_REPORT_S
        while time.monotonic() < deadline:
            lines = [x for x in graph.log("turbulence_source").splitlines() if "frame 0 held" in x]
            if any(unpublished(x) == expected for x in lines):
                break
            time.sleep(0.5)
        report = graph.report()
    assert lines, report
    [line] = [x for x in lines if unpublished(x) == expected][:1] or lines[-1:]
    assert unpublished(line) == expected, line
    assert "a node that replaces a loop node must publish every recorded topic" in line


def test_without_the_recorder_frame_0_waits_are_said_with_each_topics_publisher(cache_env):
    """wait_for_recorder set and no recorder started: every topic is named with the node that publishes it."""
    d = domain()
    with LoopGraph(overrides=SMALL, namespace=NAMESPACE, domain_id=d, env=cache_env,
                   node_parameters={"turbulence_source": {"wait_for_recorder": True}}) as graph:
        deadline = time.monotonic() + 60 + 3 * AUDIENCE_REPORT_S
        publishers: dict[str, str] = {}
        while time.monotonic() < deadline and publishers.get(f"{NAMESPACE}/actuator_forces") != f"{NAMESPACE}/asm":
            time.sleep(0.5)
            lines = [x for x in graph.log("turbulence_source").splitlines() if "frame 0 held" in x]
            publishers = published_by(lines[-1]) if lines else {}
        report = graph.report()
    ns = NAMESPACE
    assert publishers.get(f"{ns}/turbulence_opd") == f"{ns}/turbulence_source", (publishers, report)
    assert publishers.get(f"{ns}/slopes") == publishers.get(f"{ns}/strehl") == f"{ns}/wfs_camera", publishers
    assert publishers.get(f"{ns}/modal_command") == f"{ns}/controller", publishers
    assert publishers.get(f"{ns}/actuator_forces") == publishers.get(f"{ns}/mirror_opd") == f"{ns}/asm", publishers


def published_by(line: str) -> dict[str, str]:
    """topic -> publisher of the 'published by' parts of a 'frame 0 held' line."""
    out = {}
    for part in re.finditer(r"the recorder\) on (\S+(?:, \S+)*), published by ([^;]+?)(?:;|$)", line):
        out.update({topic: part.group(2).strip() for topic in part.group(1).split(", ")})
    return out


def unpublished(line: str) -> set[str]:
    """The topics a 'frame 0 held' line says nobody publishes."""
    found = re.search(r"on (\S+(?:, \S+)*): no node publishes them", line)
    return set(found.group(1).split(", ")) if found else set()
