"""The RTC's divergence guard: an unstable loop is opened and the mirror flattened, a stable one never.

In process (:class:`soul_ao.loop.LockstepLoop`), on a small system: a gain far beyond the stability
limit of the 2-frame delay makes the closed loop grow exponentially; the guard must open it after
``safety.trip_frames`` frames beyond its limits, the mirror must be flat ``d`` frames later and the
residual must fall back to the open-loop turbulence (bounded), where without the guard it keeps
growing. The stable default loop must never trip.
"""

from __future__ import annotations

import numpy as np
import pytest

from soul_ao.config import SafetyConfig, load_config
from soul_ao.loop import LockstepLoop
from soul_ao.physics.safety import DivergenceGuard
from soul_ao.system import SoulSystem

SMALL = ("wfs.n_subapertures=10", "modes.n_modes=60", "controller.n_controlled=50", "wfs.model=fast")
UNSTABLE_GAIN_SCALE = 4.0       # g = 1.6 with the default 0.4: beyond the z^-2 loop's limit (~0.6-1)


def test_guard_trips_after_trip_frames_in_a_row_and_rearms():
    guard = DivergenceGuard(residual_limit_nm=100.0, command_limit_nm=50.0, trip_frames=3)
    small, big = np.full(4, 10.0), np.full(4, 1000.0)
    assert guard.check(big, small) is None and guard.check(big, small) is None
    assert guard.check(small, small) is None                  # back inside: the count starts again
    assert [guard.check(small, big) for _ in range(2)] == [None, None]
    reason = guard.check(small, big)                           # commands rms 1000 > 50, third frame in a row
    assert reason is not None and "commands 1000 nm rms (limit 50)" in reason and "3 frames" in reason
    guard.check(big, small)
    guard.rearm()
    assert guard.check(big, small) is None and guard.frames_beyond == 1
    with pytest.raises(ValueError):
        DivergenceGuard(0.0, 1.0, 1)


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("SOUL_AO_CACHE", str(tmp_path_factory.mktemp("safety-calibration")))
    try:
        yield lambda overrides=(): SoulSystem.build(load_config(None, [*SMALL, *overrides]))
    finally:
        mp.undo()


def unstable_loop(system, overrides=()) -> LockstepLoop:
    loop = LockstepLoop(system(overrides))
    loop.controller.allow_unstable = True
    loop.controller.set_gains(gain_scale=UNSTABLE_GAIN_SCALE)
    return loop


def residual_rms(loop: LockstepLoop, n: int) -> np.ndarray:
    return np.array([loop.step().wfs.residual_rms_nm for _ in range(n)])


def test_unstable_loop_is_opened_and_the_mirror_flattened(system):
    loop = unstable_loop(system)
    results = [loop.step() for _ in range(400)]
    assert loop.safety_trip is not None, "the diverging loop was not caught"
    k, reason = loop.safety_trip
    assert "loop diverging" in reason and not loop.controller.loop_closed
    trip_frames = loop.config.safety.trip_frames
    # the guard counted trip_frames frames beyond a limit just before k
    measured = np.array([np.sqrt((r.controller.modal_measurement_nm.astype(float) ** 2).sum()) for r in results])
    commanded = np.array([np.sqrt((r.controller.commands_nm.astype(float) ** 2).mean()) for r in results])
    beyond = (measured > loop.config.safety.residual_limit_nm) | (commanded > loop.config.safety.command_limit_nm)
    assert beyond[k - trip_frames + 1:k + 1].all() and not beyond[:k - trip_frames + 1].all()
    d = loop.config.loop.delay_frames
    assert np.all(results[k].controller.commands_nm == 0) and np.all(results[k + d].mirror.positions_nm == 0)
    assert np.all(results[-1].mirror.positions_nm == 0)                 # held open: re-closing is the operator's
    opened = np.array([r.wfs.residual_rms_nm for r in results[k + d + 5:]])
    assert opened.max() < 5 * loop.config.safety.residual_limit_nm       # bounded: the open-loop turbulence
    summary = loop.run(1)
    assert f"safety: loop OPENED at frame {k}" in summary.format()


def test_without_the_guard_the_same_loop_keeps_diverging(system):
    """The property the guard is for: the same unstable loop, with limits it never reaches, runs away."""
    loop = unstable_loop(system, ["safety.residual_limit_nm=1.0e+12", "safety.command_limit_nm=1.0e+12"])
    rms = residual_rms(loop, 400)
    assert loop.safety_trip is None and loop.controller.loop_closed
    assert rms[-50:].mean() > 2 * SafetyConfig().residual_limit_nm        # held at the mirror's stroke limit


def test_a_stable_loop_never_trips(system):
    loop = LockstepLoop(system())
    rms = residual_rms(loop, 400)
    assert loop.safety_trip is None and loop.controller.loop_closed
    assert rms[100:].max() < loop.config.safety.residual_limit_nm
