"""How speed scales with the system: in-process and lock-step-graph frames/s, CPU per frame per node.

Usage: python bench/bench_scaling.py [--frames 1000] [--cases 10x100,20x300,40x100,40x300,40x500] [--record]
       [--composed] [--set key=value ...]

For each case ``<sub-apertures>x<controlled modes>`` (fast WFS model; the KL basis has
``controlled + 100`` modes, so uncontrolled modes carry aliasing) it prints:

- in process: frames/s of :class:`soul_ao.loop.LockstepLoop` (one process, one core);
- lock-step graph: frames/s of the four node processes (and the recorder with ``--record``) between
  frames ~100 and ~``frames - 60``, measured from the telemetry a :class:`LoopMonitor` receives, and
  the ratio to in-process;
- CPU ms per frame of each node process over the same frames (from /proc/<pid>/stat), and the rate a
  machine with one core per node would hold: 1000 / (the busiest node's ms per frame);
- with ``--composed``, the same lock-step graph with the loop nodes composed (ROS 2 composition):
  all four in one process, and in two processes (turbulence + WFS, controller + ASM), with their
  ratios to in-process.

Every figure of one run comes from the same machine at the same time: compare ratios, not absolute
frames/s across machines.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))

from graph_support import cpu_seconds  # noqa: E402
from soul_ao.config import load_config  # noqa: E402
from soul_ao.loop import LockstepLoop  # noqa: E402
from soul_ao.nodes.graph import LOOP_NODES, LoopGraph, LoopMonitor  # noqa: E402
from soul_ao.nodes.ros_env import unique_domain_id  # noqa: E402
from soul_ao.system import SoulSystem  # noqa: E402

#: Compositions measured with --composed: (label, LoopGraph's composed argument).
COMPOSITIONS = (("one process", True),
                ("two processes", [("turbulence_source", "wfs_camera"), ("controller", "asm")]))


def case_overrides(case: str) -> list[str]:
    """``"40x500"`` -> overrides for 40x40 sub-apertures and 500 controlled modes (fast model)."""
    n_sub, n_controlled = (int(x) for x in case.split("x"))
    return [f"wfs.n_subapertures={n_sub}", f"controller.n_controlled={n_controlled}",
            f"modes.n_modes={n_controlled + 100}", "wfs.model=fast"]


def in_process_fps(overrides: list[str], n_frames: int) -> float:
    """Frames/s of the lock-step loop in this process (after 20 warm-up frames)."""
    loop = LockstepLoop(SoulSystem.build(load_config(None, overrides)))
    for _ in range(20):
        loop.step()
    start = time.perf_counter()
    for _ in range(n_frames):
        loop.step()
    return n_frames / (time.perf_counter() - start)


def _wait_frame(monitor: LoopMonitor, topic: str, frame: int, timeout_s: float) -> tuple[int, float]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        last = monitor.last.get(topic)
        if last is not None and last[0] >= frame:
            return last[0], time.monotonic()
        time.sleep(0.005)
    raise SystemExit(f"the graph did not reach frame {frame} of {topic} in {timeout_s:.0f} s")


def graph_lockstep(overrides: list[str], n_frames: int, record: bool, seed: int, composed: bool = False) -> dict:
    """Frames/s and CPU ms per frame per node process of a lock-step graph run of ``n_frames`` frames."""
    domain = unique_domain_id(seed)
    with tempfile.TemporaryDirectory() as tmp:
        parameters = {"recorder": {"output": os.path.join(tmp, "bag")}} if record else {}
        with LoopMonitor(["strehl"], domain_id=domain, keep_values=False) as monitor, \
                LoopGraph(overrides=overrides, domain_id=domain, max_frames=n_frames, with_recorder=record,
                          node_parameters=parameters, **({"composed": composed} if composed else {})) as graph:
            k0, t0 = _wait_frame(monitor, "strehl", 100, 300)
            cpu0 = {n.name: cpu_seconds(n.pid) for n in graph.nodes}
            k1, t1 = _wait_frame(monitor, "strehl", n_frames - 60, 600)
            cpu1 = {n.name: cpu_seconds(n.pid) for n in graph.nodes}
            while any(n.name != "recorder" and n.returncode() is None for n in graph.nodes):   # loop nodes done
                time.sleep(0.05)
    frames = max(k1 - k0, 1)
    return {"fps": frames / (t1 - t0), "cpu_ms": {n: 1e3 * (cpu1[n] - cpu0[n]) / frames for n in cpu0}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--cases", default="10x100,20x300,40x100,40x300,40x500")
    parser.add_argument("--record", action="store_true", help="run the recorder in the graph")
    parser.add_argument("--composed", action="store_true", help="also run the loop nodes composed in one process")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} cores; fast WFS model; recorder {'on' if args.record else 'off'}; "
          f"{args.frames} frames per run")
    header = f"{'case':>8} {'in-process':>11} {'graph':>8} {'ratio':>6}  CPU ms/frame " + \
        " ".join(f"{n:>17}" for n in (*LOOP_NODES, *(["recorder"] if args.record else []))) + "  core-per-node Hz"
    print(header)
    for i, case in enumerate(c for c in args.cases.split(",") if c):
        overrides = [*case_overrides(case), *args.overrides]
        fps = in_process_fps(overrides, min(args.frames, 500))
        graph = graph_lockstep(overrides, args.frames, args.record, 60 + i)
        busiest = max(graph["cpu_ms"].values())
        cpu = " ".join(f"{graph['cpu_ms'][n]:17.2f}" for n in graph["cpu_ms"])
        print(f"{case:>8} {fps:11.1f} {graph['fps']:8.1f} {graph['fps'] / fps:6.2f}  {'':12} {cpu}  "
              f"{1e3 / busiest:16.0f}", flush=True)
        for j, (label, groups) in enumerate(COMPOSITIONS if args.composed else ()):
            run = graph_lockstep(overrides, args.frames, args.record, 80 + 3 * i + j, composed=groups)
            cpu = " ".join(f"{n}={ms:.2f}" for n, ms in run["cpu_ms"].items())
            print(f"{'':>8} composed, {label}: {run['fps']:.1f} frames/s ({run['fps'] / fps:.2f} of in-process); "
                  f"CPU ms/frame {cpu}", flush=True)


if __name__ == "__main__":
    main()
