"""The live view of a running lock-step graph, seen by an independent Foxglove WebSocket client.

Real processes: the four loop nodes and ``live_view`` (LoopGraph, own ROS domain and namespace), a
LoopMonitor in this process (what the loop published, frame by frame), and the client of
``foxglove_client.py`` (the protocol spoken directly, messages decoded by rosbags and protobuf).
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from graph_support import calibration_cache, domain
from soul_ao.nodes.ros_env import ros_environment

graph = pytest.importorskip("soul_ao.nodes.graph")
pytest.importorskip("foxglove")
pytest.importorskip("websockets")
pytest.importorskip("google.protobuf")
from foxglove_client import FoxgloveClient, decode_cdr, decode_protobuf  # noqa: E402

OVERRIDES = ["wfs.n_subapertures=10", "modes.n_modes=60", "controller.n_controlled=50", "wfs.model=fast"]
N_MODES, N_PIXELS, N_ACTUATORS, IMAGE_EVERY = 60, 20, 672, 10
RATE_HZ = 10.0
START_TIMEOUT_S = 60


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """(graph, monitor, client, namespace, domain) of a lock-step graph running until the module ends."""
    domain_id = domain()
    ns = f"/live{os.getpid()}"
    with calibration_cache(tmp_path_factory.mktemp("calibration"), OVERRIDES) as env:
        # (the monitor counts as an observer: frame 0 waits for it, for it to have every frame; the
        # writers keep only the last 100 frames for a reader that matches late)
        loop = graph.LoopGraph(overrides=OVERRIDES, pacing="lockstep", domain_id=domain_id, namespace=ns, env=env,
                               observers=1)
        loop.add_node("live_view", parameters={"port": 0, "rate_hz": RATE_HZ})
        with graph.LoopMonitor(["strehl", "residual_modes", "mirror_opd", "turbulence_modes", "actuator_forces"],
                               namespace=ns,
                               domain_id=domain_id) as monitor, \
                loop:
            port = None
            deadline = time.monotonic() + START_TIMEOUT_S
            while port is None and time.monotonic() < deadline and not loop.poll():
                match = re.search(r"serving ws://[\d.]+:(\d+)", loop.log("live_view"))
                port = int(match.group(1)) if match else None
                time.sleep(0.1)
            assert port, f"live_view did not start: {loop.poll()}\n{loop.log('live_view')[-2000:]}"
            with FoxgloveClient(f"ws://127.0.0.1:{port}") as client:
                client.port = port
                yield loop, monitor, client, ns, domain_id


def _frames(client, topic, decode):
    channel = client.channels[topic]
    return [decode(channel, payload) for _, payload in client.messages.get(topic, [])]


def test_three_topics_arrive_decimated_with_the_loop_s_frames(live):
    loop, monitor, client, ns, _ = live
    wanted = [f"{ns}/strehl", f"{ns}/residual_modes", f"{ns}/mirror_opd/image", f"{ns}/actuator_forces/histogram"]
    assert client.wait(lambda: set(wanted) <= set(client.channels), START_TIMEOUT_S), sorted(client.channels)
    assert client.server_info and "parameters" in client.server_info["capabilities"]
    client.subscribe(wanted)
    t0 = time.monotonic()
    # the three topics of the issue; the force histogram is checked below on what came (a clean-clone
    # CI run once got none of it in 30 s while the others flowed: cause not found yet, see docs/live_view.md)
    three = wanted[:3]
    assert client.wait(lambda: all(len(client.messages.get(t, [])) >= 8 for t in three), 30), \
        {t: len(client.messages.get(t, [])) for t in wanted}
    elapsed = time.monotonic() - t0

    strehl = _frames(client, f"{ns}/strehl", decode_cdr)
    residual = _frames(client, f"{ns}/residual_modes", decode_cdr)
    images = _frames(client, f"{ns}/mirror_opd/image", decode_protobuf)
    for msgs, size in ((strehl, 2), (residual, N_MODES)):
        dims = [[(d.label, d.size) for d in m.layout.dim] for m in msgs]
        assert all(len(d) == 2 and d[0][1] == 1 and d[1][1] == size and m.data.size == size
                   for d, m in zip(dims, msgs)), dims[:3]
    frames = {name: [int(m.layout.dim[0].label.removeprefix("frame=")) for m in msgs]
              for name, msgs in (("strehl", strehl), ("residual_modes", residual))}
    frames["image"] = [int(m.frame_id.removeprefix("frame=")) for m in images]
    for name, ks in frames.items():                              # newest first? no: in order, never twice
        assert ks == sorted(set(ks)), (name, ks)
    assert all(k % IMAGE_EVERY == 0 for k in frames["image"]), frames["image"]
    # Decimated: at most rate_hz messages a second per topic, while the loop ran many more frames.
    for topic in wanted:
        assert len(client.messages.get(topic, [])) <= RATE_HZ * (elapsed + 1.0) + 2, (topic, len(client.messages[topic]))
    assert frames["strehl"][-1] - frames["strehl"][0] > 3 * len(strehl), frames["strehl"]

    # The values are the loop's own, frame for frame (the monitor took every frame the loop published).
    last = max(frames["strehl"][-1], frames["residual_modes"][-1], frames["image"][-1])
    assert monitor.wait_for("strehl", last + 1, 30) and monitor.wait_for("mirror_opd", last // IMAGE_EVERY, 30)
    for m, k in zip(strehl, frames["strehl"]):
        assert np.array_equal(m.data, monitor.values["strehl"][k]) and 0 < m.data[0] <= 1
    for m, k in zip(residual, frames["residual_modes"]):
        assert np.array_equal(m.data, monitor.values["residual_modes"][k])
    for m, k in zip(images, frames["image"]):
        opd = monitor.values["mirror_opd"][k]
        assert (m.width, m.height, m.step, m.encoding) == (N_PIXELS, N_PIXELS, N_PIXELS, "mono8")
        expected = np.rint((opd - opd.min()) * (255.0 / (opd.max() - opd.min()))).astype(np.uint8)
        assert np.array_equal(np.frombuffer(m.data, np.uint8).reshape(N_PIXELS, N_PIXELS), expected)

    # The force histogram: at least one (it once was checked on whatever came, none included), each
    # the loop's own forces of its frame counted over the ASM's limit, as the monitor received them.
    import json
    from soul_ao.live_messages import force_histogram

    topic = f"{ns}/actuator_forces/histogram"
    assert client.wait(lambda: client.messages.get(topic), 30), {t: len(client.messages.get(t, [])) for t in wanted}
    histograms = [json.loads(payload) for _, payload in client.messages[topic]]
    assert monitor.wait_for("actuator_forces", max(h["frame"] for h in histograms) + 1, 30)
    for h in histograms:
        expected = force_histogram(monitor.values["actuator_forces"][h["frame"]], 1.0, 41)
        assert {k: h[k] for k in expected} == expected, h["frame"]
        assert sum(h["actuators"]) == N_ACTUATORS


def test_parameters_set_through_the_live_view_reach_the_node_and_a_bad_one_is_refused(live):
    from soul_ao.nodes.param_client import ParamClient

    loop, _, client, ns, domain_id = live
    name = f"{ns}/controller.gain_scale"
    assert client.wait(lambda: f"{ns}/loop_events" in client.channels, START_TIMEOUT_S)
    client.subscribe([f"{ns}/loop_events"])
    listed = client.get_parameters([])
    assert listed[name] == 1.0 and f"{ns}/asm.force_limit_n" in listed and f"{ns}/wfs_camera.magnitude_r" in listed

    assert client.set_parameters({name: 0.5}) == {name: 0.5}
    with ParamClient(f"{ns}/controller", domain_id=domain_id) as direct:          # the node itself says so
        assert direct.get(["gain_scale"]) == {"gain_scale": 0.5}

    def took_effect():
        import json
        events = [json.loads(p) for _, p in client.messages.get(f"{ns}/loop_events", [])]
        return any(e.get("event") == "parameters" and e.get("changes") == {"gain_scale": 0.5} for e in events)
    assert client.wait(took_effect, 30), "no 'parameters' event for gain_scale = 0.5 on loop_events"

    n_status = len(client.statuses)
    assert client.set_parameters({name: -1.0}) == {name: 0.5}                   # refused: unchanged
    refusals = [s for s in client.statuses[n_status:] if s["level"] == 2]
    assert refusals and "gain_scale" in refusals[0]["message"] and "must be finite and >= 0" in refusals[0]["message"], \
        client.statuses[n_status:]
    n_status = len(client.statuses)
    client.set_parameters({f"{ns}/controller.no_such_gain": 1.0})
    assert any("has no parameter 'no_such_gain'" in s["message"] for s in client.statuses[n_status:]), \
        client.statuses[n_status:]
    # A change made elsewhere (soul-ao param's client) reaches a client subscribed to the parameter.
    import json
    client.ws.send(json.dumps({"op": "subscribeParameterUpdates", "parameterNames": [name]}))
    client.pump(0.5)
    with ParamClient(f"{ns}/controller", domain_id=domain_id) as direct:
        assert direct.get(["gain_scale"]) == {"gain_scale": 0.5}
        assert direct.set({"gain_scale": 0.25}) == [("gain_scale", True, "")]
    assert client.wait(lambda: any(p["name"] == name and p.get("value") == 0.25
                                   for p in client.parameter_updates), 30), client.parameter_updates
    assert not loop.poll(), loop.poll()


def _run_live_view(*args: str, timeout_s: float = 60) -> subprocess.CompletedProcess:
    env = {**ros_environment(domain()), "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "soul_ao.nodes.live_view", *args, "--ros-args", "-r",
                           f"__ns:=/live_err{os.getpid()}"], env=env, capture_output=True, text=True, timeout=timeout_s)


def test_impossible_rate_and_a_taken_port_fail_in_one_line():
    r = _run_live_view("--rate", "0")
    assert r.returncode == 2 and "rate_hz must be in (0, 200]" in r.stderr and "Traceback" not in r.stderr, r.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        r = _run_live_view("--port", str(taken.getsockname()[1]))
    assert r.returncode == 2 and "cannot serve on 127.0.0.1:" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_up_view_serves_the_loop_and_stops_with_it(tmp_path):
    import signal

    from foxglove_client import FoxgloveClient as Client

    with calibration_cache(tmp_path / "calibration", OVERRIDES) as cache:
        env = {**ros_environment(domain()), **cache}
        cmd = [sys.executable, "-m", "soul_ao.cli", "up", "--view", "--view-port", "0", "--view-rate", "5",
               "--namespace", f"/live_up{os.getpid()}", *[a for o in OVERRIDES for a in ("--set", o)]]
        bad = subprocess.run([*cmd, "--view-rate", "0"], env=env, capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and bad.stderr.strip().splitlines() == [
            "soul-ao up: error: --view: live_view: rate_hz must be in (0, 200] Hz (a screen's rate), got 0.0"], bad.stderr
        with socket.socket() as taken:                       # a taken port: refused before any node starts
            taken.bind(("127.0.0.1", 0))
            taken.listen(1)
            bad = subprocess.run([*cmd, "--view-port", str(taken.getsockname()[1])], env=env, capture_output=True,
                                 text=True, timeout=60)
        assert bad.returncode == 2 and "another live view?" in bad.stderr and "(pid" not in bad.stderr, bad.stderr
        up = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              start_new_session=True)
        try:
            address, lines, deadline = None, [], time.monotonic() + START_TIMEOUT_S
            while address is None and time.monotonic() < deadline:
                line = up.stdout.readline()
                if not line:
                    break
                lines.append(line)
                match = re.search(r"^live view: (ws://\S+)", line)
                address = match.group(1) if match else None
            assert address, "".join(lines)
            with Client(address) as client:
                topic = f"/live_up{os.getpid()}/strehl"
                assert client.wait(lambda: topic in client.channels, START_TIMEOUT_S), sorted(client.channels)
                client.subscribe([topic])
                assert client.wait(lambda: len(client.messages.get(topic, [])) >= 2, 30)
            up.send_signal(signal.SIGINT)
            out, err = up.communicate(timeout=60)
        finally:
            if up.poll() is None:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait(10)
    assert up.returncode == 0, err[-2000:]
    pids = [int(p) for p in re.findall(r"\(pid (\d+)\)", err)]
    assert len(pids) == 5 and "live_view (pid" in err, err[-2000:]
    for pid in pids:                                     # nothing left running
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


NODE_CLIENT = Path(__file__).resolve().parent / "node"


@pytest.mark.skipif(shutil.which("node") is None or not (NODE_CLIENT / "node_modules" / "@foxglove" / "ws-protocol").is_dir(),
                    reason="Foxglove's JS client is not installed: node, then `cd test/node && npm ci`")
def test_foxglove_s_own_client_library_reads_and_sets_through_the_live_view(live):
    """@foxglove/ws-protocol (the Foxglove app's protocol library) and @foxglove/rosmsg2-serialization."""
    import json

    loop, _, client, ns, _ = live
    port = client.port                  # (the module's client may be gone: it stopped reading, the server dropped it)
    done = subprocess.run(["node", str(NODE_CLIENT / "foxglove_check.mjs"), f"ws://127.0.0.1:{port}", ns, "8"],
                          cwd=NODE_CLIENT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert "error" not in out and "parameters" in out["serverInfo"]["capabilities"], out.get("error")
    for topic, size in ((f"{ns}/strehl", 2), (f"{ns}/residual_modes", N_MODES)):
        frames = out["frames"].get(topic, [])
        assert len(frames) >= 3, (topic, len(frames))
        assert all(f["dims"][0][0].startswith("frame=") and f["dims"][0][1] == 1 and f["dims"][1][1] == size
                   and f["n"] == size for f in frames), frames[:2]
        ks = [int(f["dims"][0][0].removeprefix("frame=")) for f in frames]
        assert ks == sorted(set(ks)), ks
    name = f"{ns}/wfs_camera.magnitude_r"
    assert out["parameters"]["all"][name] == 9.0 and out["parameters"]["good"] == {name: 9.5}
    assert out["parameters"]["bad"] == {name: 9.5}, out["parameters"]                  # refused: unchanged
    assert any(s["level"] == 2 and "magnitude_r must be in [-5, 25] mag" in s["message"] for s in out["statuses"]), \
        out["statuses"]
