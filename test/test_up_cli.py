"""``soul-ao up`` and ``soul-ao param`` as a user runs them: real processes, own ROS_DOMAIN_ID."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

from soul_ao.config import load_config  # noqa: E402
from soul_ao.nodes.ros_env import ros_environment  # noqa: E402
from soul_ao.system import SoulSystem  # noqa: E402
from graph_support import NAMESPACE, domain  # noqa: E402
from test_nodes_graph import SMALL  # noqa: E402  (the small system of the graph tests)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = tmp_path_factory.mktemp("up-calibration")
    old = os.environ.get("SOUL_AO_CACHE")
    os.environ["SOUL_AO_CACHE"] = str(cache)
    try:
        SoulSystem.build(load_config(None, SMALL))
    finally:
        if old is None:
            os.environ.pop("SOUL_AO_CACHE")
        else:
            os.environ["SOUL_AO_CACHE"] = old
    return {**ros_environment(domain()), "SOUL_AO_CACHE": str(cache)}


def soul_ao(*args: str) -> list[str]:
    return [sys.executable, "-m", "soul_ao.cli", *args]


def overrides() -> list[str]:
    return [arg for o in SMALL for arg in ("--set", o)]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


# (two composed processes with --record: the recorder joins the turbulence source's process)
@pytest.mark.parametrize("compose, processes, record", [("none", 4, ()), ("two", 2, ("--record",))])
def test_up_runs_n_frames_and_leaves_nothing_running(env, tmp_path, compose, processes, record):
    """Composed too: up's finish check counts the loop nodes a composed process hosts (it once
    compared node names with ``turbulence_source+wfs_camera`` and printed the last frame forever,
    the recorder kept running and the bag had no metadata.yaml)."""
    with running_up(env, tmp_path, "--frames", "300", "--compose", compose, *record) as up:
        try:
            out, err = up.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            up.send_signal(signal.SIGINT)
            out, err = up.communicate(timeout=60)
            pytest.fail(f"up --compose {compose} --frames 300 did not exit by itself within 120 s:\n{out[-2000:]}")
    assert up.returncode == 0, out + err
    assert "done: 300 frames" in out
    assert "calibration: interaction loaded from the cache" in err          # built by the fixture
    assert "not in the cache" not in err
    pids = [int(p) for p in re.findall(r"\(pid (\d+)\)", err)]
    assert len(pids) == processes and not any(alive(p) for p in pids)
    if record:
        assert len(list((tmp_path / "bags").glob("soul_*/metadata.yaml"))) == 1, out


def test_up_records_to_the_bag_it_names_without_the_excluded_topics_and_says_what_a_frame_costs(env, tmp_path):
    """-o BAG, --exclude: the path and the size are said before the run, the bag holds what was asked
    (the loop does not wait for a reader of a topic left out), and the size said is the bag's."""
    from soul_ao.bag.reader import open_bag

    with running_up(env, tmp_path, "--frames", "300", "-o", "run1", "--exclude", "turbulence_opd$") as up:
        out, err = up.communicate(timeout=120)
    assert up.returncode == 0, out + err
    said = re.search(r"^recording to run1: about (\d+) kB a frame, \d+ MB per second at 1000 Hz; largest: ", out, re.M)
    assert said, out
    assert "done: 300 frames" in out and re.search(r"^bag: run1 \([0-9.]+ MB\)$", out, re.M), out
    topics = set(open_bag(tmp_path / "run1").topics)
    assert f"{NAMESPACE}/turbulence_opd" not in topics and f"{NAMESPACE}/turbulence_modes" in topics, topics
    assert f"{NAMESPACE}/strehl" in topics and f"{NAMESPACE}/mirror_opd" in topics, topics
    size = sum(f.stat().st_size for f in (tmp_path / "run1").glob("*.mcap"))
    assert abs(int(said.group(1)) * 1e3 - size / 300) <= 0.15 * size / 300 + 500, (said.group(0), size / 300)


