"""Milliseconds per frame of the wavefront sensors and the EMCCD read-out (median of repeats).

Run: ``python bench/bench_wfs.py``. The machine is shared and noisy: trust ratios more than absolute
times. The diffractive pyramid's target is < 20 ms per frame (50 frames/s) at 2 px per sub-aperture.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from soul_ao.physics.detector import EMCCD
from soul_ao.physics.pupil import Pupil
from soul_ao.physics.pyramid import PyramidWFS
from soul_ao.physics.shack_hartmann import ShackHartmannWFS


def ms_per_call(function: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``function()`` in ms, after one warm-up call."""
    function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def main() -> None:
    rng = np.random.default_rng(0)
    ccd = EMCCD(read_noise_e=0.5, excess_noise=True, background_photons_per_pixel_frame=0.1)
    for pixels_per_subap, repeats in ((2, 50), (4, 10)):
        pupil = Pupil(n_pixels=40 * pixels_per_subap)
        wfs = PyramidWFS(pupil)
        opd = 50.0 * rng.standard_normal(pupil.mask.shape)
        noiseless = ms_per_call(lambda: wfs.measure(opd, 1e4), repeats)
        noisy = ms_per_call(lambda: wfs.measure(opd, 1e4, ccd, rng), repeats)
        print(
            f"pyramid measure, {pixels_per_subap} px/subap ({pupil.n_pixels} px pupil, FFT {wfs.fft_size}, "
            f"{wfs.modulation_points} modulation points): {noiseless:.2f} ms noiseless, "
            f"{noisy:.2f} ms with EMCCD"
        )
    pupil = Pupil(n_pixels=160)
    sh = ShackHartmannWFS(pupil)
    opd = 50.0 * rng.standard_normal(pupil.mask.shape)
    print(f"shack-hartmann measure, 160 px pupil: {ms_per_call(lambda: sh.measure(opd), 200):.3f} ms")
    frame = np.full((120, 120), 2.0)
    print(f"EMCCD read, 120x120: {ms_per_call(lambda: ccd.read(frame, rng), 200):.3f} ms")


if __name__ == "__main__":
    main()
