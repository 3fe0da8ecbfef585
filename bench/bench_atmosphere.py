"""Benchmark: ms per Atmosphere.step() for the 4-layer SOUL atmosphere at 80 and 160 pupil pixels.

Run: ``python bench/bench_atmosphere.py``. Prints construction time, mean and 99th-percentile step
time over 5,000 frames at 1 kHz (row extrusion is amortised over frames, so the mean is the figure
that matters for a real-time loop; the percentile shows the cost of the frames that extrude a row).
"""

from __future__ import annotations

import time

import numpy as np

from soul_ao.physics.atmosphere import SOUL_LAYERS, SOUL_OUTER_SCALE_M, SOUL_SEEING_ARCSEC, Atmosphere
from soul_ao.physics.pupil import Pupil


def bench(n_pixels: int, n_frames: int = 5000) -> None:
    """Print the timings for one pupil sampling."""
    pupil = Pupil(n_pixels=n_pixels)
    start = time.perf_counter()
    atmosphere = Atmosphere(pupil, seeing_arcsec=SOUL_SEEING_ARCSEC, outer_scale_m=SOUL_OUTER_SCALE_M,
                            layers=SOUL_LAYERS, frame_time_s=1e-3, seed=1)
    build_s = time.perf_counter() - start
    for _ in range(200):  # warm-up
        atmosphere.step()
    times = np.empty(n_frames)
    for k in range(n_frames):
        t0 = time.perf_counter()
        atmosphere.step()
        times[k] = time.perf_counter() - t0
    print(f"n_pixels={n_pixels:4d}  4 layers  build {build_s:5.2f} s  step mean {times.mean() * 1e3:.3f} ms"
          f"  median {np.median(times) * 1e3:.3f} ms  p99 {np.percentile(times, 99) * 1e3:.3f} ms")


if __name__ == "__main__":
    for n in (80, 160):
        bench(n)