def test_up_without_a_node_runs_the_loop_with_ones_own_node_in_its_place(env, tmp_path, monkeypatch):
    """--without controller: up says how to start a replacement; examples/modal_integrator.py started
    so closes the loop, and up finishes its --frames."""
    from soul_ao.commands.calibrate import export_calibration

    monkeypatch.setenv("SOUL_AO_CACHE", env["SOUL_AO_CACHE"])
    export = tmp_path / "export"
    export_calibration(SoulSystem.build(load_config(None, SMALL)), export)
    repo = Path(__file__).resolve().parents[1]
    mine_env = {**env, "PYTHONPATH": os.pathsep.join([str(repo / "examples"), str(repo)])}
    with running_up(env, tmp_path, "--frames", "150", "--without", "controller") as up:
        said = read_until(up.stdout, r"^left out: controller", 90)[-1]
        ros_args = re.search(r"python -m YOUR_MODULE (--ros-args .*)$", said.rstrip()).group(1).split()
        mine = subprocess.Popen([sys.executable, "-m", "modal_integrator", *ros_args, "-p", f"calibration_dir:={export}"],
                                env=mine_env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)
        try:
            out, err = up.communicate(timeout=120)
        finally:
            if mine.poll() is None:
                os.killpg(mine.pid, signal.SIGINT)
            mine_log, _ = mine.communicate(timeout=30)
    assert up.returncode == 0 and "done: 150 frames" in out, out + err + mine_log
    last_sr = float(re.search(r"^  last residual [0-9.]+ nm, SR\(H\) ([0-9.]+)$", out, re.M).group(1))
    assert last_sr > 0.5, out                         # the replacement closed the loop
    pids = [int(p) for p in re.findall(r"\(pid (\d+)\)", err)]
    assert len(pids) == 3 and not any(alive(p) for p in pids)


def test_recording_options_without_recording_and_an_existing_bag_are_refused(env, tmp_path):
    (tmp_path / "taken").mkdir()
    for args, message in ((("--exclude", "slopes"), "--exclude: only with --record (or -o BAG)"),
                          (("--record", "--include", "("), "--include '(': not a regular expression"),
                          (("-o", "taken"), "bag taken already exists; refusing to overwrite it"),
                          (("--set", "safety.trip_frames=0"), "safety.trip_frames: must be >= 1")):
        done = subprocess.run(soul_ao("up", *args, *overrides()), env=env, cwd=tmp_path, capture_output=True,
                              text=True, timeout=60)
        assert done.returncode == 2 and message in done.stderr, (args, done.stderr)
        assert "Traceback" not in done.stderr and "calibration" not in done.stderr    # refused before the build


def read_until(stream, pattern: str, timeout_s: float) -> list[str]:
    """Lines of ``stream`` up to the first that matches ``pattern`` (AssertionError after ``timeout_s``)."""
    lines: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = stream.readline()
        if not line:
            break
        lines.append(line)
        if re.search(pattern, line):
            return lines
    raise AssertionError(f"no line matching {pattern!r} within {timeout_s} s in:\n{''.join(lines)}")


