"""The SOUL loop in one process: closed-loop physics, determinism, delay, the paper's faint-star finding."""

from __future__ import annotations

import numpy as np
import pytest

from soul_ao.config import load_config
from soul_ao.physics.controller import make_profile
from soul_ao.loop import LockstepLoop
from soul_ao.physics.science import marechal_strehl
from soul_ao.system import SoulSystem, make_controller


@pytest.fixture(scope="module")
def bright(cache):
    """The default configuration: R = 9, 0.8 arcsec, 1 kHz, fast WFS model, 500 controlled modes."""
    return SoulSystem.build(load_config(), cache)


def run(system, frames, discard, controller=None):
    loop = LockstepLoop(system, controller, discard_frames=discard)
    return loop, loop.run(frames)


def test_bright_star_closes_the_loop(bright):
    """With R = 9 the H-band SR is high, and bounded by the mirror's fitting error.

    The mirror cannot make shapes beyond its 600 KL modes; that fitting error alone (~80 nm rms
    here) limits H-band SR to ~0.9 (Marechal), so the closed-loop SR must fall between 0.7 and that
    bound, while the open loop's SR is below 1%.
    """
    loop, summary = run(bright, 600, 200)
    fitting_rms = np.sqrt(loop.stats.fitting_sq_nm2 / loop.stats.frames)
    bound = marechal_strehl(fitting_rms, 1650.0)
    assert 0.7 < summary.long_exposure_strehl <= bound * 1.05
    assert summary.marechal_strehl == pytest.approx(summary.long_exposure_strehl, abs=0.08)
    turbulence_rms = np.sqrt(loop.stats.turbulence_sq_nm2.sum() / loop.stats.frames)
    assert marechal_strehl(turbulence_rms, 1650.0) < 0.01          # open loop
    # low orders are corrected best: tip-tilt residual far below its turbulence
    assert summary.mode_range_rms_nm["1-2"] < 0.05 * np.sqrt(loop.stats.turbulence_sq_nm2[:2].sum() / loop.stats.frames)


def test_same_seed_same_run_bit_for_bit(bright):
    a = LockstepLoop(bright)
    b = LockstepLoop(bright)
    for _ in range(30):
        ra, rb = a.step(), b.step()
    assert np.array_equal(ra.wfs.slopes, rb.wfs.slopes)
    assert np.array_equal(ra.controller.commands_nm, rb.controller.commands_nm)
    other = SoulSystem.build(load_config(overrides=["seed=2"]), bright.cache)
    c = LockstepLoop(other)
    for _ in range(30):
        rc = c.step()
    assert not np.array_equal(ra.turbulence.opd_nm, rc.turbulence.opd_nm)


def test_loop_delay_is_exactly_the_configured_frames(bright):
    """x(k) = c(k - d): the mirror shape seen at frame k is the command computed d frames earlier."""
    loop = LockstepLoop(bright)
    results = [loop.step() for _ in range(12)]
    d = bright.config.loop.delay_frames
    assert d == 2
    for k in range(d):
        assert not results[k].mirror.positions_nm.any()
    for k in range(d, 12):
        assert results[k].mirror.frame == k
        assert np.array_equal(results[k].mirror.positions_nm, results[k - d].applied.positions_nm)
        assert results[k].mirror.positions_nm.any()


def test_faint_star_leaky_integrator_beats_pure_integrator(cache):
    """The paper's finding (Sec. 4, Table 1, Fig. 7): on a faint star the leaky integrator corrects high
    orders at least as well as the pure integrator and needs less actuator force (less power)."""
    config = load_config(overrides=["guide_star.magnitude_r=13.5", "loop.frame_rate_hz=500.0",
                                    "controller.gain=0.3"])      # a Table 1 case: R 13.5, 500 Hz, 500 modes
    system = SoulSystem.build(config, cache)
    n = config.controller.n_controlled
    pure = make_controller(config, system.basis, system.wfs.interaction)
    pure.set_gains(*make_profile("integrator", n, gain=0.3))
    leaky = make_controller(config, system.basis, system.wfs.interaction)        # commissioning profile
    assert leaky.forgetting_factor[-1] < 1.0 and np.all(pure.forgetting_factor == 1.0)
    pure_loop, pure_summary = run(system, 1500, 300, pure)
    leaky_loop, leaky_summary = run(system, 1500, 300, leaky)
    high = slice(300, 500)
    pure_high = pure_loop.stats.residual_sq_nm2[high].sum()
    leaky_high = leaky_loop.stats.residual_sq_nm2[high].sum()
    # Same seed for both runs: same turbulence and noise, a paired comparison.
    assert leaky_high < pure_high
    assert leaky_summary.force_rms_n < 0.97 * pure_summary.force_rms_n       # measured: -5% rms, -10% power
    assert leaky_summary.long_exposure_strehl >= pure_summary.long_exposure_strehl


def test_diffractive_pyramid_closes_the_loop(cache):
    """The science-grade model: the diffractive pyramid closes the loop on a bright star, with a
    larger residual than the linear model (optical gain loss and aliasing, which it leaves out)."""
    config = load_config(overrides=["wfs.model=pyramid"])
    system = SoulSystem.build(config, cache)
    loop, summary = run(system, 120, 60)
    fast_loop, fast_summary = run(SoulSystem.build(load_config(), cache), 120, 60)
    assert summary.long_exposure_strehl > 0.55
    assert summary.residual_rms_nm > fast_summary.residual_rms_nm


