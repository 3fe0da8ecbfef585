"""Benchmark of ``soul-ao param``: wall time of one call as a user makes it (a new process).

Usage: python bench/bench_param.py [--calls 10] [--rate 50] [--pacing realtime] [--set key=value ...]
       [--baseline DIR]   (also time the soul_ao found in DIR, e.g. an older checkout: git archive)

Starts a small loop graph (20x20, 150 modes, fast WFS) in its own ROS domain, waits for its first
frames, then times ``soul-ao param get controller gain_scale`` run as a subprocess (Python start-up
included), ``--calls`` times each way:

- direct: the call's own DDS participant, discovered by the node first (``--direct``);
- gateway: through a :class:`soul_ao.nodes.param_client.ParamGateway` in this process, as
  ``soul-ao up`` runs one (an already discovered participant).

Prints per-call times and median / max, and the direct calls' discovery time (``--timing``).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from soul_ao.commands.param import run_request  # noqa: E402
from soul_ao.config import load_config  # noqa: E402
from soul_ao.nodes.graph import LoopGraph, LoopMonitor  # noqa: E402
from soul_ao.nodes.param_client import ParamGateway  # noqa: E402
from soul_ao.nodes.ros_env import ros_environment, unique_domain_id  # noqa: E402
from soul_ao.system import SoulSystem  # noqa: E402

SMALL = ("wfs.n_subapertures=20", "wfs.pupil_separation_subap=24", "wfs.detector_pixels=60",
         "modes.n_modes=150", "controller.n_controlled=120")


def time_calls(env: dict[str, str], calls: int, extra: list[str], options: tuple[str, ...] = ("--timing",)
               ) -> tuple[list[float], list[float]]:
    walls, discovery = [], []
    for _ in range(calls):
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "soul_ao.cli", "param", *options, *extra,
                               "get", "controller", "gain_scale"], env=env, capture_output=True, text=True, timeout=60)
        walls.append(time.perf_counter() - t0)
        if done.returncode != 0 or "gain_scale" not in done.stdout:
            raise SystemExit(f"param call failed: {done.stdout}{done.stderr}")
        m = re.search(r"discovery of \S+ ([0-9.]+) s", done.stderr)
        if m:
            discovery.append(float(m.group(1)))
    return walls, discovery


def show(label: str, walls: list[float], discovery: list[float]) -> None:
    a = np.array(walls)
    print(f"{label:>8}: median {np.median(a):.3f} s, max {a.max():.3f} s over {a.size} calls: "
          + " ".join(f"{x:.2f}" for x in a))
    if discovery:
        d = np.array(discovery)
        print(f"{'':>8}  of which discovery: median {np.median(d):.3f} s, max {d.max():.3f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=10)
    parser.add_argument("--rate", type=float, default=50.0, help="loop rate in real time [Hz]")
    parser.add_argument("--pacing", default="realtime", choices=("realtime", "lockstep"))
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--baseline", metavar="DIR", help="also time the soul_ao package found in DIR (PYTHONPATH)")
    args = parser.parse_args()
    overrides = [*SMALL, f"loop.frame_rate_hz={args.rate:g}", *args.overrides]
    domain = unique_domain_id(301)
    with tempfile.TemporaryDirectory(prefix="bench_param_") as cache:
        os.environ["SOUL_AO_CACHE"] = cache
        SoulSystem.build(load_config(None, overrides))
        env = {**ros_environment(domain), "SOUL_AO_CACHE": cache}
        with LoopMonitor(("strehl",), domain_id=domain, keep_values=False) as monitor, \
                LoopGraph(overrides=overrides, domain_id=domain, pacing=args.pacing, env={"SOUL_AO_CACHE": cache}) as graph:
            if not monitor.wait_for("strehl", 20, 120):
                raise SystemExit("the graph did not start:\n" + graph.log("wfs_camera")[-2000:])
            print(f"graph: {args.pacing} at {args.rate:g} Hz (lockstep: as fast as it can), ROS domain {domain}, "
                  f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
            if args.baseline:
                show("baseline", *time_calls({**env, "PYTHONPATH": os.path.abspath(args.baseline)}, args.calls, [], ()))
            show("direct", *time_calls(env, args.calls, ["--direct"]))
            with ParamGateway(run_request, domain_id=domain, nodes=[n.name for n in graph.nodes]):
                time.sleep(3.0)                      # up's gateway is discovered while the loop starts
                show("gateway", *time_calls(env, args.calls, []))
            print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
