"""The lock-step node graph with every disturbance on (mis-registration, a vibration line, the daytime
test with the ASM playing the turbulence, the fast model's optical-gain loss) reproduces the
in-process loop bit for bit: the nodes run the same stages.

Same small configuration and process handling as test_nodes_graph.py: this run's own ROS_DOMAIN_ID
and namespace, every process bounded in time and killed by process group at the end.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("rclpy")

from soul_ao.nodes.graph import LoopGraph, LoopMonitor  # noqa: E402
from graph_support import calibration_cache, domain, lockstep_reference  # noqa: E402

DISTURBED = ("wfs.n_subapertures=20", "wfs.pupil_separation_subap=24", "wfs.detector_pixels=60",
             "modes.n_modes=150", "controller.n_controlled=120",
             "disturbances.misregistration.shift_x_subap=0.3", "disturbances.misregistration.rotation_deg=0.5",
             "disturbances.vibrations=[{mode: 1, frequency_hz: 37.0, amplitude_nm: 100.0, damping: 0.02}]",
             "disturbances.daytime.enabled=true", "disturbances.optical_gain.enabled=true",
             "disturbances.ncpa.rms_nm=50.0")
N_FRAMES = 60
TOPICS = ("turbulence_modes", "slopes", "actuator_commands", "actuator_positions", "residual_modes", "strehl")


def test_lockstep_graph_with_disturbances_is_bit_identical_to_the_in_process_loop(tmp_path):
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    with calibration_cache(tmp_path / "cache", DISTURBED) as env:
        reference = lockstep_reference(DISTURBED, N_FRAMES)
        d = domain()
        with LoopMonitor(TOPICS, domain_id=d, namespace="/soul_disturbed") as monitor:
            with LoopGraph(overrides=DISTURBED, domain_id=d, max_frames=N_FRAMES, env=env, observers=1,
                           namespace="/soul_disturbed") as graph:
                finished = graph.wait(120)
                finished_runs = graph.finished_runs()      # (a cut teardown: see exit_codes.TEARDOWN_CUT)
                report = graph.report()
            assert finished and finished_runs, report
            for topic in TOPICS:
                assert monitor.wait_for(topic, N_FRAMES + (2 if topic == "actuator_positions" else 0), 10), topic
            for topic in TOPICS:
                got = monitor.array(topic, sorted(monitor.values[topic]))
                np.testing.assert_array_equal(got, reference[topic], err_msg=topic)
    # daytime: the light path holds the vibration line (mode 1) alone
    tip = np.abs(reference["turbulence_modes"][:, 0]).max()
    assert tip > 10 and np.abs(reference["turbulence_modes"][:, 1:]).max() < 0.01 * tip
