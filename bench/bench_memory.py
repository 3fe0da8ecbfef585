"""Benchmark: peak RSS (VmHWM) of a process that builds one loop stage, as a node does.

Usage: python bench/bench_memory.py [--tree PATH] [--overrides key=value ...]
Each stage is built in a fresh subprocess: ``SoulSystem.build(config)`` (what every node calls), then
the stage (``TurbulenceStage``, ``WfsStage``, ``ControllerStage``, ``AsmStage``) and one frame through
it, then ``VmHWM`` is read from /proc/self/status. ``baseline`` builds nothing: the interpreter with
numpy, scipy and soul_ao imported. rclpy is not imported (a node adds its own ~40-60 MB on top).
The calibration cache must be warm (run ``soul-ao calibrate`` first), or the first stage pays for it.
``--tree PATH`` measures another checkout of soul_ao (e.g. the commit before a change).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

STAGES = ("baseline", "turbulence", "wfs", "controller", "asm", "all")

CHILD = r"""
import json, sys
import numpy as np
from soul_ao.config import load_config
from soul_ao.system import SoulSystem
from soul_ao import stages

def vm(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024

stage, overrides = sys.argv[1], sys.argv[2:]
config = load_config(overrides=overrides)
if stage != "baseline":
    system = SoulSystem.build(config)
    n, n_act = config.pupil_pixels, config.asm.n_actuators
    zeros = np.zeros(n_act, dtype=np.float32)
    if stage in ("turbulence", "all"):
        turbulence = stages.TurbulenceStage(system).step()
    if stage in ("wfs", "all"):
        frame = stages.TurbulenceFrame(0, np.zeros((n, n), np.float32), np.zeros(config.modes.n_modes, np.float32))
        slopes = stages.WfsStage(system).measure(frame, zeros).slopes
    if stage in ("controller", "all"):
        rtc = stages.ControllerStage(system)
        rtc.step(0, np.zeros(rtc.controller.n_slopes, np.float32))
    if stage in ("asm", "all"):
        asm = stages.AsmStage(system)
        asm.opd_map_nm(asm.command(0, zeros).positions_nm)
print(json.dumps({"stage": stage, "hwm_mb": vm("VmHWM"), "rss_mb": vm("VmRSS")}))
"""


def measure(stage: str, overrides: list[str], tree: str) -> dict:
    """Run the child in ``tree`` (``python -c`` puts the working directory first on sys.path)."""
    env = dict(os.environ, PYTHONPATH=tree)
    out = subprocess.run([sys.executable, "-c", CHILD, stage, *overrides], check=True, capture_output=True,
                         text=True, cwd=tree, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--overrides", nargs="*", default=[])
    parser.add_argument("--stages", default=",".join(STAGES))
    parser.add_argument("--tree", default=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                        help="the soul_ao checkout to measure (default: this one)")
    args = parser.parse_args()
    print(f"soul_ao from {args.tree}")
    print(f"{'stage':<11} {'peak RSS MB':>11} {'RSS MB':>8}")
    for stage in args.stages.split(","):
        r = measure(stage, args.overrides, os.path.abspath(args.tree))
        print(f"{stage:<11} {r['hwm_mb']:11.0f} {r['rss_mb']:8.0f}")


if __name__ == "__main__":
    main()
