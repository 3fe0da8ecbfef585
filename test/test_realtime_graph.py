"""Real time and telemetry batches with real processes (small system, fast WFS model).

- Inside capacity (a rate well below what this machine's in-process loop does, measured first), the
  real-time graph under SCHED_FIFO keeps the loop closed beside two CPU-bound processes, holds its
  deadlines, and gives the lock-step run's SR.
- Far above capacity, the overload is visible in the nodes' ``missed``/``late`` counters and the
  loop is never left diverging: either it stays bounded or the RTC's guard opens it, with an event.
- A bag whose telemetry came in batches analyses to the same per-mode variances, PSDs, forces and
  SR as a bag of the same lock-step run with one frame per message (same seed).
"""

from __future__ import annotations

import os
import re
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from soul_ao.bag.analysis import TopicNames, summarize_bag  # noqa: E402
from soul_ao.bag.reader import open_bag  # noqa: E402
from soul_ao.config import load_config  # noqa: E402
from soul_ao.loop import LockstepLoop  # noqa: E402
from soul_ao.nodes import scheduling  # noqa: E402
from soul_ao.nodes.graph import LOOP_NODES, LoopGraph, LoopMonitor  # noqa: E402
from soul_ao.system import SoulSystem  # noqa: E402
from graph_support import busy_processes, calibration_fixture, domain  # noqa: E402

SMALL = ("wfs.n_subapertures=20", "wfs.pupil_separation_subap=24", "wfs.detector_pixels=60",
         "modes.n_modes=150", "controller.n_controlled=120", "wfs.model=fast")
#: This run's own namespace too: a graph of a concurrent run that lands in the same domain stays apart.
NAMESPACE = f"/rt{os.getpid()}"


cache_env = calibration_fixture("realtime-calibration", SMALL)


@pytest.fixture(scope="module")
def in_process_fps(cache_env) -> float:
    loop = LockstepLoop(SoulSystem.build(load_config(None, SMALL)))
    loop.run(20)
    return loop.run(300).frames_per_s


def run(cache_env, n_frames: int, *, pacing: str, overrides=(), timeout_s: float = 120.0, from_frame_0: bool = False,
        settle_frames: int = 0, run_for_s: float | None = None, **kw) -> dict:
    """Run the graph for ``n_frames`` frames; the strehl telemetry per frame, events and diagnostics.

    With ``from_frame_0`` the loop waits for the monitor (it reads a turbulence topic) before its
    first frame, so the monitor sees every frame. ``settle_frames``: the diagnostics seen once the
    monitor has that many frames are kept too (``diagnostics_settled``), so that counters can be
    taken without the start-up (first BLAS calls, page faults, discovery). ``run_for_s``: stop the
    graph that long after its first telemetry instead of waiting for ``n_frames``.
    """
    d = domain()
    topics = ("strehl", "turbulence_modes") if from_frame_0 else ("strehl",)
    with LoopMonitor(topics, namespace=NAMESPACE, domain_id=d, keep_values=True) as monitor:
        with LoopGraph(overrides=[*SMALL, *overrides], pacing=pacing, namespace=NAMESPACE, domain_id=d,
                       max_frames=n_frames,
                       env=cache_env, observers=int(from_frame_0), **kw) as graph:
            settled: dict = {}
            if settle_frames:
                monitor.wait_for("strehl", settle_frames, timeout_s)
                settled = fresh_diagnostics(monitor, timeout_s=10)       # each node's next ones (1 Hz)
            if run_for_s is None:
                graph.wait(timeout_s, LOOP_NODES)
                final_diagnostics_and_telemetry(monitor, graph, timeout_s=10)
            else:
                monitor.wait_for("strehl", 1, timeout_s)
                time.sleep(run_for_s)                         # (the experiment's length, not a wait for something)
                fresh_diagnostics(monitor, timeout_s=10)
            logs = {n.name: graph.log(n.name)[-2000:] for n in graph.nodes}
        frames = sorted(monitor.values["strehl"])
        return {"frames": frames, "strehl": monitor.array("strehl", frames) if frames else np.zeros((0, 2)),
                "events": list(monitor.events), "diagnostics": dict(monitor.diagnostics),
                "diagnostics_settled": settled, "logs": logs}


def _until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def fresh_diagnostics(monitor: LoopMonitor, *, timeout_s: float) -> dict:
    """Each loop node's diagnostics published after this call (the nodes publish them once a second):
    a copy, once every node's have come."""
    names = [f"{NAMESPACE}/{n}" for n in LOOP_NODES]
    seen = {n: monitor.diagnostics.get(n) for n in names}
    assert _until(lambda: all(monitor.diagnostics.get(n) not in (None, seen[n]) for n in names), timeout_s), \
        ("no fresh diagnostics", seen, monitor.diagnostics)
    return {k: dict(v) for k, v in monitor.diagnostics.items()}


def final_diagnostics_and_telemetry(monitor: LoopMonitor, graph: LoopGraph, *, timeout_s: float) -> None:
    """Wait for what finished nodes published last: each one's diagnostics of the frame its log says
    it stopped after, and the camera's telemetry up to that frame."""
    last = {}
    for name in LOOP_NODES:
        said = re.search(r"max_frames=\d+ reached after frame (\d+)", graph.log(name))
        assert said, graph.report()
        last[name] = int(said.group(1))
    assert _until(lambda: all(monitor.diagnostics.get(f"{NAMESPACE}/{n}", {}).get("frame") == k
                              for n, k in last.items()), timeout_s), (last, monitor.diagnostics)
    assert _until(lambda: last["wfs_camera"] in monitor.values["strehl"], timeout_s), last


