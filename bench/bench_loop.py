"""Benchmark: ms per frame of each loop stage at SOUL scale, frames/s of the in-process loop, and its MVMs.

Usage: python bench/bench_loop.py [--frames N] [--models fast,pyramid,shack_hartmann] [--compare PATH]

Prints one table per WFS model: each stage's median ms/frame, the in-process loop's frames/s (with
the science PSF every ``science.psf_every_frames`` frames), the matrix-vector products (MVMs) that
loop makes per frame, each timed alone (the same operator and vector, called back to back: the matrix
stays in cache, so this is the floor), their sum, and the ratio of the loop's ms/frame to that sum.

``--compare PATH`` also runs the in-process loop of another checkout of soul_ao (e.g. the commit
before a change, ``git worktree add /tmp/base <commit>``): both loops are built once, each in its own
process, and runs of ``--frames`` frames alternate between them (ABBA order, ``--rounds`` each);
it prints both frames/s and their ratio: a before/after figure from one run.

Every figure is given on the wall clock and on the process's CPU clock: on a machine shared with
other jobs the CPU clock is the steadier one (it leaves out the time the process waits for a core;
memory-bandwidth contention still shows). Figures are medians on this machine: compare ratios
measured in one run, not absolute times across machines or runs.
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

# A checkout's in-process loop, kept running in a child process: each line on stdin asks for a run of
# that many frames, answered by one line [wall frames/s, CPU frames/s] (works with older checkouts).
FPS_CHILD = r"""
import json, sys, time
from soul_ao.config import load_config
from soul_ao.loop import LockstepLoop
from soul_ao.system import SoulSystem
from soul_ao.threads import limit_blas_threads
limit_blas_threads()
loop = LockstepLoop(SoulSystem.build(load_config(overrides=sys.argv[1:])))
loop.run(50)
print("ready", flush=True)
for line in sys.stdin:
    frames = int(line)
    cpu = time.process_time()
    wall = loop.run(frames).frames_per_s
    print(json.dumps([wall, frames / (time.process_time() - cpu)]), flush=True)
"""


def timed(function, *args):
    start = time.perf_counter()
    result = function(*args)
    return result, (time.perf_counter() - start) * 1e3


def time_alone_ms(operator, vector: np.ndarray, calls: int = 200, rounds: int = 3,
                  clock=time.perf_counter) -> float:
    """Median over rounds of the mean ms of ``operator @ vector`` called back to back."""
    for _ in range(20):
        operator @ vector
    means = []
    for _ in range(rounds):
        start = clock()
        for _ in range(calls):
            operator @ vector
        means.append((clock() - start) * 1e3 / calls)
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
    mvms.append(("wfs: positions -> modes", system.wfs.positions_to_modes, vec(asm.n_actuators), 1.0))
    if config.wfs.model == "fast":
        d = system.wfs.linear._interaction32
        mvms.append(("wfs: D (fast model)", d, vec(d.shape[1]), 1.0))
    else:
        mvms.append(("wfs: influence (mirror OPD)", asm._influence32, vec(asm.n_actuators), 1.0))
    controller = loop.controller
    mvms.append(("controller: B", controller._b, vec(controller.n_slopes), 1.0))
    mvms.append(("controller: M", controller._m2c, vec(controller.n_modes), 1.0))
    mvms.append(("asm: K (forces)", asm._stiffness32, vec(asm.n_actuators), 1.0))
    mvms.append(("science: influence (mirror OPD)", asm._influence32, vec(asm.n_actuators),
                 1.0 / config.science.psf_every_frames))
    return mvms


def mvm_chain_ms(mvms: list[tuple[str, object, np.ndarray, float]], frames: int, clock=time.perf_counter) -> float:
    """ms per frame of the loop's MVMs called in loop order, each at its rate per frame, and nothing else."""
    due = [0.0] * len(mvms)
    start = clock()
    for _ in range(frames):
        for k, (_, operator, vector, per_frame) in enumerate(mvms):
            due[k] += per_frame
            while due[k] >= 1.0 - 1e-9:
                operator @ vector
                due[k] -= 1.0
    return (clock() - start) * 1e3 / frames


