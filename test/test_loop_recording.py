"""In-process recording (soul_ao.loop_recording): the bag of a LockstepLoop run holds what the graph's bag
holds, frame for frame, and analyses alike."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from soul_ao.bag.analysis import summarize_arrays, summarize_bag
from soul_ao.bag.reader import open_bag, read_arrays
from soul_ao.config import load_config
from soul_ao.loop import LockstepLoop
from soul_ao.loop_recording import SOURCE_KEY, LoopRecording
from soul_ao.system import SoulSystem

SMALL = ["wfs.n_subapertures=10", "modes.n_modes=60", "controller.n_controlled=50", "wfs.model=fast"]
FRAME_TOPICS = ("turbulence_opd", "turbulence_modes", "slopes", "actuator_commands", "actuator_positions",
                "asm_limits", "mirror_opd", "residual_modes", "strehl", "modal_measurement", "modal_command",
                "actuator_forces")


def in_process_bag(path: Path, cache, overrides, n_frames: int, **options) -> tuple[Path, list]:
    """Record a fresh LockstepLoop run of ``overrides``; return (bag, the loop's frame results)."""
    loop = LockstepLoop(SoulSystem.build(load_config(None, overrides), cache))
    results = []
    with LoopRecording(loop, path, max_frames=n_frames, overrides=overrides, **options) as recording:
        for _ in range(n_frames):
            results.append(loop.step())
            recording.add(results[-1])
    return path, results


def test_bag_holds_every_frame_and_reads_with_rosbags_and_doctor(tmp_path, cache) -> None:
    from bag_validate import assert_doctor_clean

    n, d = 120, load_config().loop.delay_frames
    bag, results = in_process_bag(tmp_path / "run", cache, SMALL, n)
    info = open_bag(bag)                                     # rosbags reads it
    assert {f"/soul/{t}" for t in FRAME_TOPICS} | {"/parameter_events", "/soul/loop_events"} <= set(info.topics)
    assert_doctor_clean(bag)
    for name, first, last, every in (("slopes", 0, n - 1, 1), ("modal_command", 0, n - 1, 1),
                                     ("actuator_positions", 0, n - 1 + d, 1), ("mirror_opd", 0, n - 1 + d, 10)):
        s = read_arrays(bag, f"/soul/{name}")
        assert s.frames.tolist() == list(range(first, last + 1, every)), name
    # telemetry in batches of telemetry.batch_frames (50): fewer messages than frames
    assert info.topics["/soul/modal_command"].message_count == -(-n // 50)
    # the arrays are the loop's own, bit for bit
    commands = read_arrays(bag, "/soul/modal_command").data
    assert np.array_equal(commands, np.stack([r.controller.modal_command_nm for r in results]))
    positions = read_arrays(bag, "/soul/actuator_positions")
    assert np.array_equal(positions.data[d:], np.stack([r.applied.positions_nm for r in results]))
    rows = yaml.safe_load(yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
                          ["custom_data"]["soul_ao.recorder.report"])
    assert all(r.get("missing", 0) == 0 for r in rows)
    assert "LockstepLoop" in yaml.safe_load(yaml.safe_load((bag / "metadata.yaml").read_text())
                                            ["rosbag2_bagfile_information"]["custom_data"][SOURCE_KEY])["source"]


def test_bag_analyses_as_the_run_in_memory(tmp_path, cache) -> None:
    config = load_config(None, SMALL)
    bag, results = in_process_bag(tmp_path / "run", cache, SMALL, 200)
    d = config.loop.delay_frames
    memory = summarize_arrays(residual_modes=np.stack([r.controller.modal_measurement_nm for r in results]),
                              modal_commands=np.stack([r.controller.modal_command_nm for r in results]),
                              forces=np.stack([r.mirror.forces_n for r in results]),
                              strehl=np.stack([[r.wfs.strehl, r.wfs.residual_rms_nm] for r in results]),
                              frame_rate_hz=config.loop.frame_rate_hz, delay_frames=d, nperseg=64)
    recorded = summarize_bag(bag, frame_rate_hz=config.loop.frame_rate_hz, delay_frames=d, nperseg=64)
    np.testing.assert_array_equal(recorded.residual_variance_nm2, memory.residual_variance_nm2)
    np.testing.assert_array_equal(recorded.residual_psd, memory.residual_psd)
    np.testing.assert_array_equal(recorded.pol_rms_nm, memory.pol_rms_nm)
    assert recorded.force_power == memory.force_power
    # and the loop closed on it: the residual is well below the pseudo-open-loop turbulence
    assert recorded.residual_variance_nm2[:30].sum() < 0.3 * (recorded.pol_rms_nm[:30] ** 2).sum()


def test_exclude_leaves_topics_out_and_a_bad_expression_is_named(tmp_path, cache) -> None:
    from soul_ao.errors import BagError

    bag, _ = in_process_bag(tmp_path / "small", cache, SMALL, 20, exclude="turbulence_opd|mirror_opd")
    topics = set(open_bag(bag).topics)
    assert "/soul/turbulence_opd" not in topics and "/soul/mirror_opd" not in topics
    assert "/soul/turbulence_modes" in topics
    loop = LockstepLoop(SoulSystem.build(load_config(None, SMALL), cache))
    with pytest.raises(BagError, match="exclude"):
        LoopRecording(loop, tmp_path / "bad", exclude="(")


def test_sim_record_cli(tmp_path, capsys, monkeypatch) -> None:
    from soul_ao.cli import main as cli

    sets = sum((["--set", o] for o in SMALL), [])
    bag = tmp_path / "sim_bag"
    assert cli(["sim", "--frames", "60", "--quiet", *sets, "-o", str(bag)]) == 0
    out = capsys.readouterr().out
    assert f"bag {bag}" in out and "/soul/modal_command" in out
    assert read_arrays(bag, "/soul/slopes").frames.size == 60
    assert cli(["sim", "--frames", "10", "--quiet", *sets, "-o", str(bag)]) == 2      # exists: refused
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exists" in err


# -- against the node graph: the same seed gives the same bag --------------------------------------------

graph_bag = None
try:                                   # the lock-step graph's bag (ROS needed), shared with its own tests
    from test_recorder_graph import N_FRAMES, OVERRIDES, graph_bag  # noqa: F811
except ImportError:                    # pragma: no cover - no ROS wheels
    pass


def offered_qos(bag: Path) -> dict[str, list[tuple[str, int, str, str]]]:
    """topic -> (history, depth, reliability, durability) of each offered QoS, from metadata.yaml."""
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    out = {}
    for t in info["topics_with_message_count"]:
        profiles = t["topic_metadata"]["offered_qos_profiles"]
        profiles = yaml.safe_load(profiles) if isinstance(profiles, str) else profiles
        out[t["topic_metadata"]["name"]] = [(q["history"], q["depth"], q["reliability"], q["durability"])
                                            for q in profiles]
    return out


@pytest.mark.skipif(graph_bag is None, reason="the ROS 2 wheels are not installed")
def test_in_process_bag_equals_the_lockstep_graph_bag(graph_bag, tmp_path, cache) -> None:
    from soul_ao.bag.events import read_parameter_timeline, split_timeline

    graph_path, _ = graph_bag
    mine, _ = in_process_bag(tmp_path / "in_process", cache, OVERRIDES, N_FRAMES)
    for name in FRAME_TOPICS:
        a, b = read_arrays(graph_path, f"/soul/{name}"), read_arrays(mine, f"/soul/{name}")
        common, ia, ib = np.intersect1d(a.frames, b.frames, return_indices=True)
        assert common.size >= min(a.frames.size, b.frames.size) - 1 and common.size > 0.9 * b.frames.size, name
        assert a.labels == b.labels, name
        np.testing.assert_array_equal(a.data[ia], b.data[ib], err_msg=name)
    # the QoS the in-process bag declares is what the graph's writers offered, as far as DDS discovery
    # tells a recorder (reliability and durability; not the history: the graph's bag says unknown, 0)
    offered_graph, offered_mine = offered_qos(graph_path), offered_qos(mine)
    for name in FRAME_TOPICS:
        assert [q[2:] for q in offered_mine[f"/soul/{name}"]] == [q[2:] for q in offered_graph[f"/soul/{name}"]], name
    config = load_config(None, OVERRIDES)
    kw = dict(frame_rate_hz=config.loop.frame_rate_hz, delay_frames=config.loop.delay_frames, nperseg=64)
    s_graph, s_mine = summarize_bag(graph_path, **kw), summarize_bag(mine, **kw)
    assert s_graph.frames.tolist() == s_mine.frames.tolist()
    np.testing.assert_array_equal(s_graph.residual_variance_nm2, s_mine.residual_variance_nm2)
    np.testing.assert_array_equal(s_graph.residual_psd, s_mine.residual_psd)
    np.testing.assert_array_equal(s_graph.pol_psd, s_mine.pol_psd)
    assert s_graph.force_power == s_mine.force_power
    # every node's live parameters are declared, with the starting values the graph's nodes declared:
    # the graph's run record holds what each node answered when asked at the start (its parameter
    # timeline catches only the declarations made after the recorder matched: none on a busy machine)
    import importlib

    from soul_ao.bag.run_info import read_run

    declared = {(c.node, c.name): c.value for c in split_timeline(read_parameter_timeline(mine))[0]}
    started = read_run(graph_path).parameters
    for node, cls in (("turbulence_source", "TurbulenceSourceNode"), ("wfs_camera", "WfsCameraNode"),
                      ("controller", "ControllerNode"), ("asm", "AsmNode")):
        names = getattr(importlib.import_module(f"soul_ao.nodes.{node}"), cls).LIVE_PARAMETERS
        assert {(f"/soul/{node}", n) for n in names} <= set(declared), node
        for name in names:
            graph_value, value = started[f"/soul/{node}"][name], declared[(f"/soul/{node}", name)]
            if isinstance(value, list):
                np.testing.assert_array_equal(graph_value, value, err_msg=f"{node}.{name}")
            else:
                assert graph_value == value, (node, name, graph_value, value)


def test_a_recorded_parameter_change_reads_back_with_its_frame(tmp_path, cache) -> None:
    """A caller's live change (here the gains, halved from frame 30) is in the bag as the graph
    records one: the set on /parameter_events, the frame it took effect at on loop_events; analyze's
    controller state then holds the new gains."""
    from soul_ao.bag.events import controller_state, read_parameter_timeline, split_timeline

    loop = LockstepLoop(SoulSystem.build(load_config(None, SMALL), cache))
    with LoopRecording(loop, tmp_path / "change", max_frames=60) as recording:
        for k in range(60):
            if k == 30:
                gain = (0.5 * loop.controller.gain).tolist()
                loop.controller.set_gains(np.asarray(gain), loop.controller.forgetting_factor)
                recording.record_parameters("controller", {"gain": gain}, k)
            recording.add(loop.step())
    timeline = read_parameter_timeline(tmp_path / "change")
    _, changes = split_timeline(timeline)
    assert [(c.node, c.name, c.frame) for c in changes] == [("/soul/controller", "gain", 30)]
    assert changes[0].set_time_ns is not None
    state = controller_state(timeline, None, None)
    np.testing.assert_allclose(state.gain, gain)
