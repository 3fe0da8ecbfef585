"""Benchmark: what the live view costs the loop. Lock-step graph rate without and with it, in one run.

Usage: python bench/bench_live_view.py [--window 10] [--pairs 3] [--settle 12] [--rate 15] [--set key=value ...]

One lock-step graph runs for the whole benchmark (no start-up in the figures); its rate is measured
over windows of ``--window`` s, alternately without and with the live view (without, with, without,
with...: a drift of the shared machine's load falls on both). For each "with" window the live view
process is started, a Foxglove client (the independent one of the tests, in this process) connects
and subscribes to every channel it serves, as when someone watches, and ``--settle`` s pass (its
start-up: imports, discovery) before the window opens; after the window both stop, and the next
window opens ``--settle`` / 4 s later. The rate is frames per second between the first and the last
``strehl`` telemetry batch received in the window (LoopMonitor in this process, both cases). Also
printed: CPU of the live view process and of the loop's nodes during each window (% of one core), and
the live view's CPU as a share of the loop's: where the machine's load makes the rates noisy, a
first-order estimate of the cost when the loop is CPU-bound (it ignores wake-up delays).
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))

from graph_support import cpu_seconds  # noqa: E402
from soul_ao.config import load_config  # noqa: E402
from soul_ao.nodes.graph import LoopGraph, LoopMonitor  # noqa: E402
from soul_ao.nodes.ros_env import unique_domain_id  # noqa: E402
from soul_ao.system import SoulSystem  # noqa: E402


def watch(address: str, stop: threading.Event, counts: dict[str, int]) -> None:
    """A Foxglove client subscribed to every channel the live view advertises, until ``stop``."""
    from foxglove_client import FoxgloveClient

    with FoxgloveClient(address) as client:
        subscribed: set[str] = set()
        while not stop.is_set():
            new = [t for t in client.channels if t not in subscribed]
            if new:
                client.subscribe(new)
                subscribed.update(new)
            client.pump(0.2)
        counts.update({t: len(m) for t, m in client.messages.items()})


def window_rate(monitor: LoopMonitor, t0_ns: int, t1_ns: int) -> tuple[float, int]:
    """(frames/s, frames) between the first and last strehl batch received in [t0, t1]."""
    with monitor._lock:
        ends: dict[int, int] = {}
        for k, (_, received) in monitor.stamps["strehl"].items():
            if t0_ns <= received <= t1_ns:
                ends[received] = max(ends.get(received, k), k)     # a batch: its frames share the stamp
    if len(ends) < 2:
        return float("nan"), 0
    (ta, ka), (tb, kb) = min(ends.items()), max(ends.items())
    return (kb - ka) / ((tb - ta) * 1e-9), kb - ka


class LiveViewProcess:
    """The live view of ``graph`` as its own process, with a watching client, for one window."""

    def __init__(self, graph: LoopGraph, rate_hz: float) -> None:
        cmd = [sys.executable, "-m", "soul_ao.nodes.live_view", "--port", "0", "--rate", str(rate_hz), "--ros-args",
               "-r", f"__ns:={graph.namespace}", "--params-file", str(graph._params_file)]
        self.log = open(graph.log_dir / "live_view.log", "w+")
        self.process = subprocess.Popen(cmd, env=graph.env, stdout=self.log, stderr=subprocess.STDOUT,
                                        start_new_session=True)
        deadline = time.monotonic() + 120
        while not (m := re.search(r"serving (ws://\S+)", Path(self.log.name).read_text())):
            if time.monotonic() > deadline or self.process.poll() is not None:
                raise SystemExit(f"live_view did not start:\n{Path(self.log.name).read_text()}")
            time.sleep(0.1)
        self.stop_client, self.counts = threading.Event(), {}
        self.client = threading.Thread(target=watch, args=(m.group(1), self.stop_client, self.counts), daemon=True)
        self.client.start()

    def close(self) -> None:
        self.stop_client.set()
        self.client.join(10)
        os.killpg(self.process.pid, signal.SIGINT)
        try:
            self.process.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(10)
        self.log.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--window", type=float, default=10.0, help="seconds of each measurement window")
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--settle", type=float, default=12.0, help="seconds between starting the live view and its window")
    parser.add_argument("--rate", type=float, default=15.0, help="live view messages per topic per second")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    config = load_config(None, args.overrides)
    SoulSystem.build(config)                       # calibration cached before the graph starts
    print(f"machine: {os.cpu_count()} cores (shared, load average {os.getloadavg()[0]:.1f}); lock-step graph, "
          f"{config.wfs.model} WFS {config.wfs.n_subapertures}x{config.wfs.n_subapertures}, {config.modes.n_modes} "
          f"modes; windows of {args.window:g} s; live view at {args.rate:g} Hz with a Foxglove client subscribed to "
          "every channel", flush=True)
    domain = unique_domain_id(61)
    ns = f"/bench_live{os.getpid()}"
    results: dict[bool, list[float]] = {False: [], True: []}
    shares: list[float] = []                      # live view CPU / loop nodes' CPU, in the windows with it
    with LoopMonitor(["strehl"], namespace=ns, domain_id=domain, keep_values=False) as monitor, \
            LoopGraph(overrides=args.overrides, pacing="lockstep", domain_id=domain, namespace=ns) as graph:
        if not monitor.wait_for("strehl", 200, 300):
            raise SystemExit("the loop did not start:\n" + "\n".join(graph.log(n.name)[-500:] for n in graph.nodes))
        time.sleep(args.settle / 4)
        for i in range(2 * args.pairs):
            view = LiveViewProcess(graph, args.rate) if i % 2 else None
            if view:
                time.sleep(args.settle)
            pids = {n.name: n.pid for n in graph.nodes} | ({"live_view": view.process.pid} if view else {})
            cpu0 = {n: cpu_seconds(p) for n, p in pids.items()}
            t0, w0 = time.time_ns(), time.monotonic()
            time.sleep(args.window)
            t1, dt = time.time_ns(), time.monotonic() - w0
            cpu = {n: 100 * (cpu_seconds(p) - cpu0[n]) / dt for n, p in pids.items()}
            time.sleep(0.5)                               # the window's last batch arrives
            fps, frames = window_rate(monitor, t0, t1)
            results[bool(view)].append(fps)
            if view:
                shares.append(cpu["live_view"] / sum(c for n, c in cpu.items() if n != "live_view"))
            extra = ""
            if view:
                view.close()
                extra = f"; client received {sum(view.counts.values())} messages on {len(view.counts)} channels"
            print(f"window {i + 1}: {'with   ' if view else 'without'} live view: {fps:7.1f} frames/s ({frames} frames); "
                  "CPU % of a core: " + " ".join(f"{n}={c:.0f}" for n, c in cpu.items()) + extra, flush=True)
            time.sleep(args.settle / 4)
        if graph.poll():
            raise SystemExit(f"a node died: {graph.poll()}")
    without, with_view = np.mean(results[False]), np.mean(results[True])
    pairs = [w / wo for wo, w in zip(results[False], results[True])]
    print("ratio with/without per pair (windows side by side): " + ", ".join(f"{r:.3f}" for r in pairs)
          + f"; median {np.median(pairs):.3f}")
    print(f"mean without {without:.1f} frames/s, with {with_view:.1f} frames/s: the live view costs "
          f"{100 * (1 - with_view / without):.1f} % of the lock-step rate; spread of the windows without it: "
          f"{100 * (max(results[False]) - min(results[False])) / without:.1f} %; load average now "
          f"{os.getloadavg()[0]:.1f}")
    print(f"CPU: the live view used {100 * np.mean(shares):.1f} % of the CPU the loop's nodes used in the same windows")


if __name__ == "__main__":
    main()
