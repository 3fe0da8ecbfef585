"""The disturbances a real loop has (``disturbances:``): mis-registration, telescope vibrations,
optical-gain loss of the fast model, the daytime test. Each is off by default, and each does what
its physics says: a shifted mirror costs SR in proportion to the shift, a vibration line is
attenuated by the loop's rejection transfer function at its frequency, the pyramid's sensitivity
falls with the residual, the daytime ASM carries the turbulence in its own stroke and force.
"""

from __future__ import annotations

import numpy as np
import pytest

from soul_ao.config import load_config
from soul_ao.errors import ConfigError
from soul_ao.loop import LockstepLoop
from soul_ao.physics.optical_gain import OpticalGainModel, group_edges
from soul_ao.physics.transfer import LoopModel, rejection_tf
from soul_ao.physics.vibrations import VibrationLine, VibrationSource
from soul_ao.system import SoulSystem, bootstrap_residuals, make_vibrations, noiseless_sensor
from soul_ao.physics.optical_gain import measure_gains
from soul_ao.physics.calibration import reconstructor

SMALL = ["wfs.n_subapertures=20", "wfs.pupil_separation_subap=24", "wfs.detector_pixels=60",
         "modes.n_modes=150", "controller.n_controlled=120"]


def run(overrides, frames=500, discard=200):
    system = SoulSystem.build(load_config(None, SMALL + list(overrides)))
    loop = LockstepLoop(system, discard_frames=discard)
    return loop, loop.run(frames)


# --- configuration --------------------------------------------------------------------------------
@pytest.mark.parametrize("override, words", [
    ("disturbances.vibrations=[{mode: 1, frequency_hz: 600, amplitude_nm: 10}]", "Nyquist"),
    ("disturbances.vibrations=[{mode: 1, frequency_hz: 10, amplitude_nm: 10, damping: 1.0}]", "damping"),
    ("disturbances.vibrations=[{mode: 0, frequency_hz: 10, amplitude_nm: 10}]", "mode"),
    ("disturbances.vibrations=[{mode: 1, frequency_hz: 10}]", "amplitude_nm"),
    ("disturbances.misregistration.shift_x_subap=20", "shift_x_subap"),
    ("disturbances.misregistration.rotation_deg=.nan", "rotation_deg"),
    ("disturbances.optical_gain.residual_levels_nm=[50, 25]", "increasing"),
    ("disturbances.daytime.n_modes=700", "n_modes"),
    ("disturbances.daytime.colour=1", "unknown key"),
])
def test_bad_disturbance_settings_are_refused_by_name(override, words):
    with pytest.raises(ConfigError, match=words):
        load_config(None, [override])


def test_optical_gain_applies_to_the_fast_model_only():
    with pytest.raises(ConfigError, match="fast WFS model only"):
        load_config(None, ["disturbances.optical_gain.enabled=true", "wfs.model=pyramid"])


def test_defaults_are_off():
    d = load_config().disturbances
    assert not d.misregistration.active and d.vibrations == () and not d.optical_gain.enabled
    assert not d.daytime.enabled
    system = SoulSystem.build(load_config(None, SMALL))
    assert system.seen_asm is system.asm and system.optical_gain is None


# --- mis-registration -----------------------------------------------------------------------------
def test_misregistration_costs_sr_growing_with_the_shift_and_a_large_one_breaks_the_loop():
    strehl = {}
    for shift in (0.0, 0.3, 0.6):
        _, summary = run([f"disturbances.misregistration.shift_x_subap={shift}"])
        strehl[shift] = summary.long_exposure_strehl
    assert strehl[0.0] > strehl[0.3] > strehl[0.6], strehl
    assert strehl[0.0] - strehl[0.6] > 2 * (strehl[0.0] - strehl[0.3]) > 0      # grows faster than the shift
    # 1.5 sub-apertures: the interaction matrix no longer describes the WFS, the loop diverges and
    # the RTC's guard opens it, naming the divergence, once it has lasted safety.trip_frames frames
    loop, broken = run(["disturbances.misregistration.shift_x_subap=1.5"])
    assert broken.safety_trip is not None, broken.format()
    frame, reason = broken.safety_trip
    assert frame >= loop.config.safety.trip_frames and "loop diverging" in reason, broken.safety_trip
    assert broken.long_exposure_strehl < 0.5 * strehl[0.0], broken.format()


