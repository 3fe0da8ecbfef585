"""Benchmark: ms per frame of each loop stage at SOUL scale, frames/s of the in-process loop, and its MVMs.

Usage: python bench/bench_loop.py [--frames N] [--models fast,pyramid,shack_hartmann] [--compare PATH]

Prints one table per WFS model: each stage's median ms/frame, the in-process loop's frames/s (with
the science PSF every ``science.psf_every_frames`` frames), the matrix-vector products (MVMs) that
loop makes per frame, each timed alone (the same operator and vector, called back to back: the matrix
stays in cache, so this is the floor), their sum, and the ratio of the loop's ms/frame to that sum.

``--compare PATH`` also runs the in-process loop of another checkout of soul_ao (e.g. the commit
before a change, ``git worktree add /tmp/base <commit>``) in a subprocess, alternating rounds with
this checkout, and prints both frames/s and their ratio: a before/after figure from one run.

Figures are medians on this machine: compare ratios measured in one run, not absolute times across
machines or runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from soul_ao.config import load_config
from soul_ao.loop import LockstepLoop
from soul_ao.system import SoulSystem
from soul_ao.threads import limit_blas_threads

OVERRIDES = {"fast": [], "pyramid": ["wfs.model=pyramid"],
             "shack_hartmann": ["wfs.model=shack_hartmann", "wfs.pixels_per_subaperture=4"]}

# The in-process loop's frames/s for a checkout on sys.path (works with older checkouts too).
FPS_CHILD = r"""
import json, sys
from soul_ao.config import load_config
from soul_ao.loop import LockstepLoop
from soul_ao.system import SoulSystem
from soul_ao.threads import limit_blas_threads
limit_blas_threads()
loop = LockstepLoop(SoulSystem.build(load_config(overrides=sys.argv[3:])))
loop.run(50)
print(json.dumps([loop.run(int(sys.argv[1])).frames_per_s for _ in range(int(sys.argv[2]))]))
"""


def timed(function, *args):
    start = time.perf_counter()
    result = function(*args)
    return result, (time.perf_counter() - start) * 1e3


def time_alone_ms(operator, vector: np.ndarray, calls: int = 300, rounds: int = 5) -> float:
    """Median over rounds of the mean ms of ``operator @ vector`` called back to back."""
    for _ in range(20):
        operator @ vector
    means = []
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(calls):
            operator @ vector
        means.append((time.perf_counter() - start) * 1e3 / calls)
    return float(np.median(means))


def loop_mvms(system: SoulSystem, loop: LockstepLoop) -> list[tuple[str, object, np.ndarray, float]]:
    """(name, operator, vector, calls per frame) of every MVM of one in-process fast-model frame."""
    rng = np.random.default_rng(0)
    config, basis, asm = system.config, system.basis, system.asm

    def vec(size: int) -> np.ndarray:
        return rng.standard_normal(size).astype(np.float32)

    mvms = []
    atmosphere = loop.turbulence.atmosphere
    model = atmosphere._screens[0].model
    rows_per_frame = sum(layer.wind_speed_m_s for layer in atmosphere.layers) * atmosphere.frame_time_s \
        / atmosphere._pitch_m
    mvms.append(("turbulence: extrusion a (float64)", model.a, rng.standard_normal(model.a.shape[1]), rows_per_frame))
    mvms.append(("turbulence: extrusion b (float64)", model.b, rng.standard_normal(model.b.shape[1]), rows_per_frame))
    projection = basis._map_projection or basis._projection
    if len(projection) == 2:
        mvms.append(("turbulence: influence^T (sparse)", projection[1], vec(projection[1].shape[1]), 1.0))
    mvms.append(("turbulence: M^T / n_pix", projection[0], vec(projection[0].shape[1]), 1.0))
    if config.wfs.model == "fast":
        mvms.append(("wfs: positions -> modes", system.wfs.positions_to_modes, vec(asm.n_actuators), 1.0))
        d = system.wfs.linear._interaction32
        mvms.append(("wfs: D (fast model)", d, vec(d.shape[1]), 1.0))
    controller = loop.controller
    mvms.append(("controller: B", controller._b, vec(controller.n_slopes), 1.0))
    mvms.append(("controller: M", controller._m2c, vec(controller.n_modes), 1.0))
    mvms.append(("asm: K (forces)", asm._stiffness32, vec(asm.n_actuators), 1.0))
    mvms.append(("science: influence (mirror OPD)", asm._influence32, vec(asm.n_actuators),
                 1.0 / config.science.psf_every_frames))
    return mvms


def mvm_chain_ms(mvms: list[tuple[str, object, np.ndarray, float]], frames: int) -> float:
    """ms per frame of the loop's MVMs called in loop order, each at its rate per frame, and nothing else."""
    due = [0.0] * len(mvms)
    start = time.perf_counter()
    for _ in range(frames):
        for k, (_, operator, vector, per_frame) in enumerate(mvms):
            due[k] += per_frame
            while due[k] >= 1.0 - 1e-9:
                operator @ vector
                due[k] -= 1.0
    return (time.perf_counter() - start) * 1e3 / frames


