"""Benchmark of the ROS 2 node graph: real-time rate held, per-hop latency, CPU per node; lock-step speed.

Usage: python bench/bench_graph.py [--duration 60] [--rates 500,750,1000,1250] [--lockstep-frames 300]
       [--models fast,shack_hartmann,pyramid] [--record] [--compose none|two|one] [--pacing realtime|paced]
       [--rt-priority P] [--hogs N] [--set key=value ...]

``--rt-priority P`` runs the loop nodes SCHED_FIFO at P (the recorder 5 below); ``--hogs N`` starts N
CPU-bound processes beside the graph for every run (what a busy machine does to it); ``--pacing
paced`` runs the timed runs as the paced lock-step (frames behind their time are counted instead of
missed ones); ``--compose`` puts the loop nodes in one or two processes (the recorder, with
``--record``, in the turbulence source's process).

With ``--record`` the recorder runs in every graph (to a temporary bag). The in-process lock-step
rate of the same configuration is measured first, in the same run, and every rate is also given
as a ratio to it.

Real time: for each rate (ascending) the graph runs ``--duration`` s in ``realtime`` pacing (SOUL
scale by default: 40x40, 500 controlled modes, 672 actuators, fast WFS model); reported: frames,
missed deadlines (turbulence ticks more than a period late + WFS frames measured against a stale
mirror because the command came after its d-frame deadline + frames lost), per-hop latency
(median / p99, ms, from the publish timestamps of one frame on successive topics:
turbulence_modes(k) -> slopes(k) -> actuator_commands(k) -> actuator_positions(k+d)) and CPU per node
(% of one core, from /proc/<pid>/stat). The highest rate with no missed deadline is quoted.
Lock-step: frames/s of a ``--lockstep-frames`` run per WFS model (and its real-time factor).
With ``--latency`` a monitor in this process also reads the loop topics to time each hop: it takes
CPU from the same 2 cores (without it, frames are counted on the batched strehl telemetry).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))

from graph_support import busy_processes, cpu_seconds  # noqa: E402
from soul_ao.config import load_config  # noqa: E402
from soul_ao.nodes.graph import LOOP_NODES, LoopGraph, LoopMonitor  # noqa: E402
from soul_ao.nodes.ros_env import unique_domain_id  # noqa: E402
from soul_ao.system import SoulSystem  # noqa: E402

HOPS = (("turbulence_modes", "slopes", 0), ("slopes", "actuator_commands", 0),
        ("actuator_commands", "actuator_positions", None))


def hop_latencies(monitor: LoopMonitor, delay: int) -> dict[str, list[float]]:
    out = {}
    for a, b, shift in HOPS:
        shift = delay if shift is None else shift
        sa, sb = monitor.stamps[a], monitor.stamps[b]
        values = [(sb[k + shift][0] - sa[k][0]) * 1e-6 for k in list(sa) if k + shift in sb]
        out[f"{a}->{b}"] = [float(np.median(values)), float(np.percentile(values, 99))] if values else [np.nan] * 2
    return out


def wait_started(graph: LoopGraph, monitor: LoopMonitor, timeout_s: float = 120, topic: str = "slopes") -> None:
    if not monitor.wait_for(topic, 5, timeout_s):
        raise SystemExit("the loop did not start:\n" + "\n".join(graph.log(n.name)[-500:] for n in graph.nodes))


def in_process_fps(overrides: list[str], n_frames: int = 500) -> float:
    """Frames/s of the in-process lock-step loop (fast model unless overridden), after 20 frames."""
    from soul_ao.loop import LockstepLoop

    loop = LockstepLoop(SoulSystem.build(load_config(None, overrides)))
    loop.run(20)
    return loop.run(n_frames).frames_per_s


def recorder_parameters(record: bool, tmp: str) -> dict:
    return {"recorder": {"output": os.path.join(tmp, "bag")}} if record else {}


#: --composed: turbulence + WFS in one process, controller + ASM in another (see soul_ao.nodes.composed).
TWO_PROCESSES = [("turbulence_source", "wfs_camera"), ("controller", "asm")]
COMPOSITIONS = {"none": False, "two": TWO_PROCESSES, "one": True}


def recorder_losses(graph: LoopGraph) -> int:
    """Frames published but not recorded (the report's ``lost`` column, else ``missing``), from the
    recorder's report in its log (-1: no report)."""
    lines = graph.log("recorder").splitlines()
    header = next((i for i, line in enumerate(lines) if line.startswith("topic ") and "published" in line), None)
    if header is None:
        return -1
    columns = lines[header].split()
    column = columns.index("lost") if "lost" in columns else columns.index("missing")
    total = 0
    for line in lines[header + 1:]:
        fields = line.split()
        if not line.startswith("/") or len(fields) < len(columns):
            break
        total += int(fields[column]) if fields[column].isdigit() else 0
    return total


def realtime(overrides: list[str], rate: float, duration_s: float, record: bool = False,
             latency: bool = False, composed: bool | list = False, pacing: str = "realtime",
             rt_priority: int = 0) -> dict:
    domain = unique_domain_id(int(rate))
    ov = [*overrides, f"loop.frame_rate_hz={rate}"]
    config = load_config(None, ov)
    SoulSystem.build(config)
    # Frames are counted on the strehl telemetry (batched: cheap to watch); the per-hop latency needs
    # the loop topics themselves, whose every message costs this process CPU taken from the graph.
    topics = [*(h[0] for h in HOPS), "actuator_positions"] if latency else []
    clock = "turbulence_modes" if latency else "strehl"
    with tempfile.TemporaryDirectory() as tmp, LoopMonitor([*topics, "strehl"], domain_id=domain,
                                                           keep_values=False) as monitor, \
            LoopGraph(overrides=ov, pacing=pacing, domain_id=domain, with_recorder=record,
                      node_parameters=recorder_parameters(record, tmp), rt_priority=rt_priority,
                      composed=composed, recorder_composed=bool(composed)) as graph:
        wait_started(graph, monitor, topic="strehl")
        time.sleep(1.0)                                       # let start-up transients pass
        diag0 = {k: dict(v) for k, v in monitor.diagnostics.items()}
        cpu0 = {n.name: cpu_seconds(n.pid) for n in graph.nodes}
        first = max(monitor.stamps[clock])
        t0 = time.monotonic()
        time.sleep(duration_s)
        elapsed = time.monotonic() - t0
        cpu = {n.name: 100 * (cpu_seconds(n.pid) - cpu0[n.name]) / elapsed for n in graph.nodes}
        last = max(monitor.stamps[clock])
        time.sleep(1.5)                                       # one more diagnostics period
        diag = monitor.diagnostics
        dead = graph.poll()
        graph.stop()
        recorder_lost = recorder_losses(graph) if record else 0
        opened = [e for e in monitor.events if e.get("event") == "loop_opened"]
        sr = float(monitor.last["strehl"][1][0]) if "strehl" in monitor.last else float("nan")
    delta = {}
    for key in ("missed", "late", "behind"):
        delta[key] = sum(d.get(key, 0) - diag0.get(n, {}).get(key, 0) for n, d in diag.items())
    frames = last - first
    seen = sum(1 for k in monitor.stamps["strehl"] if first <= k <= last)
    return {"rate": rate, "frames": frames, "achieved_hz": frames / elapsed, "missed": delta["missed"],
            "late": delta["late"], "behind": delta["behind"], "lost": max(frames + 1 - seen, 0),
            "recorder_lost": recorder_lost,
            "latency": hop_latencies(monitor, config.loop.delay_frames) if latency else {},
            "cpu": cpu, "dead": dead, "opened": opened, "sr": sr}


def lockstep(overrides: list[str], model: str, n_frames: int, record: bool = False,
             composed: bool | list = False) -> dict:
    ov = [*overrides, f"wfs.model={model}"]
    config = load_config(None, ov)
    SoulSystem.build(config)
    domain = unique_domain_id(hash(model) % 50)
    # The monitor counts the frames on the source's turbulence_modes, and the source holds frame 0 until
    # the monitor reads them (observers=1): a recorder composed beside the source reads without a DDS
    # reader, so without the monitor in the audience the loop could start, and end, before it matched.
    with tempfile.TemporaryDirectory() as tmp, LoopMonitor(["turbulence_modes"], domain_id=domain, keep_values=False) as monitor, \
            LoopGraph(overrides=ov, domain_id=domain, max_frames=n_frames, with_recorder=record,
                      node_parameters=recorder_parameters(record, tmp), composed=composed,
                      recorder_composed=bool(composed), observers=1) as graph:
        wait_started(graph, monitor, 300, topic="turbulence_modes")
        k0 = max(monitor.stamps["turbulence_modes"])
        graph.wait(3600, LOOP_NODES)
        k1 = max(monitor.stamps["turbulence_modes"])
        t1 = max(s[1] for s in monitor.stamps["turbulence_modes"].values()) * 1e-9
        t_first = monitor.stamps["turbulence_modes"][k0][1] * 1e-9
    fps = (k1 - k0) / max(t1 - t_first, 1e-9)
    return {"model": model, "frames": k1 - k0, "fps": fps, "realtime_factor": fps / config.loop.frame_rate_hz}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per real-time rate (default 60)")
    parser.add_argument("--rates", default="500,750,1000,1250", help="real-time rates to try, Hz")
    parser.add_argument("--lockstep-frames", type=int, default=300)
    parser.add_argument("--models", default="fast,shack_hartmann,pyramid")
    parser.add_argument("--record", action="store_true", help="run the recorder in every graph")
    parser.add_argument("--compose", choices=tuple(COMPOSITIONS), default="none",
                        help="loop nodes per process: none (4 processes), two (turbulence + WFS, controller + ASM), one")
    parser.add_argument("--pacing", choices=("realtime", "paced"), default="realtime", help="pacing of the timed runs")
    parser.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority of the loop nodes (0: normal)")
    parser.add_argument("--hogs", type=int, default=0, help="CPU-bound processes beside the graph in every run")
    parser.add_argument("--latency", action="store_true",
                        help="measure the per-hop latency (this process then reads 4 loop topics: costly)")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    composed = COMPOSITIONS[args.compose]
    best = None
    reference = in_process_fps(args.overrides)
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; in-process lock-step loop (fast model): "
          f"{reference:.0f} frames/s; recorder {'on' if args.record else 'off'}; compose {args.compose}; "
          f"{'SCHED_FIFO ' + str(args.rt_priority) if args.rt_priority else 'normal priority'}; "
          f"{args.hogs} CPU-bound processes beside the graph")
    print(f"{args.pacing}, {args.duration:g} s per rate, overrides {args.overrides or 'none (SOUL scale)'}")
    for rate in [float(r) for r in args.rates.split(",") if r]:
        with busy_processes(args.hogs):
            r = realtime(args.overrides, rate, args.duration, args.record, args.latency, composed, args.pacing,
                         args.rt_priority)
        lat = "  ".join(f"{hop}: {m:.2f}/{p:.2f}" for hop, (m, p) in r["latency"].items())
        cpu = " ".join(f"{n}={c:.0f}%" for n, c in r["cpu"].items())
        bad = r["missed"] + r["late"] + r["lost"] + r["behind"]
        print(f"{rate:6.0f} Hz (x{rate / reference:.2f} of in-process): {r['frames']} frames ({r['achieved_hz']:.0f} Hz, "
              f"x{r['achieved_hz'] / reference:.2f}), missed {r['missed']}, late {r['late']}, lost {r['lost']}"
              + (f", behind {r['behind']}" if args.pacing == "paced" else "")
              + f" ({100 * bad / max(r['frames'], 1):.2f} %)"
              + (f", recorder lost {r['recorder_lost']}" if args.record else "")
              + f"; {'loop OPENED by the safety' if r['opened'] else 'loop closed'}, last SR {r['sr']:.3f}; "
              + (f"latency ms median/p99 {lat}; " if lat else "") + f"CPU {cpu}"
              + (f"; DIED {r['dead']}" if r["dead"] else ""), flush=True)
        if bad <= 1e-3 * r["frames"] and not r["opened"] and not r["dead"] and r["recorder_lost"] <= 0:
            best = rate
    print(f"highest rate held (<= 0.1 % missed + late + lost, loop closed): {best if best else 'none'} Hz")
    for model in [m for m in args.models.split(",") if m]:
        with busy_processes(args.hogs):
            r = lockstep(args.overrides, model, args.lockstep_frames, args.record, composed)
        print(f"lock-step {model:15s}: {r['fps']:7.1f} frames/s ({r['frames']} frames, x{r['realtime_factor']:.3f} "
              f"of real time at the configured rate" + (f", x{r['fps'] / reference:.2f} of in-process" if model == "fast" else "")
              + ")", flush=True)


if __name__ == "__main__":
    main()
