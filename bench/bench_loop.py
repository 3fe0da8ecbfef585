"""Benchmark: ms per frame of each loop stage at SOUL scale, and frames/s of the in-process loop.

Usage: python bench/bench_loop.py [--frames N] [--models fast,pyramid,shack_hartmann]
Prints one table per WFS model. Figures are medians over N frames on this machine: compare ratios
measured in one run, not absolute times across machines.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from soul_ao.config import load_config
from soul_ao.loop import LockstepLoop
from soul_ao.system import SoulSystem
from soul_ao.threads import limit_blas_threads

OVERRIDES = {"fast": [], "pyramid": ["wfs.model=pyramid"],
             "shack_hartmann": ["wfs.model=shack_hartmann", "wfs.pixels_per_subaperture=4"]}


def timed(function, *args):
    start = time.perf_counter()
    result = function(*args)
    return result, (time.perf_counter() - start) * 1e3


def bench_model(model: str, frames: int) -> None:
    config = load_config(overrides=OVERRIDES[model])
    system = SoulSystem.build(config)
    loop = LockstepLoop(system)
    for _ in range(20):                      # warm-up: caches, FFT plans
        loop.step()
    stage_ms: dict[str, list[float]] = {"turbulence": [], "wfs": [], "controller": [], "asm": []}
    for _ in range(frames):
        turbulence, t1 = timed(loop.turbulence.step)
        mirror = loop._held.pop(loop.frame)
        wfs, t2 = timed(loop.wfs.measure, turbulence, mirror.positions_nm)
        rtc, t3 = timed(loop.rtc.step, loop.frame, wfs.slopes)
        applied, t4 = timed(loop.asm.command, loop.frame, rtc.commands_nm)
        loop._held[applied.frame] = applied
        loop._held.setdefault(loop.frame + 1, mirror)
        loop.frame += 1
        for name, t in zip(stage_ms, (t1, t2, t3, t4)):
            stage_ms[name].append(t)
    summary = LockstepLoop(system).run(frames)
    pupil = system.pupil.n_pixels
    print(f"\nWFS model {model}: pupil {pupil} px, {system.wfs.n_slopes} slopes, {system.basis.n_modes} modes, "
          f"{config.controller.n_controlled} controlled, {system.asm.n_actuators} actuators")
    for name, values in stage_ms.items():
        print(f"  {name:<11} {np.median(values):7.3f} ms/frame (p90 {np.percentile(values, 90):.3f})")
    total = sum(np.median(v) for v in stage_ms.values())
    print(f"  {'sum':<11} {total:7.3f} ms/frame")
    print(f"  in-process loop (with science PSF every {config.science.psf_every_frames} frames): "
          f"{summary.frames_per_s:.0f} frames/s")


def main() -> None:
    limit_blas_threads()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--models", default="fast,pyramid,shack_hartmann")
    args = parser.parse_args()
    for model in args.models.split(","):
        bench_model(model, args.frames)


if __name__ == "__main__":
    main()
