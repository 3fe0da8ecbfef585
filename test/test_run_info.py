"""A bag's run record read by the analysis (issue 16 §1) and the defects 3, 4, 5, 6 and 10 of issue 16 §3.

Synthetic bags (the analyze tests' white-residual run) with and without a run record, a bag of the
in-process loop (OPD maps recorded: the PSF's SR), and one real recorder against a publisher that
skips frames.
"""

from __future__ import annotations

import signal
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from soul_ao.bag.cdr import encode_frame
from soul_ao.bag.run_info import RUN_KEY, build_run_record, dump_run, read_run
from soul_ao.bag.writer import BagWriter, write_metadata_yaml
from soul_ao.cli import main as cli
from test_analyze_cli import N_MODES, T0, _string_cdr, _write_run

RUN_OVERRIDES = ["loop.frame_rate_hz=250", "atmosphere.seeing_arcsec=1.3", f"controller.n_controlled={N_MODES}",
                 "modes.n_modes=60"]


def _add_run_record(bag: Path, overrides=RUN_OVERRIDES, parameters=None) -> Path:
    """Put a run record into a finished bag's metadata.yaml, as the recorder does at close."""
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    run = build_run_record(config_file="", overrides=overrides, pacing="realtime", parameters=parameters or {})
    info["custom_data"] = {**(info.get("custom_data") or {}), RUN_KEY: dump_run(run)}
    write_metadata_yaml(bag, info)
    return bag