def param(env, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(soul_ao("param", "--namespace", NAMESPACE, *args), env=env, capture_output=True, text=True,
                          timeout=timeout)


@contextlib.contextmanager
def running_up(env, cwd, *args: str) -> Iterator[subprocess.Popen]:
    """``soul-ao up ARGS`` running; SIGTERMed at the end should the test not have stopped it."""
    up = subprocess.Popen(soul_ao("up", "--namespace", NAMESPACE, "--period", "0.5", *args, *overrides()), env=env,
                          cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        yield up
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGTERM)
            up.communicate(timeout=60)


def interrupt(up: subprocess.Popen, timeout_s: float) -> tuple[str, str]:
    """Ctrl-C: SIGINT ``up``; what it printed once it has left, stdout and stderr."""
    up.send_signal(signal.SIGINT)
    return up.communicate(timeout=timeout_s)


def test_param_through_up_names_unknown_and_mistyped_parameters_and_up_prints_each_event_and_a_summary_on_sigint(
        env, tmp_path):
    with running_up(env, tmp_path) as up:
        header = read_until(up.stdout, r"^frame\s+\d+\s+\d+ frames/s", 90)
        assert header[0].startswith("soul-ao up: profile commissioning (gain 0.4, 120 modes controlled of 150)")
        if not any(f"{NAMESPACE}/controller: started" in line for line in header):    # events and status race
            header += read_until(up.stdout, f"{NAMESPACE}/controller: started", 10)
        # unknown parameter: named, the node's parameters listed, exit 2 (get and set)
        for args in (("get", "controller", "nosuch"), ("set", "controller", "nosuch", "1"),
                     ("--direct", "get", "controller", "nosuch")):
            got = param(env, *args)
            assert got.returncode == 2, (args, got.stdout, got.stderr)
            assert f"node {NAMESPACE}/controller has no parameter 'nosuch'" in got.stderr
            assert re.search(r"its parameters are: .*\bgain_scale\b.*\bloop_closed\b", got.stderr), got.stderr
            assert "Traceback" not in got.stderr
        # wrong type: said in words, exit 2, nothing sent
        got = param(env, "set", "controller", "gain_scale", "abc")
        assert got.returncode == 2 and (f"parameter 'gain_scale' of node {NAMESPACE}/controller takes a floating-point "
                                        "number (double); got 'abc' (a string)") in got.stderr, got.stderr
        # nan is a number for a double parameter: the node's own check refuses it (exit 1, its reason)
        got = param(env, "set", "controller", "gain_scale", "nan")
        assert got.returncode == 1 and "gain_scale" in got.stderr and "Wrong parameter type" not in got.stderr
        refused = param(env, "set", "controller", "gain_scale", "-1.0")
        assert refused.returncode == 1 and "gain_scale" in refused.stdout + refused.stderr
        accepted = param(env, "--timing", "set", "controller", "gain_scale", "0.5")
        assert accepted.returncode == 0, accepted.stdout + accepted.stderr
        assert "through soul-ao up's gateway" in accepted.stderr
        got = param(env, "get", "controller", "gain_scale")
        assert got.returncode == 0 and "0.5" in got.stdout, got.stdout + got.stderr
        # the change is printed by up as it takes effect: node, frame, what changed
        [line] = [x for x in read_until(up.stdout, r"parameters took effect", 30) if "took effect" in x]
        assert re.match(rf"frame\s+\d+\s+{NAMESPACE}/controller: parameters took effect: gain_scale = 0\.5$",
                        line.rstrip())
        # one value for a per-mode parameter: every mode (it was refused for not being 120 values)
        every = param(env, "set", "controller", "gain", "0.3")
        assert every.returncode == 0 and "0.3 for each of its 120 values" in every.stdout, every.stdout + every.stderr
        got = param(env, "get", "controller", "gain")
        assert got.returncode == 0 and got.stdout.strip() == f"gain: {[0.3] * 120}", got.stdout
        # list: every parameter the node has, sorted, its live ones among them
        from soul_ao.nodes.controller import ControllerNode
        listed = param(env, "list", "controller")
        names = listed.stdout.split()
        assert listed.returncode == 0 and names == sorted(names), listed.stdout + listed.stderr
        assert set(ControllerNode.LIVE_PARAMETERS) <= set(names), names
        # load (ros2 param dump format): a file with one refused value is refused as a whole, nothing
        # applied; a good one is applied (and printed by up as one more parameters event)
        bad_file, good_file = tmp_path / "bad.yaml", tmp_path / "good.yaml"
        bad_file.write_text(f"{NAMESPACE}/controller:\n  ros__parameters:\n    gain_scale: 0.8\n"
                            "    forgetting_factor: 1.5\n")
        good_file.write_text("controller:\n  ros__parameters:\n    gain_scale: 0.8\n")
        refused = param(env, "load", "controller", str(bad_file))
        assert refused.returncode == 1 and "forgetting_factor: REFUSED" in refused.stderr, refused.stderr
        assert param(env, "get", "controller", "gain_scale").stdout.strip() == "gain_scale: 0.5"
        loaded = param(env, "load", "controller", str(good_file))
        assert loaded.returncode == 0 and "set gain_scale: accepted" in loaded.stdout, loaded.stdout + loaded.stderr
        assert param(env, "get", "controller", "gain_scale").stdout.strip() == "gain_scale: 0.8"
        # a misspelt node: refused before the timeout, with the nodes there are and the likely one
        for direct in ((), ("--direct",)):
            t0 = time.monotonic()
            typo = param(env, *direct, "--timeout", "30", "set", "controler", "gain_scale", "0.5")
            assert typo.returncode == 2 and time.monotonic() - t0 < 30, (direct, typo.stderr)
            assert f"did you mean {NAMESPACE}/controller?" in typo.stderr, (direct, typo.stderr)
            assert re.search(rf"nodes with parameters seen: .*{NAMESPACE}/asm, .*{NAMESPACE}/wfs_camera", typo.stderr)
        out, err = interrupt(up, 60)
    assert up.returncode == 0, err
    assert re.search(r"^stopped by SIGINT: \d+ frames in [0-9.]+ s since start", out, re.M), out
    assert re.search(r"^  missed \d+, late \d+, behind \d+ frames \(paced\)", out, re.M), out
    assert re.search(r"^  events: parameters x3, started x4$", out, re.M), out
    assert err.count("waiting for the first frame") <= 1
    pids = [int(p) for p in re.findall(r"\(pid (\d+)\)", err)]
    assert len(pids) == 4 and not any(alive(p) for p in pids)


@pytest.mark.parametrize("compose", ["none", "two"])
def test_sigint_while_recording_prints_the_summary_and_the_recorders_report(env, tmp_path, compose):
    """Also composed (frames handed over in process): nothing lost at Ctrl-C."""
    with running_up(env, tmp_path, "--record", "--compose", compose) as up:
        read_until(up.stdout, r"^frame\s+\d+\s+\d+ frames/s", 90)
        read_until(up.stdout, r"^frame\s+\d+\s+\d+ frames/s", 30)           # a second status line: frames recorded
        out, err = interrupt(up, 90)
    assert up.returncode == 0, err
    assert re.search(r"^stopped by SIGINT: \d+ frames in [0-9.]+ s since start", out, re.M), out
    report = out[out.index("\nrecorder:\n"):]
    assert re.search(r"^topic\s+recorded\s+frames\s+published\s+missing", report, re.M), report
    assert re.search(rf"^{NAMESPACE}/strehl\s+[1-9]\d*\s", report, re.M), report
    assert len(list((tmp_path / "bags").glob("soul_*/metadata.yaml"))) == 1
    # nothing lost at Ctrl-C: the WFS's last partial telemetry batch reached the bag, frame for frame
    frames = {m.group(1): int(m.group(2)) for m in re.finditer(rf"^{NAMESPACE}/(\w+)\s+\d+\s+(\d+)\s", report, re.M)}
    assert frames["strehl"] == frames["residual_modes"] == frames["slopes"], frames
    # the summary counts the frames the loop ran until it stopped, as many as the bag holds (it once
    # took the monitor's last status frame before stopping the nodes: "2100 frames" for 2636 recorded)
    summary = int(re.search(r"^stopped by SIGINT: (\d+) frames", out, re.M).group(1))
    assert summary == frames["strehl"], (summary, frames)


def test_gateway_answers_and_a_second_one_in_the_same_domain_keeps_its_socket(tmp_path):
    from soul_ao.commands.param import run_request
    from soul_ao.nodes.param_gateway import ParamGateway, ask_gateway, gateway_path

    d = domain()
    assert ask_gateway({"action": "list", "node": "controller"}, domain_id=d) is None      # none yet: go direct
    first = ParamGateway(run_request, domain_id=d)
    second = ParamGateway(run_request, domain_id=d)          # replaces the socket of the first
    try:
        first.close()
        assert gateway_path(domain_id=d).exists()            # the first did not remove the second's
        answer = ask_gateway({"action": "get", "node": "nosuch", "names": ["x"], "timeout": 0.2}, domain_id=d)
        assert answer["rc"] == 2 and "parameter service /soul/nosuch/get_parameters not available" in answer["err"]
    finally:
        second.close()
    assert not gateway_path(domain_id=d).exists()
    assert ask_gateway({"action": "list", "node": "controller"}, domain_id=d) is None


def test_direct_call_to_a_missing_node_names_its_service_in_time_and_leaves_no_participant():
    """Without a gateway the client starts another participant every RETRY_S while the node is not
    seen (a Fast DDS start-up race can drop the nodes' answers); all of them go at close()."""
    from soul_ao.errors import ParameterError
    from soul_ao.nodes.param_client import MAX_PARTICIPANTS, ParamClient, Participant

    def threads() -> int:
        return len(os.listdir("/proc/self/task"))

    d = domain()
    Participant("warm_up", d).close()            # the middleware's per-process threads start with the first
    before = threads()
    client = ParamClient("nosuch", domain_id=d, timeout_s=1.0)
    try:
        t0 = time.monotonic()
        with pytest.raises(ParameterError, match=r"node /soul/nosuch: parameter service "
                                                 r"/soul/nosuch/get_parameters not available within 1 s"):
            client.get(["x"])
        waited = time.monotonic() - t0
        assert 1 < len(client._tried) <= MAX_PARTICIPANTS               # it did try again, within the bound
        during = threads()
    finally:
        client.close()
    # it gave up on its own timeout, not before (a loaded machine makes it later, never earlier); the
    # time it takes beyond that is the participants' start, no timed claim (the call returned)
    assert waited >= 1.0, waited
    assert during > before + len(client._tried)                            # each participant runs threads...
    deadline = time.monotonic() + 5
    while threads() > before and time.monotonic() < deadline:              # ...and they all end
        time.sleep(0.05)
    assert threads() <= before, (before, during, threads())