def compare_fps(path: str, overrides: list[str], frames: int, rounds: int) -> tuple[list[float], list[float]]:
    """Alternate runs of the in-process loop: this checkout, then ``path``'s; frames/s of each."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    results: dict[str, list[float]] = {here: [], path: []}
    for _ in range(rounds):
        for tree in (here, path):
            env = dict(os.environ, PYTHONPATH=tree)
            out = subprocess.run([sys.executable, "-c", FPS_CHILD, str(frames), "1", *overrides], env=env,
                                 check=True, capture_output=True, text=True, cwd=tree)
            results[tree] += json.loads(out.stdout.strip().splitlines()[-1])
    return results[here], results[path]


def bench_model(model: str, frames: int, compare: str | None, rounds: int) -> None:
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
    in_process = LockstepLoop(system)
    in_process.run(20)
    fps = float(np.median([in_process.run(frames).frames_per_s for _ in range(rounds)]))
    pupil = system.pupil.n_pixels
    print(f"\nWFS model {model}: pupil {pupil} px, {system.wfs.n_slopes} slopes, {system.basis.n_modes} modes, "
          f"{config.controller.n_controlled} controlled, {system.asm.n_actuators} actuators")
    for name, values in stage_ms.items():
        print(f"  {name:<11} {np.median(values):7.3f} ms/frame (p90 {np.percentile(values, 90):.3f})")
    total = sum(np.median(v) for v in stage_ms.values())
    print(f"  {'sum':<11} {total:7.3f} ms/frame")
    print(f"  in-process loop (with science PSF every {config.science.psf_every_frames} frames): "
          f"{fps:.0f} frames/s = {1e3 / fps:.3f} ms/frame (median of {rounds} runs of {frames} frames)")
    mvms = loop_mvms(system, loop)
    print("  its matrix-vector products, each timed alone (float32 unless noted):")
    mvm_total = 0.0
    for name, operator, vector, per_frame in mvms:
        ms = time_alone_ms(operator, vector)
        mvm_total += ms * per_frame
        shape = "x".join(str(d) for d in operator.shape)
        sparse = f", {operator.nnz} non-zeros" if hasattr(operator, "nnz") else ""
        every = "" if per_frame == 1.0 else f" x {per_frame:.2f} per frame"
        print(f"    {name:<34} {shape:>9}{sparse}: {ms:.4f} ms{every}")
    print(f"  sum of the MVMs alone: {mvm_total:.3f} ms/frame; in-process loop / MVM sum = "
          f"{1e3 / fps / mvm_total:.2f}")
    chain = mvm_chain_ms(mvms, frames)
    print(f"  the same MVMs in loop order, nothing else (matrices leave the cache as in the loop): "
          f"{chain:.3f} ms/frame; in-process loop / MVM chain = {1e3 / fps / chain:.2f}")
    if compare:
        here, there = compare_fps(compare, OVERRIDES[model], frames, rounds)
        print(f"  in-process frames/s, alternating runs: this checkout {np.median(here):.0f} "
              f"({', '.join(f'{v:.0f}' for v in here)}), {compare} {np.median(there):.0f} "
              f"({', '.join(f'{v:.0f}' for v in there)}): ratio {np.median(here) / np.median(there):.2f}")


def main() -> None:
    limit_blas_threads()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--models", default="fast,pyramid,shack_hartmann")
    parser.add_argument("--rounds", type=int, default=3, help="in-process runs (and --compare rounds)")
    parser.add_argument("--compare", default=None, metavar="PATH",
                        help="another soul_ao checkout whose in-process loop runs alternately with this one")
    args = parser.parse_args()
    for model in args.models.split(","):
        bench_model(model, args.frames, args.compare, args.rounds)


if __name__ == "__main__":
    main()