def test_a_rotated_mirror_is_rotated_rigidly_and_keeps_its_stiffness():
    system = SoulSystem(load_config(None, SMALL + ["disturbances.misregistration.rotation_deg=2.0"]))
    nominal, seen = system.asm, system.seen_asm
    angle = np.deg2rad(2.0)
    np.testing.assert_allclose(seen.x_m, np.cos(angle) * nominal.x_m - np.sin(angle) * nominal.y_m, atol=1e-12)
    np.testing.assert_allclose(seen.stiffness_n_per_m, nominal.stiffness_n_per_m, rtol=1e-9, atol=1e-6)


# --- vibrations -----------------------------------------------------------------------------------
@pytest.mark.parametrize("damping", [0.0, 0.05])
def test_a_vibration_line_has_its_rms_and_its_frequency(damping):
    source = VibrationSource([VibrationLine(1, 47.0, 30.0, damping)], 1e-3, seed=3)
    x = np.array([source.step()[0] for _ in range(40000)])
    assert x.std() == pytest.approx(30.0, rel=0.06)
    spectrum = np.abs(np.fft.rfft(x * np.hanning(x.size))) ** 2
    peak_hz = np.fft.rfftfreq(x.size, 1e-3)[spectrum.argmax()]
    assert peak_hz == pytest.approx(47.0, abs=1.0)


def test_the_loop_attenuates_a_tip_vibration_by_the_rejection_transfer_function():
    """Residual tip at the line's frequency / injected tip there = |RTF(f0)| (P.I., g = 0.4, d = 2).

    Lock-in at f0 over 2000 frames: the turbulence's broadband tip residual leaks ~0.1 % into the
    bin (measured), the modal cross-talk of a least-squares reconstructor on exact D is nil: 3 %.
    """
    for f0 in (20.0, 60.0):
        config = ["controller.profile=integrator", "controller.gain=0.4",
                  f"disturbances.vibrations=[{{mode: 1, frequency_hz: {f0}, amplitude_nm: 300}}]"]
        system = SoulSystem.build(load_config(None, SMALL + config))
        loop = LockstepLoop(system)
        tip = np.array([loop.step().wfs.residual_modes_nm[0] for _ in range(2200)], dtype=float)[200:]
        source = make_vibrations(system.config)
        injected = np.array([source.step()[0] for _ in range(2200)])[200:]
        phasor = np.exp(-2j * np.pi * f0 * np.arange(200, 2200) / 1000.0)
        measured = abs(np.mean(tip * phasor)) / abs(np.mean(injected * phasor))
        expected = abs(rejection_tf(f0, 0.4, 1.0, LoopModel(1000.0, 2)))
        assert measured == pytest.approx(expected, rel=0.03), (f0, measured, expected)
        # the line shows in the residual PSD at f0: above its neighbours
        psd = np.abs(np.fft.rfft(tip * np.hanning(tip.size))) ** 2
        freqs = np.fft.rfftfreq(tip.size, 1e-3)
        line = psd[np.abs(freqs - f0) < 1].max()
        assert line > 20 * np.median(psd[(np.abs(freqs - f0) > 5) & (np.abs(freqs - f0) < 30)])


def test_vibration_opd_and_modes_agree():
    system = SoulSystem.build(load_config(None, SMALL + [
        "disturbances.vibrations=[{mode: 2, frequency_hz: 13, amplitude_nm: 200}]", "atmosphere.seeing_arcsec=0.8"]))
    plain = LockstepLoop(SoulSystem.build(load_config(None, SMALL))).turbulence
    shaken = LockstepLoop(system).turbulence
    source = make_vibrations(system.config)
    for _ in range(5):
        a, b, value = plain.step(), shaken.step(), source.step()[0]
        difference = b.modes_nm.astype(float) - a.modes_nm.astype(float)
        assert difference[1] == pytest.approx(value, abs=1e-3 * 200)
        assert np.abs(np.delete(difference, 1)).max() < 1e-3 * 200


# --- daytime test ---------------------------------------------------------------------------------
def test_daytime_the_asm_carries_the_turbulence_and_the_light_path_is_flat():
    night_loop, _ = run(["controller.gain=0.0"], frames=30, discard=0)
    day_loop, _ = run(["controller.gain=0.0", "disturbances.daytime.enabled=true"], frames=0, discard=0)
    night = LockstepLoop(night_loop.system)
    for _ in range(30):
        n, d = night.step(), day_loop.step()
        assert not d.turbulence.opd_nm.any()                             # calibration source: flat
        # open loop: the WFS sees the night's turbulence modes, made by the mirror
        np.testing.assert_allclose(d.wfs.residual_modes_nm, n.turbulence.modes_nm, atol=0.02 * np.abs(
            n.turbulence.modes_nm).max())
        assert np.abs(d.mirror.forces_n).max() > 0 and not np.abs(n.mirror.forces_n).any()


