"""A bag from the live graph says what run it holds (issue 16 §1), and a SIGKILLed recorder's checkpoints
survive ``bag repair`` (issue 17 item 3).

One composed lock-step graph at 250 Hz with the recorder: its run record (merged configuration,
composition, calibration, every loop node's parameters) read back with the mcap reader and
``read_run``, and ``analyze``/``optimize``/``bag info`` taking the rate from it. A second graph whose
recorder is killed with SIGKILL mid-run: the repaired bag has the run record and the report of the
last checkpoint.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
import yaml

from bag_validate import assert_doctor_clean
from graph_support import calibration_fixture, domain

graph = pytest.importorskip("soul_ao.nodes.graph")

OVERRIDES = ["wfs.n_subapertures=10", "modes.n_modes=60", "controller.n_controlled=50", "wfs.model=fast",
             "loop.frame_rate_hz=250", "atmosphere.seeing_arcsec=1.1", "guide_star.magnitude_r=9.5"]
COMPOSED = [("turbulence_source", "wfs_camera"), ("controller", "asm")]
LOOP_NODES = ("turbulence_source", "wfs_camera", "controller", "asm")


cache_env = calibration_fixture("run-record-calibration", OVERRIDES)


@pytest.fixture(scope="module")
def cache(cache_env) -> Path:
    return Path(cache_env["SOUL_AO_CACHE"])


def _graph(bag: Path, cache: Path, frames: int) -> "graph.LoopGraph":
    return graph.LoopGraph(overrides=OVERRIDES, pacing="lockstep", domain_id=domain(),
                           max_frames=frames, with_recorder=True, composed=COMPOSED,
                           env={"SOUL_AO_CACHE": str(cache)}, node_parameters={"recorder": {"output": str(bag)}})


@pytest.fixture(scope="module")
def graph_bag(tmp_path_factory, cache) -> Path:
    bag = tmp_path_factory.mktemp("run") / "soul_run"
    with _graph(bag, cache, 400) as loop:
        processes = [n.name for n in loop.nodes if n.name != "recorder"]
        finished = loop.wait(90, processes)
        report = loop.report()
        loop.stop()
    assert finished, f"the composed graph did not run 400 frames in 90 s:\n{report}"
    assert (bag / "metadata.yaml").exists(), report
    return bag


def test_run_record_holds_configuration_composition_and_every_node(graph_bag, cache) -> None:
    from mcap.reader import make_reader

    from soul_ao.bag.run_info import CHECKPOINT_RECORD, RUN_KEY, read_run
    from soul_ao.config import load_config

    config = load_config(None, OVERRIDES)
    run = read_run(graph_bag)
    assert run is not None
    assert run.config() == config                          # the merged configuration, every key
    assert run.overrides == OVERRIDES and run.pacing == "lockstep" and run.max_frames == 400
    assert run.composition == "turbulence_source+wfs_camera, controller+asm"
    assert run.seed == config.seed and run.profile == config.controller.profile
    for name in ("kl_basis", "interaction"):               # the entries the nodes loaded are the ones named
        assert (cache / run.calibration[name]).is_file(), (run.calibration, sorted(p.name for p in cache.iterdir()))
    assert run.software["soul_ao"]
    p = run.parameters
    assert {f"/soul/{n}" for n in LOOP_NODES} <= set(p), sorted(p)
    assert p["/soul/turbulence_source"]["seeing_arcsec"] == pytest.approx(1.1)
    assert p["/soul/wfs_camera"]["magnitude_r"] == pytest.approx(9.5)
    assert p["/soul/asm"]["force_limit_n"] == pytest.approx(config.asm.force_limit_n)
    assert p["/soul/controller"]["profile"] == config.controller.profile
    assert len(p["/soul/controller"]["gain"]) == config.controller.n_controlled
    assert all(p[f"/soul/{n}"]["overrides"] == OVERRIDES for n in LOOP_NODES)
    # the same record as an MCAP metadata record, and checkpoints written during the run
    names = []
    for f in sorted(graph_bag.glob("*.mcap")):
        with open(f, "rb") as stream:
            for record in make_reader(stream).iter_metadata():
                names.append(record.name)
                if record.name == RUN_KEY:
                    assert load_config(None, [yaml.safe_load(record.metadata["run"])["configuration"]]) == config
    assert RUN_KEY in names and CHECKPOINT_RECORD in names, names
    assert_doctor_clean(graph_bag)                    # the checkpoints mid-file are valid MCAP (pymcap-cli)


def test_analyze_optimize_info_take_the_run_from_the_bag(graph_bag, capsys) -> None:
    from soul_ao.cli import main as cli

    assert cli(["analyze", str(graph_bag)]) == 0
    out = capsys.readouterr().out
    assert "frame rate 250 Hz" in out, out
    assert "rate, delay, band, seeing, magnitude, profile, force limit from the bag" in out, out
    assert 'seeing 1.1"' in out or "seeing 1.1" in out, out
    assert cli(["analyze", str(graph_bag), "--set", "loop.frame_rate_hz=500"]) == 0
    out = capsys.readouterr().out
    assert "frame rate 500 Hz" in out and "--set loop.frame_rate_hz=500 over it changes loop.frame_rate_hz 250.0 -> 500.0" in out, out
    assert cli(["bag", "info", str(graph_bag)]) == 0
    out = capsys.readouterr().out
    assert "run:" in out and "loop 250.0 Hz" in out and "composition turbulence_source+wfs_camera, controller+asm" in out, out


def test_sigkilled_recorder_checkpoint_restored_by_repair(tmp_path, cache, capsys) -> None:
    from soul_ao.bag.repair import repair_bag
    from soul_ao.bag.run_info import CHECKPOINT_KEY, RUN_KEY, read_run
    from soul_ao.nodes.recorder import REPORT_KEY

    bag = tmp_path / "killed"
    with _graph(bag, cache, 20000) as loop:
        deadline = time.monotonic() + 60
        answered_at = None                        # checkpoints when every loop node's parameters were in one
        data = b""
        while time.monotonic() < deadline:        # then two periodic checkpoints more, the loop running
            data = b"".join(f.read_bytes() for f in sorted(bag.glob("*.mcap")))
            count = data.count(b"soul_ao.checkpoint")
            if answered_at is None and all(f"/soul/{n}:".encode() in data for n in LOOP_NODES):
                answered_at = count
            if answered_at is not None and count >= answered_at + 2:
                break
            time.sleep(0.2)
        report = loop.report()
        loop.kill("recorder", signal.SIGKILL)
        loop.stop()
    assert answered_at is not None and count >= answered_at + 2, f"no checkpoints in 60 s:\n{report}"
    assert not (bag / "metadata.yaml").exists()                       # killed: it never finished the bag
    from soul_ao.cli import main as cli

    assert cli(["bag", "info", str(bag)]) == 2
    assert "run: not readable in a damaged bag" in capsys.readouterr().out
    repair_bag(bag)
    assert_doctor_clean(bag)
    custom = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["custom_data"]
    assert {RUN_KEY, REPORT_KEY, CHECKPOINT_KEY} <= set(custom), sorted(custom)
    run = read_run(bag)
    assert run is not None and run.checkpoint
    assert {f"/soul/{n}" for n in LOOP_NODES} <= set(run.parameters), sorted(run.parameters)
    assert run.configuration["loop"]["frame_rate_hz"] == 250.0
    rows = {r["topic"]: r for r in yaml.safe_load(custom[REPORT_KEY])}
    assert rows["/soul/modal_command"]["recorded"] > 0, rows["/soul/modal_command"]
    assert cli(["bag", "info", str(bag)]) == 0                          # the repaired bag shows its run
    out = capsys.readouterr().out
    assert "loop 250.0 Hz" in out and "restored from the recorder's last checkpoint" in out, out


def test_a_composed_recorder_writes_the_run_record_too(tmp_path, cache) -> None:
    """The recorder in the turbulence source's process (``LoopGraph(recorder_composed=True)``) asks the nodes
    as a recorder of its own does."""
    from soul_ao.bag.run_info import read_run

    bag = tmp_path / "composed"
    with graph.LoopGraph(overrides=OVERRIDES, pacing="lockstep", domain_id=domain(), max_frames=200,
                         with_recorder=True, recorder_composed=True, composed=COMPOSED,
                         env={"SOUL_AO_CACHE": str(cache)}, node_parameters={"recorder": {"output": str(bag)}}) as loop:
        finished = loop.wait(90)
        report = loop.report()
    assert finished and (bag / "metadata.yaml").exists(), report
    run = read_run(bag)
    assert run is not None and {f"/soul/{n}" for n in LOOP_NODES} <= set(run.parameters), (run, report)
    assert run.composition == "turbulence_source+wfs_camera+recorder, controller+asm", run.composition
