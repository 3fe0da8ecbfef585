"""Benchmark of the RTC: controller step at SOUL's size and the stability check of 500 modes.

Prints ms per frame for ``ModalController.step`` (500 modes x 2500 slopes, 672 actuators) and the
time of a 500-mode gain validation (uncached: 500 distinct forgetting factors; then cached).
Run: ``python bench/bench_controller.py``.
"""

from __future__ import annotations

import time

import numpy as np

from soul_ao.physics import transfer
from soul_ao.physics.controller import ModalController, make_profile, validate_gains

N_MODES, N_SLOPES, N_ACT = 500, 2500, 672


def _median_ms(func, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        func()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def main() -> None:
    rng = np.random.default_rng(0)
    b = rng.standard_normal((N_MODES, N_SLOPES))
    m2c = rng.standard_normal((N_ACT, N_MODES))
    gain, forgetting = make_profile("soul_groups", N_MODES)
    ctrl = ModalController(b, m2c, gain, forgetting)
    slopes = rng.standard_normal(N_SLOPES)
    for _ in range(50):
        ctrl.step(slopes)
    step_ms = _median_ms(lambda: ctrl.step(slopes), 2000)
    print(f"controller step {N_MODES} modes x {N_SLOPES} slopes -> {N_ACT} actuators: {step_ms:.3f} ms/frame")

    g, f = make_profile("fit_40x40_0.6", N_MODES)  # 500 distinct forgetting factors

    def uncached() -> None:
        transfer._LIMIT_CACHE.clear()
        validate_gains(g, f, n_modes=N_MODES, delay_frames=2)

    print(f"stability check, 500 modes, 500 distinct f (uncached): {_median_ms(uncached, 20):.2f} ms")
    print(
        "stability check, 500 modes (cached): "
        f"{_median_ms(lambda: validate_gains(g, f, n_modes=N_MODES, delay_frames=2), 200):.3f} ms"
    )

    def set_gains() -> None:
        ctrl.set_gains(gain=gain, forgetting_factor=forgetting)

    print(f"set_gains, 500 modes (soul_groups, cached): {_median_ms(set_gains, 200):.3f} ms")


if __name__ == "__main__":
    main()