def counters(result: dict, since: dict | None = None) -> tuple[int, int]:
    """Missed and late frames over all nodes (since the ``since`` diagnostics, when given)."""
    since = since or {}
    diags = result["diagnostics"]
    return tuple(sum(d.get(key, 0) - since.get(node, {}).get(key, 0) for node, d in diags.items())
                 for key in ("missed", "late"))


def test_realtime_inside_capacity_stays_closed_with_the_lockstep_sr(cache_env, in_process_fps):
    """Under SCHED_FIFO (where permitted) with two CPU-bound processes beside it, the real-time graph
    holds its deadlines: measured 0 missed + 0 late of 6000 frames at 250 Hz on the project's 2-core
    VM, against 325 at normal priority. Without the permission the run is at normal priority on
    whatever the machine does: it holds real time only as far as the machine is idle."""
    rate = min(0.25 * in_process_fps, 200.0)
    n_frames = int(6 * rate)
    permitted = scheduling.realtime_refusal(20) is None
    with busy_processes(2 if permitted else 0):
        realtime = run(cache_env, n_frames, pacing="realtime", overrides=[f"loop.frame_rate_hz={rate:.1f}"],
                       settle_frames=int(rate), rt_priority=20 if permitted else 0)
    # (from frame 0: the lock-step loop waits for the monitor, else it can run all its frames and
    # linger before the monitor's readers of the nodes' diagnostics match: seen on a loaded machine)
    lockstep = run(cache_env, n_frames, pacing="lockstep", overrides=[f"loop.frame_rate_hz={rate:.1f}"],
                   from_frame_0=True)
    assert not [e for e in realtime["events"] if e["event"] == "loop_opened"], realtime["events"]
    missed, late = counters(realtime, since=realtime["diagnostics_settled"])    # after the first ~2 s
    assert len(realtime["diagnostics"]) == 4, realtime["diagnostics"]
    if permitted:
        assert all(d["scheduling"]["policy"] == "fifo" for d in realtime["diagnostics"].values())
    # Normal priority: a clean-clone run beside two other test runs had 36 of 1200 frames late (3 %).
    assert missed + late <= (0.01 if permitted else 0.10) * n_frames, \
        (rate, missed, late, realtime["diagnostics"], counters(realtime))
    common = sorted(set(realtime["frames"]) & set(lockstep["frames"]) & set(range(n_frames // 3, n_frames)))
    assert len(common) >= n_frames // 2, (len(realtime["frames"]), len(lockstep["frames"]))
    sr = {name: np.mean([r["strehl"][r["frames"].index(k), 0] for k in common])
          for name, r in (("realtime", realtime), ("lockstep", lockstep))}
    # (the rate is a quarter of this machine's capacity, so the SR depends on the machine: the wind moves
    # the screens further per frame at a lower rate; closed loop it stays far above open loop's ~0)
    assert sr["lockstep"] > 0.3 and abs(sr["realtime"] - sr["lockstep"]) < 0.02, sr


def test_overload_is_counted_and_the_loop_never_left_diverging(cache_env, in_process_fps):
    rate = 5 * in_process_fps                        # far beyond what the graph (or the loop itself) can do
    result = run(cache_env, 1_000_000, pacing="realtime", overrides=[f"loop.frame_rate_hz={rate:.0f}"],
                 timeout_s=60.0, run_for_s=5.0)
    missed, late = counters(result)
    frames = result["frames"]
    assert frames, result["logs"]
    assert missed + late > 0.1 * (frames[-1] + 1), (missed, late, frames[-1], result["diagnostics"])
    opened = [e for e in result["events"] if e["event"] == "loop_opened"]
    config = load_config(None, SMALL)
    limit, rms = config.safety.residual_limit_nm, result["strehl"][:, 1]
    # never left diverging: it stays bounded; or the guard opens it, saying why, and from d frames
    # after that (the mirror flattened) the residual is the open-loop turbulence, below the limit
    if opened:
        assert "loop diverging" in opened[0]["reason"], opened
        after = [i for i, k in enumerate(frames) if k > opened[0]["frame"] + config.loop.delay_frames]
        assert after and rms[after].mean() < limit, (opened, rms[after])
    else:
        assert rms[-50:].mean() < limit, rms[-50:]


def test_batched_telemetry_bag_analyses_like_the_per_frame_bag(cache_env, tmp_path):
    n_frames = 400
    summaries, counts = {}, {}
    for batch in (1, 50):
        bag = tmp_path / f"batch{batch}"
        result = run(cache_env, n_frames, pacing="lockstep", overrides=[f"telemetry.batch_frames={batch}"],
                     with_recorder=True, node_parameters={"recorder": {"output": str(bag)}}, from_frame_0=True)
        assert len(result["frames"]) == n_frames, result["logs"]
        counts[batch] = open_bag(bag).topics[f"{NAMESPACE}/residual_modes"].message_count
        topics = TopicNames(**{f: f"{NAMESPACE}/{getattr(TopicNames, f).rsplit('/', 1)[1]}"
                               for f in ("residual_modes", "modal_commands", "actuator_forces", "actuator_positions",
                                         "strehl")})
        summaries[batch] = summarize_bag(bag, frame_rate_hz=1000.0, nperseg=64, topics=topics)
    assert counts == {1: n_frames, 50: n_frames // 50}
    a, b = summaries[1], summaries[50]
    np.testing.assert_array_equal(a.frames, b.frames)
    for name in ("residual_variance_nm2", "residual_psd", "pol_rms_nm", "strehl"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.force_power == b.force_power and a.long_exposure_strehl == b.long_exposure_strehl
