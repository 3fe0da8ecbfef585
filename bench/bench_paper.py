"""The paper's finding in the emulator: pure against leaky integrator on faint stars (Table 1, Fig. 7).

For each case of the paper's Table 1 that we run (R magnitude, loop rate, controlled modes), the same
seed (same turbulence, same noise) is run with the pure integrator and with the commissioning leaky
profile; prints long-exposure SR in H, high-order residual and actuator force rms, and the power
difference ((P_leaky - P_pure) / P_pure, power ~ sum of squared forces).

Usage: python bench/bench_paper.py [--frames N] [--model fast|pyramid]
"""

from __future__ import annotations

import argparse

import numpy as np

from soul_ao.config import load_config
from soul_ao.loop import LockstepLoop
from soul_ao.physics.controller import make_profile
from soul_ao.system import SoulSystem, make_controller
from soul_ao.threads import limit_blas_threads

CASES = [  # R, frame rate Hz, controlled modes, seeing
    (13.0, 500.0, 500, 0.6),
    (13.5, 500.0, 500, 0.6),
    (13.5, 500.0, 500, 1.0),
    (14.3, 250.0, 300, 0.6),
]


def run(system, profile: str, gain: float, frames: int, discard: int):
    config = system.config
    n = config.controller.n_controlled
    controller = make_controller(config, system.basis, system.wfs.interaction)
    controller.set_gains(*make_profile(profile, n, gain=gain))
    loop = LockstepLoop(system, controller, discard_frames=discard)
    summary = loop.run(frames)
    stats = loop.stats
    high = np.sqrt(stats.residual_sq_nm2[n // 2:n].sum() / stats.frames)
    return summary, high, stats.force_sq_n2 / stats.frames


def main() -> None:
    limit_blas_threads()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--model", default="fast")
    parser.add_argument("--gain", type=float, default=0.3)
    args = parser.parse_args()
    print(f"{'R':>5} {'Hz':>5} {'modes':>5} {'seeing':>6} | {'SR P.I.':>7} {'SR L.I.':>7} | "
          f"{'high P.I.':>9} {'high L.I.':>9} nm | {'force P.I.':>10} {'force L.I.':>10} mN | power")
    for magnitude, rate, modes, seeing in CASES:
        config = load_config(overrides=[f"guide_star.magnitude_r={magnitude}", f"loop.frame_rate_hz={rate}",
                                        f"controller.n_controlled={modes}", f"atmosphere.seeing_arcsec={seeing}",
                                        f"wfs.model={args.model}"])
        system = SoulSystem.build(config)
        discard = args.frames // 5
        pure, pure_high, pure_power = run(system, "integrator", args.gain, args.frames, discard)
        leaky, leaky_high, leaky_power = run(system, "commissioning", args.gain, args.frames, discard)
        print(f"{magnitude:5.1f} {rate:5.0f} {modes:5d} {seeing:6.1f} | {pure.long_exposure_strehl:7.3f} "
              f"{leaky.long_exposure_strehl:7.3f} | {pure_high:9.1f} {leaky_high:9.1f}    | "
              f"{pure.force_rms_n * 1e3:10.1f} {leaky.force_rms_n * 1e3:10.1f}    | "
              f"{(leaky_power - pure_power) / pure_power * 100:+.1f}%", flush=True)


if __name__ == "__main__":
    main()
