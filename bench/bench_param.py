"""Benchmark of ``soul-ao param``: wall time of one call as a user makes it (a new process).

Usage: python bench/bench_param.py [--calls 10] [--rate 50] [--pacing realtime] [--set key=value ...]
       [--baseline DIR]   (also time the soul_ao found in DIR, e.g. an older checkout: git archive;
                           its calls alternate with the direct ones)

Starts a small loop graph (20x20, 150 modes, fast WFS) in its own ROS domain, waits for its first
frames, then times ``soul-ao param get controller gain_scale`` run as a subprocess (Python start-up
included), ``--calls`` times each way:

- direct: the call's own DDS participant, discovered by the node first (``--direct``);
- gateway: through a :class:`soul_ao.nodes.param_gateway.ParamGateway` in this process, as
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
from soul_ao.nodes.param_gateway import ParamGateway  # noqa: E402
from soul_ao.nodes.ros_env import ros_environment, unique_domain_id  # noqa: E402
from soul_ao.system import SoulSystem  # noqa: E402

#: What a call should take on a quiet machine (issue 8 item 3) [s].
GOAL_S = 1.5
SMALL = ("wfs.n_subapertures=20", "wfs.pupil_separation_subap=24", "wfs.detector_pixels=60",
         "modes.n_modes=150", "controller.n_controlled=120")


def one_call(env: dict[str, str], extra: list[str], options: tuple[str, ...] = ("--timing",),
             cwd: str | None = None) -> tuple[float, float | None]:
    """Wall time of one ``soul-ao param get controller gain_scale`` process, and its discovery time."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "soul_ao.cli", "param", *options, *extra,
                           "get", "controller", "gain_scale"], env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=60)
    wall = time.perf_counter() - t0
    if done.returncode != 0 or "gain_scale" not in done.stdout:
        raise SystemExit(f"param call failed: {done.stdout}{done.stderr}")
    m = re.search(r"discovery of \S+ ([0-9.]+) s", done.stderr)
    return wall, float(m.group(1)) if m else None


def time_calls(env: dict[str, str], calls: int, extra: list[str]) -> tuple[list[float], list[float]]:
    walls, discovery = [], []
    for _ in range(calls):
        wall, seen = one_call(env, extra)
        walls.append(wall)
        if seen is not None:
            discovery.append(seen)
    return walls, discovery


def show(label: str, walls: list[float], discovery: list[float]) -> None:
    a = np.array(walls)
    print(f"{label:>8}: median {np.median(a):.3f} s, mean {a.mean():.3f} s, max {a.max():.3f} s, "
          f"{int((a > GOAL_S).sum())} of {a.size} calls over {GOAL_S:g} s: " + " ".join(f"{x:.2f}" for x in a))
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
                # Interleaved, one of each in turn, so that both see the same load. The baseline runs
                # in its own folder: ``python -m`` puts the working directory first on the path.
                base = os.path.abspath(args.baseline)
                pairs = [(one_call({**env, "PYTHONPATH": base}, [], (), cwd=base), one_call(env, ["--direct"]))
                         for _ in range(args.calls)]
                show("baseline", [b[0] for b, _ in pairs], [])
                show("direct", [d[0] for _, d in pairs], [d[1] for _, d in pairs if d[1] is not None])
                b, d = np.array([b[0] for b, _ in pairs]), np.array([d[0] for _, d in pairs])
                print(f"{'':>8}  baseline / direct: median {np.median(b) / np.median(d):.2f}, "
                      f"mean {b.mean() / d.mean():.2f}, max {b.max() / d.max():.2f}")
            else:
                show("direct", *time_calls(env, args.calls, ["--direct"]))
            with ParamGateway(run_request, domain_id=domain, nodes=[n.name for n in graph.nodes]):
                time.sleep(3.0)                      # up's gateway is discovered while the loop starts
                show("gateway", *time_calls(env, args.calls, []))
            print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