def test_daytime_disturbance_counts_against_the_mirror_limits():
    limits = ["asm.stroke_limit_nm=300"]
    _, night = run(limits + ["controller.gain=0.0"], frames=50, discard=0)
    _, day = run(limits + ["controller.gain=0.0", "disturbances.daytime.enabled=true"], frames=50, discard=0)
    assert night.clipped_frames == 0 and day.clipped_frames == 50


# --- optical gain ---------------------------------------------------------------------------------
def test_optical_gain_model_interpolates_from_one_and_holds_beyond():
    model = OpticalGainModel(np.array([100.0, 200.0]), np.array([[0.8, 0.6], [0.4, 0.2]]), np.array([0, 2, 5]))
    np.testing.assert_allclose(model.mode_gains(0.0), 1.0)
    np.testing.assert_allclose(model.group_gains(50.0), [0.9, 0.8])
    np.testing.assert_allclose(model.group_gains(150.0), [0.6, 0.4])
    np.testing.assert_allclose(model.mode_gains(1000.0), [0.4, 0.4, 0.2, 0.2, 0.2])
    with pytest.raises(Exception, match="residual rms"):
        model.group_gains(float("nan"))


def test_optical_gain_falls_with_the_residual_and_predicts_held_out_residuals():
    config = load_config(None, SMALL + ["disturbances.optical_gain.enabled=true"])
    system = SoulSystem.build(config)
    model = system.optical_gain
    gains = model.gains[1:]
    assert np.all(gains[0] > 0.9)                                   # 25 nm: nearly linear
    assert np.all(np.diff(gains.mean(axis=1)) < 0)                  # falls with the residual
    assert gains[-1].max() < 0.5                                    # open loop: far from linear
    # held-out residuals (another atmosphere) at levels between the calibrated ones
    levels = [70.0, 140.0, 300.0]
    residuals = bootstrap_residuals(config, system.pupil, system.basis, 4, seed=77, levels_nm=levels)
    measured = measure_gains(noiseless_sensor(config, system.pupil), system.pupil.to_map, system.basis.modes_opd,
                             np.linalg.pinv(system.interaction), residuals, group_edges(150), seed=5)
    predicted = np.array([model.group_gains(level) for level in levels])
    assert np.abs(measured - predicted).max() < 0.12, (measured, predicted)


def test_optical_gain_lowers_the_fast_models_slopes_by_the_modelled_factor():
    config = SMALL + ["disturbances.optical_gain.enabled=true"]
    plain, _ = run([], frames=0)
    gained, _ = run(config, frames=0)
    a, b = plain.step(), gained.step()        # frame 0: open loop, same turbulence, same noise draws
    np.testing.assert_array_equal(a.wfs.residual_modes_nm, b.wfs.residual_modes_nm)
    expected = gained.system.optical_gain.mode_gains(b.wfs.residual_rms_nm)
    reconstructed = np.linalg.lstsq(gained.system.interaction, b.wfs.slopes.astype(float), rcond=None)[0]
    ratio = reconstructed[:20] / a.wfs.residual_modes_nm[:20]
    assert np.median(ratio) == pytest.approx(np.median(expected[:20]), rel=0.1)


# --- non-common-path aberrations ------------------------------------------------------------------
def test_ncpa_reference_offset_is_copied_into_the_residual_by_the_pure_integrator():
    """Reference slopes wrong by D a: the P.I. drives B s to 0, so the controlled modes' residual
    moves by B D a from the same run without the offset (same seed, a linear loop), and the science
    path carries the static aberration."""
    from soul_ao.system import ncpa_modes_nm
    loop, _ = run(["controller.profile=integrator", "disturbances.ncpa.rms_nm=150"], frames=0)
    plain, _ = run(["controller.profile=integrator"], frames=0)
    difference = np.array([loop.step().wfs.residual_modes_nm.astype(float) - plain.step().wfs.residual_modes_nm
                           for _ in range(400)])[200:]
    target = ncpa_modes_nm(loop.system.basis.variance_nm2, 150.0, loop.system.config.seed)
    assert np.sqrt(target @ target) == pytest.approx(150.0) and target[:2].tolist() == [0.0, 0.0]
    expected = reconstructor(loop.system.interaction, 120) @ (loop.system.interaction @ target)
    np.testing.assert_allclose(difference[:, :120].mean(axis=0), expected, atol=0.02 * 150.0)
    np.testing.assert_allclose(difference[:, 120:], 0.0, atol=1e-3)          # uncontrolled modes: untouched
    assert loop.run(0).long_exposure_strehl < plain.run(0).long_exposure_strehl - 0.1
