"""End to end: a bag recorded from the live node graph (lockstep, small system) reads back and analyses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from graph_support import domain
from test_recorder_support import processes, ros_env, start_recorder, stop_recorder

graph = pytest.importorskip("soul_ao.nodes.graph")

N_FRAMES = 300
OVERRIDES = ["wfs.n_subapertures=10", "modes.n_modes=60", "controller.n_controlled=50", "wfs.model=fast"]
BATCH_FRAMES, IMAGE_EVERY = 50, 10               # the default telemetry.batch_frames and image_every_frames
TELEMETRY_TOPICS = ("residual_modes", "strehl", "modal_measurement", "modal_command", "actuator_forces")
LOOP_TOPICS = ("turbulence_modes", "turbulence_variance", "slopes", "actuator_commands", "actuator_positions",
               "asm_limits", *TELEMETRY_TOPICS)
#: decimated images (the fast model's WFS reads the modes and the variance, not the map)
IMAGE_TOPICS = ("mirror_opd", "turbulence_opd")


@pytest.fixture(scope="module")
def graph_bag(tmp_path_factory) -> tuple[Path, str]:
    from soul_ao.config import load_config
    from soul_ao.system import SoulSystem

    cache = tmp_path_factory.mktemp("calibration")
    mp = pytest.MonkeyPatch()
    mp.setenv("SOUL_AO_CACHE", str(cache))
    try:
        SoulSystem.build(load_config(None, OVERRIDES))  # nodes then load the calibration from the cache
    finally:
        mp.undo()
    bag = tmp_path_factory.mktemp("graph") / "soul_graph"
    domain_id = domain()
    env = ros_env(domain_id)
    env["SOUL_AO_CACHE"] = str(cache)
    with processes() as procs:
        rec = start_recorder(procs, env, "-o", str(bag))
        # the recorder runs apart here: hold the loop until it subscribes (LoopGraph(with_recorder) does this)
        loop = graph.LoopGraph(overrides=OVERRIDES, pacing="lockstep", domain_id=domain_id, max_frames=N_FRAMES,
                               env={"SOUL_AO_CACHE": str(cache)},
                               node_parameters={"turbulence_source": {"wait_for_subscribers": 2,
                                                                     "wait_for_recorder": True}})
        with loop:
            finished = loop.wait(60)
            finished_runs = loop.finished_runs()      # (a cut teardown: see exit_codes.TEARDOWN_CUT)
            report = loop.report()
        assert finished and finished_runs, \
            f"the graph did not run {N_FRAMES} lockstep frames and exit in 60 s:\n{report}"
        out = stop_recorder(rec, 30)
    return bag, out


def test_graph_bag_published_equals_recorded(graph_bag) -> None:
    bag, out = graph_bag
    rows = {r["topic"]: r for r in yaml.safe_load(yaml.safe_load((bag / "metadata.yaml").read_text())
                                                  ["rosbag2_bagfile_information"]["custom_data"]
                                                  ["soul_ao.recorder.report"])}
    for name in LOOP_TOPICS:
        r = rows[f"/soul/{name}"]
        assert r["frames"] == r["published"] and r["missing"] == 0 and r["repeated"] == 0, r
        assert r["published"] >= N_FRAMES - 1, r  # every frame of the run (positions start at frame d)
    for name in TELEMETRY_TOPICS:                 # batches: fewer messages than frames, every frame there
        r = rows[f"/soul/{name}"]
        assert r["recorded"] == -(-r["frames"] // BATCH_FRAMES), r
    for name in IMAGE_TOPICS:                     # a decimated image: every IMAGE_EVERY-th frame, none missing
        r = rows[f"/soul/{name}"]
        assert (r["every"], r["missing"], r["first_frame"] % IMAGE_EVERY) == (IMAGE_EVERY, 0, 0), r
        assert r["published"] == r["recorded"] >= N_FRAMES // IMAGE_EVERY, r
    assert "/soul/loop_events" in rows and "/parameter_events" in rows and "/rosout" in rows


def test_graph_bag_same_with_rosbags_and_mcap(graph_bag) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from soul_ao.bag.reader import open_bag, read_arrays

    bag, _ = graph_bag
    info = open_bag(bag)
    for name in ("modal_command", "actuator_forces", "strehl", "slopes"):
        s = read_arrays(bag, f"/soul/{name}")
        assert s.missing_frames.size == 0
        decoded, messages = {}, 0
        for f in sorted(bag.glob("*.mcap")):
            with open(f, "rb") as fh:
                for _, _, _, msg in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                        topics=[f"/soul/{name}"]):
                    messages += 1     # a batch of n frames: dim[0] is (frame=<first>, n), the data n x values
                    first, n = int(msg.layout.dim[0].label.split("=")[1]), msg.layout.dim[0].size
                    for j, row in enumerate(np.asarray(msg.data, np.float32).reshape(n, -1)):
                        decoded[first + j] = row
        assert messages == info.topics[f"/soul/{name}"].message_count
        assert (messages < len(s)) == (name != "slopes")     # telemetry comes in batches, slopes frame by frame
        assert sorted(decoded) == s.frames.tolist()
        for i, k in enumerate(s.frames):
            assert np.array_equal(decoded[int(k)], s.data[i].ravel())


def test_analyze_graph_bag(graph_bag, capsys) -> None:
    from soul_ao.cli import main as cli

    bag, _ = graph_bag
    assert cli(["analyze", str(bag), *sum((["--set", o] for o in OVERRIDES), []), "--nperseg", "64"]) == 0
    out = capsys.readouterr().out
    assert "mean per-frame SR" in out and "ASM forces: power" in out
    # the loop closes: residual variance below the POL turbulence in the first mode group
    row = next(line for line in out.splitlines() if line.strip().startswith("1-30 "))
    res_var, pol_var = float(row.split()[1]), float(row.split()[3])
    assert res_var < pol_var


def test_a_recorder_started_apart_asks_the_nodes_for_the_run(graph_bag) -> None:
    """Issue 16 §1: a recorder outside the graph (no common parameters of its own) records the configuration
    the loop nodes declare, and every loop node's parameters, asked through their parameter services."""
    from soul_ao.bag.run_info import read_run
    from soul_ao.config import load_config

    bag, _ = graph_bag
    run = read_run(bag)
    assert run is not None and run.configuration_source == "node controller's parameters"
    assert run.config() == load_config(None, OVERRIDES) and run.overrides == OVERRIDES
    assert {f"/soul/{n}" for n in ("turbulence_source", "wfs_camera", "controller", "asm")} <= set(run.parameters)
