"""The graph's interface as a contract (docs/interface.md): what a user who brings their own node relies on.

- ``soul-ao calibrate --export``: the exported B and M give the built-in controller's command;
- every node executable answers ``--help`` with its parameters, topics and defaults, without ROS;
- a node started plainly sits in ``/soul`` (a remap still wins), publishes what its help says, and
  its ``loop_diagnostics`` reach a subscriber built with the loop topics' QoS;
- one seed gives the same bits however a node is started (BLAS threads);
- examples/: a third-party modal integrator in place of ``controller`` gives the built-in
  integrator's residual and SR in lock-step; the foreign telemetry reader's summary is right;
- docs/interface.md: its signs hold in the loop, it names every topic and parameter, its QoS
  table is the code's, and the examples import nothing of soul_ao.

Small configuration (20x20 sub-apertures, 150 modes, 120 controlled, fast WFS); every ROS test has
its own ROS_DOMAIN_ID and namespace; every process is killed by its process group.
"""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from soul_ao.commands.calibrate import export_calibration
from soul_ao.config import load_config
from soul_ao.system import SoulSystem, make_controller
from graph_support import calibration_fixture, domain

REPO = Path(__file__).resolve().parents[1]
SMALL = ("wfs.n_subapertures=20", "wfs.pupil_separation_subap=24", "wfs.detector_pixels=60",
         "modes.n_modes=150", "controller.n_controlled=120", "wfs.model=fast")
INTEGRATOR = (*SMALL, "controller.profile=integrator")
NODES = ("turbulence_source", "wfs_camera", "controller", "asm")
BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "SOUL_AO_BLAS_THREADS")
cache_env = calibration_fixture("interface-calibration", INTEGRATOR)


@pytest.fixture(scope="module")
def export(cache_env, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    export_calibration(SoulSystem.build(load_config(None, INTEGRATOR)), out)
    return out


def overrides_parameter(overrides) -> str:
    return "overrides:=[" + ",".join(f"'{o}'" for o in overrides) + "]"


def node_env(cache_env, domain_id: int, *, blas: bool = False) -> dict[str, str]:
    """What a user's shell gives a hand-started node: no BLAS variable unless ``blas``."""
    from soul_ao.nodes.ros_env import ros_environment
    env = {k: v for k, v in ros_environment(domain_id).items() if k not in BLAS_VARS}
    if blas:
        env["OPENBLAS_NUM_THREADS"] = "1"
    return {**env, **cache_env}


def stop(proc: subprocess.Popen) -> str:
    try:
        os.killpg(proc.pid, signal.SIGINT)
    except ProcessLookupError:
        pass
    try:
        out, _ = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=10)
    return out or ""


# --- calibration export ----------------------------------------------------------------------------
def test_export_manifest_describes_the_arrays_and_the_configuration(export, cache_env):
    manifest = yaml.safe_load((export / "manifest.yaml").read_text())
    config = load_config(None, INTEGRATOR)
    assert manifest["format"] == "soul_ao-calibration-export"
    assert manifest["configuration_digest"] == config.digest()
    # configuration.yaml loads back to the same configuration
    assert load_config(export / manifest["configuration_file"]).digest() == config.digest()
    with np.load(export / manifest["arrays_file"]) as cal:
        for name, spec in manifest["arrays"].items():
            assert list(cal[name].shape) == spec["shape"], name
            assert spec["units"] and spec["meaning"]
        system = SoulSystem.build(config)
        np.testing.assert_array_equal(cal["D"], system.wfs.interaction)
        assert cal["B"].shape == (120, manifest["keys"]["n_slopes"]) and cal["M"].shape == (672, 120)
        # B inverts D on the controlled modes (B D = I): B s of the slopes of +a on mode j is +a on mode j
        np.testing.assert_allclose(cal["B"] @ cal["D"][:, :120], np.eye(120), atol=1e-8)
        # M makes mirror shapes whose OPD has the modal coefficients m: positions -> modes of M m = m
        modes = system.wfs.positions_to_modes.astype(np.float64) @ cal["M"]
        np.testing.assert_allclose(modes[:120], np.eye(120), atol=1e-5)
    # the cache files named are those of this configuration, and exist
    assert set(manifest["cache_files"]) == {"kl_basis", "interaction"}
    for path in manifest["cache_files"].values():
        assert Path(path).is_file() and Path(path).parent == Path(cache_env["SOUL_AO_CACHE"])
    assert {"residual", "controller", "modal_coefficients", "actuator_commands", "slopes"} <= set(manifest["conventions"])