@pytest.fixture(scope="module")
def old_and_new(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("run_info")
    old = _write_run(d / "old", 1.0, seed=4)
    new = _add_run_record(_write_run(d / "new", 1.0, seed=4),
                          parameters={"/soul/wfs_camera": {"magnitude_r": 11.5}})
    return old, new


def test_an_old_bag_analyses_as_before_with_the_warning(old_and_new, capsys) -> None:
    old, _ = old_and_new
    assert read_run(old) is None
    assert cli(["analyze", str(old), "--set", f"controller.n_controlled={N_MODES}"]) == 0
    out = capsys.readouterr().out
    assert "frame rate 1000 Hz" in out and "the bag does not record them" in out, out
    assert cli(["bag", "info", str(old)]) == 0
    assert "run: not recorded" in capsys.readouterr().out


def test_analyze_and_view_take_the_run_from_the_bag_and_say_what_overrides_it(old_and_new, tmp_path, capsys) -> None:
    from soul_ao.bag.view import export_view

    _, new = old_and_new
    assert cli(["analyze", str(new)]) == 0
    out = capsys.readouterr().out
    assert "frame rate 250 Hz" in out and 'seeing 1.3"' in out and "R = 11.5" in out, out
    assert "from the bag (configuration: the run's, recorded in the bag)" in out, out
    peak = float(next(line for line in out.splitlines() if line.strip().startswith("1-30 ")).split()[-1])
    assert peak <= 125.0                                          # the PSD ends at the run's Nyquist frequency
    assert cli(["analyze", str(new), "--set", "loop.frame_rate_hz=500", "--set", "atmosphere.seeing_arcsec=0.8"]) == 0
    out = capsys.readouterr().out
    assert "frame rate 500 Hz" in out and 'seeing 0.8"' in out, out
    assert ("--set loop.frame_rate_hz=500 --set atmosphere.seeing_arcsec=0.8 over it changes "
            "atmosphere.seeing_arcsec 1.3 -> 0.8, loop.frame_rate_hz 250.0 -> 500.0") in out, out
    assert export_view(new, tmp_path / "v.mcap").frame_rate_hz == 250.0
    assert export_view(new, tmp_path / "w.mcap", overrides=["loop.frame_rate_hz=400"]).frame_rate_hz == 400.0
    assert cli(["bag", "info", str(new)]) == 0
    out = capsys.readouterr().out
    assert "run:" in out and "loop 250.0 Hz" in out and "pacing realtime" in out, out


def test_compare_takes_each_run_from_its_own_bag(old_and_new, capsys) -> None:
    old, new = old_and_new
    assert cli(["compare", str(new), str(old), "--set", f"controller.n_controlled={N_MODES}"]) == 0
    out = capsys.readouterr().out
    a_line, b_line = (line for line in out.splitlines() if line.startswith(("A: ", "B: ")))
    assert "250 Hz" in a_line and "1000 Hz" in b_line, out
    assert "from the bag (configuration: the run's, recorded in the bag; --set controller.n_controlled=50 " \
           "changes nothing of it)" in out, out
    assert "the bag does not record them" in out, out


def test_bag_info_counts_no_missing_frame_on_an_image_recorded_every_10_frames(tmp_path, capsys) -> None:
    """Defect 3: images published every 10 frames are complete, not 9 in 10 missing."""
    bag = tmp_path / "images"
    with BagWriter(bag) as w:
        w.add_topic("/soul/mirror_opd")
        w.add_topic("/soul/slopes")
        for k in range(0, 500):
            if k % 10 == 0:
                w.write("/soul/mirror_opd", encode_frame(k, np.zeros((4, 4)), ["rows", "columns"]), T0 + k)
            if k != 250:
                w.write("/soul/slopes", encode_frame(k, np.zeros(3), ["slopes"]), T0 + k)
    assert cli(["bag", "info", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "frames 0..490 every 10, missing 0, repeated 0" in out, out
    assert "frames 0..499, missing 1, repeated 0" in out, out                    # a real gap is still one


def test_publication_gaps_tell_skipped_from_lost() -> None:
    """Defect 4: consecutive sequence numbers across a frame gap = never published; a sequence gap = lost."""
    from soul_ao.nodes.publication_gaps import PublicationGaps

    g = PublicationGaps()
    for seq, frame in enumerate([0, 1, 2, 5, 6], start=1):        # frames 3, 4 skipped by the node
        g.observe(b"w", seq, frame, 1)
    g.observe(b"w", 7, 9, 1)                                       # message 6 lost (one of frames 7, 8), one skipped
    assert (g.not_published, g.lost, g.lost_messages) == (3, 1, 1)
    batches = PublicationGaps()                                    # telemetry: 50 frames a message
    batches.observe(b"t", 1, 0, 50)
    batches.observe(b"t", 3, 100, 50)
    assert (batches.not_published, batches.lost) == (0, 50)
    images = PublicationGaps()                                     # every 10th frame: no gap at all
    for seq, frame in enumerate(range(0, 100, 10), start=1):
        images.observe(b"i", seq, frame, 1, step=10)
    assert (images.not_published, images.lost) == (0, 0)


SKIPPING_PUBLISHER = textwrap.dedent("""
    import time, numpy as np, rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, DurabilityPolicy
    from std_msgs.msg import Float32MultiArray
    from soul_ao.frame_messages import make_array_message
    rclpy.init()
    node = Node('skipper', namespace='/soul')
    pub = node.create_publisher(Float32MultiArray, 'slopes', QoSProfile(depth=200, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    deadline = time.monotonic() + 30
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        time.sleep(0.02)
    for k in [*range(0, 20), *range(30, 60)]:          # frames 20..29 never published
        pub.publish(make_array_message(k, np.zeros(4, np.float32) + k, ("slopes",)))
        time.sleep(0.002)
    print('published', flush=True)
    time.sleep(2.0)
    node.destroy_node()
    rclpy.try_shutdown()
""")


def test_recorder_says_frames_were_never_published_not_lost(tmp_path) -> None:
    """Defect 4, end to end: a node that skips frames 20..29 is not data loss, and the recorder says so."""
    from graph_support import domain
    from test_recorder_support import processes, ros_env, start, start_recorder, wait_line

    env = ros_env(domain())
    bag = tmp_path / "skipped"
    with processes() as procs:
        rec = start_recorder(procs, env, "-o", str(bag))
        pub = start([sys.executable, "-c", SKIPPING_PUBLISHER], env)
        procs.append(pub)
        wait_line(pub, "published", 60)
        pub.wait(timeout=30)
        rec.send_signal(signal.SIGINT)
        out, err = rec.communicate(timeout=30)
    rows = {r["topic"]: r for r in yaml.safe_load(yaml.safe_load((bag / "metadata.yaml").read_text())
                                                  ["rosbag2_bagfile_information"]["custom_data"]
                                                  ["soul_ao.recorder.report"])}
    r = rows["/soul/slopes"]
    assert (r["recorded"], r["missing"], r["not_published"], r["lost"]) == (50, 10, 10, 0), (r, err)
    assert "frames never published" in err and "/soul/slopes (10)" in err and "data loss" not in err, err


def _opened_bag(path: Path, open_at: int, n_frames: int = 3000) -> Path:
    """White residuals and commands, and a loop_opened event at frame ``open_at``."""
    import json

    rng = np.random.default_rng(5)
    with BagWriter(path) as w:
        for topic in ("modal_measurement", "modal_command"):
            w.add_topic(f"/soul/{topic}")
        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(Stores.ROS2_KILTED)
        text, _ = store.generate_msgdef("std_msgs/msg/String", ros_version=2)
        w.add_topic("/soul/loop_events", "std_msgs/msg/String", definition=text,
                    type_hash=store.hash_rihs01("std_msgs/msg/String"))
        for k in range(n_frames):
            t = T0 + k * 1_000_000
            w.write("/soul/modal_measurement", encode_frame(k, rng.normal(0, 10, N_MODES), ["modes"]), t)
            w.write("/soul/modal_command", encode_frame(k, rng.normal(0, 50, N_MODES), ["modes"]), t)
            if k == open_at:
                w.write("/soul/loop_events", _string_cdr(json.dumps(
                    {"node": "/soul/controller", "event": "loop_opened", "frame": k, "reason": "safety"})), t)
    return path


def test_optimize_leaves_out_the_transient_and_the_open_loop_or_refuses(tmp_path, capsys) -> None:
    """Defect 5."""
    bag = _opened_bag(tmp_path / "opened", 2000)
    profile = tmp_path / "p.yaml"
    assert cli(["optimize", str(bag), "-o", str(profile), "--set", f"controller.n_controlled={N_MODES}"]) == 0
    out = capsys.readouterr().out
    assert "warning: the loop opened at frame 2000 (/soul/controller: safety)" in out, out
    assert "start-up transient left out: frames 0..99" in out, out
    assert f"bag {bag}: frames 100..1999 (1900)" in out, out
    assert cli(["optimize", str(bag), "-o", str(profile), "--last-frame", "2500"]) == 2
    assert "the loop opened at frame 2000" in capsys.readouterr().err
    early = _opened_bag(tmp_path / "early", 150)
    assert cli(["optimize", str(early), "-o", str(profile)]) == 2
    assert "too few closed-loop frames" in capsys.readouterr().err


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory, cache) -> Path:
    """An in-process run with the OPD maps, 60 modes, 50 controlled: residual_modes wider than the commands."""
    from soul_ao.config import load_config
    from soul_ao.loop import LockstepLoop
    from soul_ao.loop_recording import record_run
    from soul_ao.system import SoulSystem

    overrides = ["wfs.n_subapertures=10", "modes.n_modes=60", "controller.n_controlled=50", "wfs.model=fast",
                 "loop.frame_rate_hz=500"]
    system = SoulSystem.build(load_config(None, overrides), cache)
    bag = tmp_path_factory.mktemp("sim") / "run"
    record_run(LockstepLoop(system), 600, bag, overrides=overrides)
    return bag


def test_analyze_true_residual_wider_than_the_commands(sim_bag, capsys) -> None:
    """Defect 6: residual_modes (60 modes) against modal_command (50) analyses the 50 controlled ones."""
    assert cli(["analyze", str(sim_bag), "--residual-topic", "residual_modes"]) == 0
    out = capsys.readouterr().out
    assert "residual_modes has 60 modes, modal_command 50" in out and ", 50 modes" in out, out


def test_the_three_srs_are_named_and_the_psf_sr_printed(sim_bag, capsys) -> None:
    """Defect 10, and the in-process loop's bag has its run record too (500 Hz without --set)."""
    run = read_run(sim_bag)
    assert run is not None and run.configuration["loop"]["frame_rate_hz"] == 500.0
    assert {"/soul/controller", "/soul/asm"} <= set(run.parameters)
    assert cli(["analyze", str(sim_bag)]) == 0
    out = capsys.readouterr().out
    assert "frame rate 500 Hz" in out, out
    assert "mean per-frame SR (Marechal" in out and "long-exposure SR (peak of the mean PSF" in out, out
    assert "long-exposure SR:" not in out