def compare_fps(path: str, overrides: list[str], frames: int, rounds: int) -> tuple[np.ndarray, np.ndarray]:
    """Runs of ``frames`` frames alternating between this checkout's loop and ``path``'s, each kept
    running in its own process (built once); (wall, CPU) frames/s of each run."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    children = {}
    for tree in (here, path):
        env = dict(os.environ, PYTHONPATH=tree)
        child = subprocess.Popen([sys.executable, "-c", FPS_CHILD, *overrides], env=env, cwd=tree, text=True,
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        if child.stdout.readline().strip() != "ready":
            raise RuntimeError(f"the loop of {tree} did not start")
        children[tree] = child
    results: dict[str, list[list[float]]] = {here: [], path: []}
    try:
        for k in range(2 * rounds):
            # ABBA order: neither checkout always runs first after the other.
            tree = (here, path)[(k + k // 2) % 2]
            children[tree].stdin.write(f"{frames}\n")
            children[tree].stdin.flush()
            results[tree].append(json.loads(children[tree].stdout.readline()))
    finally:
        for child in children.values():
            child.stdin.close()
            child.wait()
    return np.array(results[here]), np.array(results[path])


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
    pupil = system.pupil.n_pixels
    print(f"\nWFS model {model}: pupil {pupil} px, {system.wfs.n_slopes} slopes, {system.basis.n_modes} modes, "
          f"{config.controller.n_controlled} controlled, {system.asm.n_actuators} actuators")
    for name, values in stage_ms.items():
        print(f"  {name:<11} {np.median(values):7.3f} ms/frame (p90 {np.percentile(values, 90):.3f})")
    total = sum(np.median(v) for v in stage_ms.values())
    print(f"  {'sum':<11} {total:7.3f} ms/frame")
    # Rounds of: the loop, its MVMs in loop order, its MVMs each alone, on the wall clock and on this
    # process's CPU clock (which a busy machine's other processes disturb less); ratios per round.
    in_process = LockstepLoop(system)
    in_process.run(20)
    mvms = loop_mvms(system, loop)
    rows = []
    for _ in range(rounds):
        row = []
        for clock in (time.perf_counter, time.process_time):
            start = clock()
            in_process.run(frames)
            loop_ms = (clock() - start) * 1e3 / frames
            chain = mvm_chain_ms(mvms, frames, clock)
            alone = [time_alone_ms(op, vector, clock=clock) for _, op, vector, _ in mvms]
            row += [loop_ms, chain, sum(ms * rate for ms, (_, _, _, rate) in zip(alone, mvms)), *alone]
        rows.append(row)
    rows = np.array(rows)
    n = 3 + len(mvms)
    median = np.median(rows, axis=0)
    print(f"  in-process loop (with science PSF every {config.science.psf_every_frames} frames), median of "
          f"{rounds} rounds of {frames} frames: {1e3 / median[0]:.0f} frames/s = {median[0]:.3f} ms/frame wall, "
          f"{median[n]:.3f} ms/frame CPU")
    print("  its matrix-vector products, each timed alone (float32 unless noted), wall | CPU ms:")
    for k, (name, operator, vector, per_frame) in enumerate(mvms):
        shape = "x".join(str(d) for d in operator.shape)
        sparse = f", {operator.nnz} non-zeros" if hasattr(operator, "nnz") else ""
        every = "" if per_frame == 1.0 else f" x {per_frame:.2f} per frame"
        print(f"    {name:<34} {shape:>9}{sparse}: {median[3 + k]:.4f} | {median[n + 3 + k]:.4f}{every}")
    for label, i in (("wall", 0), ("CPU", n)):
        alone_ratio = np.median(rows[:, i] / rows[:, i + 2])
        chain_ratio = np.median(rows[:, i] / rows[:, i + 1])
        print(f"  {label:>4}: sum of the MVMs alone {median[i + 2]:.3f} ms/frame, loop / MVM sum = {alone_ratio:.2f}; "
              f"the MVMs in loop order, nothing else (matrices leave the cache as in the loop) "
              f"{median[i + 1]:.3f} ms/frame, loop / MVM chain = {chain_ratio:.2f}")
    if compare:
        here, there = compare_fps(compare, OVERRIDES[model], frames, rounds)
        for label, i in (("wall", 0), ("CPU", 1)):
            print(f"  in-process frames/s ({label} clock), alternating runs: this checkout {np.median(here[:, i]):.0f} "
                  f"({', '.join(f'{v:.0f}' for v in here[:, i])}), {compare} {np.median(there[:, i]):.0f} "
                  f"({', '.join(f'{v:.0f}' for v in there[:, i])}): ratio of medians "
                  f"{np.median(here[:, i]) / np.median(there[:, i]):.2f}, median of paired ratios "
                  f"{np.median(here[:, i] / there[:, i]):.2f}")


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