def test_exported_b_and_m_give_the_built_in_controllers_command(export):
    """c = M (f m + g B s) from the export equals soul_ao.physics.controller's, to float32 rounding."""
    config = load_config(None, INTEGRATOR)
    system = SoulSystem.build(config)
    rtc = make_controller(config, system.basis, system.wfs.interaction)
    rng = np.random.default_rng(3)
    with np.load(export / "calibration.npz") as cal:
        b, m2c, g, f = cal["B"], cal["M"], cal["gain"], cal["forgetting_factor"]
    m = np.zeros(b.shape[0])
    for _ in range(3):                                   # a few steps: the integrator state too
        slopes = (system.wfs.interaction @ rng.normal(0, 50, system.basis.n_modes)).astype(np.float32)
        ours = m2c @ (m := f * m + g * (b @ slopes.astype(np.float64)))
        theirs = rtc.step(slopes)
        scale = np.abs(theirs).max()
        assert scale > 1.0
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=2e-6 * scale)
        np.testing.assert_allclose(m, rtc.modal_command, rtol=0, atol=2e-6 * np.abs(m).max())


def test_calibrate_cli_exports(cache_env, tmp_path):
    out = tmp_path / "cli"
    args = [sys.executable, "-m", "soul_ao.cli", "calibrate", *[a for o in INTEGRATOR for a in ("--set", o)],
            "--export", str(out)]
    done = subprocess.run(args, env={**os.environ, **cache_env}, capture_output=True, text=True, timeout=120,
                          cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert (out / "calibration.npz").is_file() and (out / "manifest.yaml").is_file()
    assert load_config(None, INTEGRATOR).digest() in done.stdout


# --- --help ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NODES)
def test_node_help_lists_parameters_topics_and_defaults_without_ros(name):
    import importlib

    from soul_ao.nodes.node_help import COMMON_PARAMETERS, node_spec

    module = importlib.import_module(f"soul_ao.nodes.{name}")
    node_class = next(v for v in vars(module).values() if isinstance(v, type) and getattr(v, "NODE_NAME", "") == name)
    # ROS_DOMAIN_ID out of range: a node that started ROS would fail; --help must not try
    env = {**os.environ, "ROS_DOMAIN_ID": "9999"}
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-m", f"soul_ao.nodes.{name}", "--help"], env=env, capture_output=True,
                          text=True, timeout=60, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert time.monotonic() - t0 < 30
    out = done.stdout
    for parameter in (*(p[0] for p in COMMON_PARAMETERS), *node_class.LIVE_PARAMETERS):
        assert f"  {parameter} " in out, parameter
    spec = node_spec(name)
    for topic, _, _ in (*spec["inputs"], *spec["outputs"]):
        assert f"  {topic} " in out, topic
    assert "default lockstep" in out and "/soul" in out
    config = load_config()
    expected_default = {"turbulence_source": f"default {config.atmosphere.seeing_arcsec:g}",
                        "wfs_camera": f"default {config.guide_star.magnitude_r:g}",
                        "controller": f"default {config.controller.profile}",
                        "asm": f"default {config.asm.stroke_limit_nm:g}"}[name]
    assert expected_default in out


def test_player_help_prints_options_with_defaults():
    done = subprocess.run([sys.executable, "-m", "soul_ao.nodes.player", "--help"], capture_output=True, text=True,
                          timeout=60, cwd=REPO, env={**os.environ, "ROS_DOMAIN_ID": "9999"})
    assert done.returncode == 0, done.stderr
    assert "--rate" in done.stdout and "(default: 1.0)" in done.stdout and "Topics:" in done.stdout


def test_composed_help_names_the_nodes_it_composes_without_starting_ros():
    done = subprocess.run([sys.executable, "-m", "soul_ao.nodes.composed", "--help"], capture_output=True, text=True,
                          timeout=60, cwd=REPO, env={**os.environ, "ROS_DOMAIN_ID": "9999"})
    assert done.returncode == 0, done.stderr
    assert all(name in done.stdout for name in ("turbulence_source", "wfs_camera", "controller", "asm", "recorder"))


# --- namespace, topics, diagnostics QoS ------------------------------------------------------------
def test_plain_node_sits_in_soul_remap_wins_and_diagnostics_match_the_loop_qos(cache_env):
    rclpy = pytest.importorskip("rclpy")
    import rclpy.executors
    from std_msgs.msg import String

    from soul_ao.nodes.base import LOOP_QOS
    from soul_ao.nodes.node_help import node_spec

    d = domain()
    env = node_env(cache_env, d)
    tag = f"iface{os.getpid()}"
    other = f"/ext{os.getpid()}"
    base = [sys.executable, "-m", "soul_ao.nodes.asm", "--ros-args", "-p", overrides_parameter(INTEGRATOR)]
    plain = subprocess.Popen([*base, "-r", f"__node:=asm_{tag}"], env=env, cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, start_new_session=True)
    remapped = subprocess.Popen([*base, "-r", f"__node:=asm_{tag}", "-r", f"__ns:={other}"], env=env, cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=d)
    probe = rclpy.create_node(f"probe_{tag}", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(probe)
    diagnostics: list[dict] = []
    # a subscriber built with the loop topics' QoS (transient-local): must match the diagnostics writer
    probe.create_subscription(String, "/soul/loop_diagnostics", lambda m: diagnostics.append(json.loads(m.data)),
                              LOOP_QOS)
    try:
        expected = {("/soul", f"asm_{tag}"), (other, f"asm_{tag}")}
        deadline = time.monotonic() + 60
        found: set = set()
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
            found = {(ns, n) for n, ns in probe.get_node_names_and_namespaces()} & expected
            mine = [x for x in diagnostics if x["node"] == f"/soul/asm_{tag}"]
            if found == expected and mine:
                break
        assert found == expected, found
        assert [x for x in diagnostics if x["node"] == f"/soul/asm_{tag}"], "no loop_diagnostics with the loop QoS"
        topics = {t for t, _ in probe.get_publisher_names_and_types_by_node(f"asm_{tag}", "/soul")}
        documented = {f"/soul/{t}" for t, _, _ in node_spec("asm", load_config(None, INTEGRATOR))["outputs"]}
        assert documented | {"/soul/loop_events", "/soul/loop_diagnostics"} <= topics, topics
        assert not {t for t in topics if t.startswith("/soul/") and t not in documented} - {
            "/soul/loop_events", "/soul/loop_diagnostics"}, topics
        subscribed = {t for t, _ in probe.get_subscriber_names_and_types_by_node(f"asm_{tag}", "/soul")}
        assert "/soul/actuator_commands" in subscribed
        remapped_topics = {t for t, _ in probe.get_publisher_names_and_types_by_node(f"asm_{tag}", other)}
        assert f"{other}/actuator_positions" in remapped_topics and "/soul/actuator_positions" not in remapped_topics
    finally:
        executor.shutdown()
        probe.destroy_node()
        context.try_shutdown()
        logs = stop(plain) + stop(remapped)
    assert plain.returncode == 0 and remapped.returncode == 0, logs


# --- determinism however a node is started ---------------------------------------------------------
def run_turbulence_source(cache_env, n_frames: int, env: dict[str, str], d: int, namespace: str) -> np.ndarray:
    """turbulence_modes of frames 0..n-1 from a turbulence_source fed flat positions by this test."""
    import rclpy

    from soul_ao.frame_messages import make_array_message
    from soul_ao.nodes.base import LOOP_QOS
    from soul_ao.nodes.graph import LoopMonitor
    from std_msgs.msg import Float32MultiArray

    with LoopMonitor(("turbulence_modes",), namespace=namespace, domain_id=d) as monitor:
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=d)
        feeder = rclpy.create_node("flat_mirror", namespace=namespace, context=context)
        pub = feeder.create_publisher(Float32MultiArray, "actuator_positions", LOOP_QOS)
        flat = np.zeros(672)
        pub.publish(make_array_message(0, flat, ("actuators",)))          # the start frame, then all the others
        pub.publish(make_array_message(n_frames - 1, flat, ("actuators",)))
        proc = subprocess.Popen([sys.executable, "-m", "soul_ao.nodes.turbulence_source", "--ros-args",
                                 "-r", f"__ns:={namespace}", "-p", overrides_parameter(INTEGRATOR),
                                 "-p", f"max_frames:={n_frames}"], env=env, cwd=REPO, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, start_new_session=True)
        try:
            ok = monitor.wait_for("turbulence_modes", n_frames, 90)
        finally:
            log = stop(proc)
            feeder.destroy_node()
            context.try_shutdown()
        assert ok, log
        return monitor.array("turbulence_modes", range(n_frames))


def test_same_seed_same_bits_however_the_node_is_started(cache_env):
    """A hand-started node (no BLAS variable: OpenBLAS would use every core) gives the in-process bits.

    The in-process reference runs one BLAS thread (test/conftest.py). Before the fix the node set
    OPENBLAS_NUM_THREADS after numpy was imported, and on this 2-core machine 17 of 1500 values of
    the first 10 frames differed by an ulp.
    """
    from soul_ao.stages import TurbulenceStage

    n = 12
    stage = TurbulenceStage(SoulSystem.build(load_config(None, INTEGRATOR)))
    reference = np.stack([stage.step().modes_nm for _ in range(n)])
    by_hand = run_turbulence_source(cache_env, n, node_env(cache_env, d := domain()), d, f"/det{os.getpid()}")
    np.testing.assert_array_equal(by_hand, reference)


# --- examples --------------------------------------------------------------------------------------
def test_example_controller_in_place_of_controller_gives_the_built_in_integrators_residual_and_sr(
        cache_env, export, tmp_path):
    pytest.importorskip("rclpy")
    from soul_ao.loop import LockstepLoop
    from soul_ao.nodes.graph import LoopGraph, LoopMonitor

    n_frames = 150
    loop = LockstepLoop(SoulSystem.build(load_config(None, INTEGRATOR)))
    results = [loop.step() for _ in range(n_frames)]
    ref_residual = np.stack([r.wfs.residual_modes_nm for r in results]).astype(np.float64)
    ref_sr = np.array([r.wfs.strehl for r in results])
    ref_turbulence = np.stack([r.turbulence.modes_nm for r in results]).astype(np.float64)

    d = domain()
    namespace = f"/ext{os.getpid()}"
    summary = tmp_path / "reader.json"
    env = {**cache_env, "PYTHONPATH": os.pathsep.join([str(REPO / "examples"), os.environ.get("PYTHONPATH", str(REPO))])}
    with LoopMonitor(("residual_modes", "strehl", "turbulence_modes"), namespace=namespace, domain_id=d) as monitor:
        graph = LoopGraph(overrides=INTEGRATOR, namespace=namespace, domain_id=d, max_frames=n_frames, env=env,
                          observers=1)
        graph.nodes = [n for n in graph.nodes if n.name != "controller"]
        graph.add_node("controller", module="modal_integrator", parameters={"calibration_dir": str(export)})
        graph.add_node("telemetry_reader", module="telemetry_reader",
                       parameters={"frames": n_frames, "skip_frames": 50, "summary_file": str(summary),
                                   "mode_edges": [0, 10, 50, 150]})
        with graph:
            # (the reader subscribes to telemetry only, which wait_for_subscribers does not count: it may
            # match late, and gets the batches it missed from the writers' transient-local history)
            finished = graph.wait(120)
            finished_runs = graph.finished_runs()      # (a cut teardown: see exit_codes.TEARDOWN_CUT)
            report = graph.report()
        assert finished and finished_runs, report
        assert monitor.wait_for("strehl", n_frames, 10)
        residual = monitor.array("residual_modes", range(n_frames)).astype(np.float64)
        sr = monitor.array("strehl", range(n_frames))[:, 0].astype(np.float64)
        turbulence = monitor.array("turbulence_modes", range(n_frames))
    np.testing.assert_array_equal(turbulence, ref_turbulence.astype(np.float32))
    # the loop closed (the comparison is not of two open loops)
    assert np.sqrt((ref_residual[50:] ** 2).sum(1).mean()) < 0.3 * np.sqrt((ref_turbulence[50:] ** 2).sum(1).mean())
    # float32 rounding: the example computes in float64 where the built-in RTC uses float32 matrices
    # (measured: residual within 1.8e-4 nm, 3 float32 ulps of the largest turbulence value; SR 1.2e-7)
    scale = np.abs(ref_turbulence).max()
    np.testing.assert_allclose(residual, ref_residual, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(sr, ref_sr, rtol=0, atol=1e-6)
    assert abs(sr[50:].mean() - ref_sr[50:].mean()) < 1e-7
    # the foreign reader's running SR and residual per mode range
    report = json.loads(summary.read_text())
    assert report["frames"] == n_frames - 50 and report["first_frame"] == 50
    assert report["mean_sr"] == pytest.approx(float(np.mean(monitor_sr := sr[50:])), abs=1e-7), monitor_sr.mean()
    for lo, hi in ((0, 10), (10, 50), (50, 150)):
        expected = np.sqrt((residual[50:, lo:hi] ** 2).sum(1).mean())
        assert report["residual_rms_nm"][f"{lo}-{hi - 1}"] == pytest.approx(expected, rel=1e-9)


# --- the document ----------------------------------------------------------------------------------
DOC = REPO / "docs" / "interface.md"


def test_documented_signs_residual_and_strehl_hold_in_the_loop():
    """residual(k) = turbulence(k) - m(k - d) on the controlled modes; strehl = Marechal of the full residual."""
    from soul_ao.loop import LockstepLoop
    from soul_ao.physics.science import SCIENCE_BANDS_NM

    config = load_config(None, INTEGRATOR)
    loop = LockstepLoop(SoulSystem.build(config))
    results = [loop.step() for _ in range(60)]
    d, n = config.loop.delay_frames, config.controller.n_controlled
    lam = SCIENCE_BANDS_NM[config.science.band]
    for k in range(d, 60):
        turbulence = results[k].turbulence.modes_nm.astype(np.float64)
        expected = turbulence[:n] - results[k - d].controller.modal_command_nm.astype(np.float64)
        scale = np.abs(turbulence).max()
        np.testing.assert_allclose(results[k].wfs.residual_modes_nm[:n], expected, rtol=0, atol=2e-5 * scale)
        wfs = results[k].wfs
        modal = float((wfs.residual_modes_nm.astype(np.float64) ** 2).sum())
        assert wfs.residual_rms_nm ** 2 >= modal * (1 - 1e-6)                  # fitting error included
        assert wfs.strehl == pytest.approx(np.exp(-(2 * np.pi * wfs.residual_rms_nm / lam) ** 2), rel=1e-12)


def test_document_names_every_topic_and_parameter_and_its_qos_table_is_the_code():
    from soul_ao.nodes.base import DIAGNOSTICS_QOS, EVENTS_QOS, LOOP_QOS
    from soul_ao.nodes.node_help import COMMON_PARAMETERS, node_spec
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    text = DOC.read_text()
    config = load_config(None, (*INTEGRATOR, "wfs.model=pyramid"))       # every topic, wfs_frame too
    for name in NODES:
        spec = node_spec(name, config)
        for topic, _, _ in (*spec["inputs"], *spec["outputs"]):
            assert f"`{topic}`" in text, (name, topic)
        for parameter, *_ in (*COMMON_PARAMETERS, *spec["parameters"]):
            assert f"`{parameter}`" in text, (name, parameter)
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[1] in ("reliable", "best effort"):
            rows[cells[0]] = cells[1:]

    def described(qos):
        return ["reliable" if qos.reliability == ReliabilityPolicy.RELIABLE else "best effort",
                f"keep-last {qos.depth}",
                "transient-local" if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL else "volatile"]

    from soul_ao.frame_messages import history_depth

    default = load_config()
    assert rows["loop topics (one frame a message)"] == described(LOOP_QOS)
    telemetry, images = copy.copy(LOOP_QOS), copy.copy(LOOP_QOS)
    telemetry.depth = history_depth(default.telemetry.batch_frames)
    images.depth = history_depth(default.telemetry.image_every_frames)
    assert rows["telemetry topics (batches of `telemetry.batch_frames`, 50)"] == described(telemetry)
    assert rows["images (`mirror_opd`, `wfs_frame`: one every `telemetry.image_every_frames`, 10)"] == described(images)
    assert (default.telemetry.batch_frames, default.telemetry.image_every_frames) == (50, 10)
    assert rows["`loop_events`"] == described(EVENTS_QOS)
    assert rows["`loop_diagnostics`"] == described(DIAGNOSTICS_QOS)


def test_examples_use_only_the_documented_interface():
    """The templates import nothing of soul_ao: the export, the topics and the document are enough."""
    import ast

    for path in sorted((REPO / "examples").glob("*.py")):
        tree = ast.parse(path.read_text())
        modules = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        modules |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert not {m for m in modules if m.split(".")[0] == "soul_ao"}, (path.name, modules)