def test_shack_hartmann_closes_the_loop(cache):
    """A geometric 40x40 Shack-Hartmann (4 phase samples per sub-aperture) closes the loop too."""
    config = load_config(overrides=["wfs.model=shack_hartmann", "wfs.pixels_per_subaperture=4"])
    system = SoulSystem.build(config, cache)
    loop, summary = run(system, 250, 100)
    turbulence_rms = np.sqrt(loop.stats.turbulence_sq_nm2.sum() / loop.stats.frames)
    assert summary.residual_rms_nm < 0.1 * turbulence_rms
    assert summary.long_exposure_strehl > 0.4


def test_controller_refuses_bad_input_and_keeps_its_state(bright):
    """Wrong slope count, NaN slopes and NaN gains are refused naming the problem; nothing changes."""
    from soul_ao.errors import NonFiniteError, ParameterError, ShapeError

    loop = LockstepLoop(bright)
    for _ in range(5):
        loop.step()
    controller = loop.controller
    before = controller.modal_command.copy()
    gains = controller.gain.copy()
    with pytest.raises(ShapeError, match="slopes"):
        controller.step(np.zeros(10))
    nan_slopes = np.zeros(controller.n_slopes)
    nan_slopes[3] = np.nan
    with pytest.raises(NonFiniteError):
        controller.step(nan_slopes)
    bad = gains.copy()
    bad[7] = np.nan
    with pytest.raises(ParameterError):
        controller.set_gains(gain=bad)
    with pytest.raises(ParameterError):
        controller.set_gains(gain=gains[:10])
    assert np.array_equal(controller.modal_command, before) and np.array_equal(controller.gain, gains)


def test_fainter_star_and_noisier_detector_raise_the_fast_model_noise(bright):
    """Live noise settings as the WFS node applies them: slope noise follows eqs. (1)-(3)."""
    import dataclasses

    wfs = bright.wfs
    detector, photons = wfs.detector, wfs.photons
    base = wfs.linear.slope_noise_std.copy()
    try:
        wfs.set_magnitude(bright.config.guide_star.magnitude_r + 2.5)        # 10x fewer photons
        assert wfs.photons == pytest.approx(photons / 10)
        fainter = wfs.linear.slope_noise_std.copy()
        assert np.all(fainter > base)
        # photon-noise dominated at R = 9 with 0.5 e- read noise: sigma^2 ~ 1/N, so ~ sqrt(10) more
        assert np.median(fainter / base) == pytest.approx(np.sqrt(10), rel=0.15)
        wfs.detector = dataclasses.replace(detector, read_noise_e=5.0)
        wfs.set_magnitude(bright.config.guide_star.magnitude_r + 2.5)
        assert np.all(wfs.linear.slope_noise_std > fainter)
    finally:
        wfs.detector = detector
        wfs.set_magnitude(bright.config.guide_star.magnitude_r)
    assert np.array_equal(wfs.linear.slope_noise_std, base)


def test_asm_limits_clip_or_open_the_loop(cache):
    """The ASM never holds a shape beyond its limits: with `clip` the forces stay within the limit;
    with `open_loop` the first violation flattens the mirror and opens the loop (the paper's failed
    bootstrap at R = 14.3 is this event)."""
    limit = 0.02                                       # N: far below what the loop asks (~0.08 N rms)
    clip = SoulSystem.build(load_config(overrides=[f"asm.force_limit_n={limit}"]), cache)
    loop = LockstepLoop(clip)
    results = [loop.step() for _ in range(40)]
    assert any(r.applied.report.n_force_clipped for r in results)
    assert max(np.abs(r.mirror.forces_n).max() for r in results) <= limit * (1 + 1e-5)
    assert loop.controller.loop_closed

    opening = SoulSystem.build(load_config(overrides=[f"asm.force_limit_n={limit}", "asm.limit_action=open_loop"]),
                               cache)
    loop = LockstepLoop(opening)
    results = [loop.step() for _ in range(40)]
    k = opening.mirror.opened_at_frame
    assert k is not None and not loop.controller.loop_closed
    for r in results[k:]:
        assert not r.applied.positions_nm.any()                       # flat from the violation on
    assert not results[-1].mirror.positions_nm.any()
    summary = loop.run(1)
    assert summary.loop_opened_at_frame == k and "loop OPENED" in summary.format()


def test_each_stage_builds_only_what_it_uses(bright):
    """A node builds one stage: the ASM no KL basis, the turbulence source and the controller no WFS."""
    from soul_ao.stages import AsmStage, ControllerStage, TurbulenceStage

    config, cache = bright.config, bright.cache
    system = SoulSystem.build(config, cache)           # the calibration is in the cache: nothing built
    assert not {"asm", "basis", "wfs", "interaction", "mirror"} & set(vars(system))
    asm = SoulSystem.build(config, cache)
    stage = AsmStage(asm)
    stage.opd_map_nm(stage.command(0, np.zeros(asm.asm.n_actuators, dtype=np.float32)).positions_nm)
    assert "basis" not in vars(asm) and "wfs" not in vars(asm)
    turbulence = SoulSystem.build(config, cache)
    TurbulenceStage(turbulence).step()
    assert "wfs" not in vars(turbulence) and "mirror" not in vars(turbulence)
    controller = SoulSystem.build(config, cache)
    ControllerStage(controller).step(0, np.zeros(bright.wfs.n_slopes, dtype=np.float32))
    assert "wfs" not in vars(controller) and "mirror" not in vars(controller)
    assert np.array_equal(controller.interaction, bright.wfs.interaction)
