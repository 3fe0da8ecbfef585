"""SOUL's modal controller, eqs. (8)-(9), and the paper's gain profiles."""

from __future__ import annotations

import numpy as np
import pytest

from soul_ao.errors import NonFiniteError, ParameterError, ShapeError
from soul_ao.physics.controller import (
    COMMISSIONING_FLOOR,
    PROFILES,
    ModalController,
    commissioning_forgetting_factor,
    fitted_forgetting_factor,
    make_profile,
    piecewise_constant,
    pure_integrator,
    radial_order,
    validate_gains,
)
from soul_ao.physics.transfer import LoopModel, stability_limit_gain

N_MODES, N_SLOPES, N_ACT = 6, 10, 8


def _controller(gain=0.3, f=1.0, **kw) -> tuple[ModalController, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    b = rng.standard_normal((N_MODES, N_SLOPES))
    m2c = rng.standard_normal((N_ACT, N_MODES))
    return ModalController(b, m2c, gain, f, **kw), b, m2c


def test_step_matches_closed_form_for_constant_input() -> None:
    """Constant modal input u: m(k) = g u (1 - f^k) / (1 - f), and k g u for f = 1; c = M m."""
    g = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    f = np.array([1.0, 1.0, 0.99, 0.95, 0.9, 0.8])
    ctrl, b, m2c = _controller(g, f)
    s = np.random.default_rng(2).standard_normal(N_SLOPES)
    u = b @ s
    for k in range(1, 41):
        c = ctrl.step(s)
    # B and M are applied in float32 (as an RTC does): B s to float32 precision; the recursion on
    # the measured u is exact in float64.
    np.testing.assert_allclose(ctrl.modal_measurement, u, rtol=1e-5)
    measured = np.asarray(ctrl.modal_measurement)
    with np.errstate(divide="ignore", invalid="ignore"):
        expected = np.where(f == 1, k * g * measured, g * measured * (1 - f**k) / (1 - f))
    np.testing.assert_allclose(ctrl.modal_command, expected, rtol=1e-12)
    np.testing.assert_allclose(c, m2c @ expected, rtol=1e-5)


def test_gains_apply_per_mode_and_scale() -> None:
    """One frame from m = 0 gives m = gain_scale g_i (B s)_i mode by mode."""
    g = np.linspace(0.05, 0.3, N_MODES)
    ctrl, b, _ = _controller(g, 1.0, gain_scale=0.5)
    s = np.ones(N_SLOPES)
    ctrl.step(s)
    np.testing.assert_allclose(ctrl.modal_command, 0.5 * g * np.asarray(ctrl.modal_measurement), rtol=1e-12)
    np.testing.assert_allclose(ctrl.modal_measurement, b @ s, rtol=1e-5)      # B in float32


def test_uncontrolled_modes_and_open_loop() -> None:
    ctrl, b, _ = _controller(0.3, 0.99, n_controlled=4)
    s = np.ones(N_SLOPES)
    for _ in range(5):
        ctrl.step(s)
    assert np.all(ctrl.modal_command[4:] == 0) and np.all(ctrl.modal_command[:4] != 0)
    ctrl.open_loop()
    c = ctrl.step(s)
    assert np.all(c == 0) and np.all(ctrl.modal_command == 0)
    np.testing.assert_allclose(ctrl.modal_measurement, b @ s, rtol=1e-5)  # B s is still computed
    ctrl.close_loop()
    ctrl.step(s)
    np.testing.assert_allclose(ctrl.modal_command[:4], 0.3 * (b @ s)[:4], rtol=1e-5)
    ctrl.reset()
    assert np.all(ctrl.modal_command == 0)


GOOD_GAIN = np.full(N_MODES, 0.25)
GOOD_F = np.full(N_MODES, 0.99)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"gain": np.full(N_MODES - 1, 0.3), "forgetting_factor": GOOD_F}, "expected 6 values"),
        ({"gain": np.array([0.3, np.nan, 0.3, 0.3, 0.3, 0.3]), "forgetting_factor": GOOD_F}, "non-finite"),
        ({"gain": np.array([0.3, -0.1, 0.3, 0.3, 0.3, 0.3]), "forgetting_factor": GOOD_F}, "negative"),
        ({"gain": GOOD_GAIN, "forgetting_factor": np.array([1.0, 1.01, 1, 1, 1, 1])}, r"outside \(0, 1\]"),
        ({"gain": GOOD_GAIN, "forgetting_factor": np.array([1.0, 0.0, 1, 1, 1, 1])}, r"outside \(0, 1\]"),
        # The limit is 1 for f = 1 and a 2-frame delay.
        ({"gain": np.array([0.3, 0.3, 1.2, 0.3, 0.3, 0.3]), "forgetting_factor": GOOD_F}, "stability limit"),
        ({"gain": GOOD_GAIN, "gain_scale": 5.0}, "stability limit"),
        ({"gain": GOOD_GAIN, "gain_scale": np.inf}, "gain_scale"),
    ],
)
def test_bad_gain_sets_change_nothing(kwargs: dict, match: str) -> None:
    """A refused set leaves gains, forgetting factors and scale as they were, even its good parts."""
    ctrl, _, _ = _controller(0.3, 1.0)
    before = (ctrl.gain, ctrl.forgetting_factor, ctrl.gain_scale)
    with pytest.raises(ParameterError, match=match):
        ctrl.set_gains(**kwargs)
    np.testing.assert_array_equal(ctrl.gain, before[0])
    np.testing.assert_array_equal(ctrl.forgetting_factor, before[1])
    assert ctrl.gain_scale == before[2]


def test_unstable_gains_allowed_only_on_request() -> None:
    ctrl, _, _ = _controller(1.5, 1.0, allow_unstable=True)
    assert ctrl.gain[0] == 1.5
    with pytest.raises(ParameterError, match="stability limit"):
        validate_gains(np.full(3, 1.5), 1.0, n_modes=3, delay_frames=2)
    validate_gains(np.full(3, 1.9), 1.0, n_modes=3, delay_frames=1)  # below the 1-frame limit 2
    with pytest.raises(ParameterError, match="n_controlled"):
        ctrl.n_controlled = N_MODES + 1


def test_bad_inputs_refused() -> None:
    ctrl, _, _ = _controller()
    with pytest.raises(ShapeError, match="slopes"):
        ctrl.step(np.zeros(N_SLOPES + 1))
    s = np.ones(N_SLOPES)
    ctrl.step(s)
    before = ctrl.modal_command.copy()
    s[3] = np.nan
    with pytest.raises(NonFiniteError):
        ctrl.step(s)
    np.testing.assert_array_equal(ctrl.modal_command, before)
    with pytest.raises(ShapeError, match="modes_to_commands"):
        ModalController(np.zeros((4, 5)), np.zeros((3, 5)), 0.1, 1.0)


def test_radial_order() -> None:
    """Zernike orders without piston: tip/tilt 1, modes 3-5 order 2, 6-9 order 3, 495-527 order 31."""
    j = np.arange(1, 528)
    n = radial_order(j)
    assert list(n[:9]) == [1, 1, 2, 2, 2, 3, 3, 3, 3]
    # Order n holds n + 1 modes.
    counts = np.bincount(n)[1:]
    np.testing.assert_array_equal(counts, np.arange(2, 33))
    assert radial_order(500) == 31


def test_commissioning_profile() -> None:
    """Fig. 4: f = 1 for the first 50 modes, then non-increasing with radial order down to the floor."""
    f = commissioning_forgetting_factor(500)
    assert np.all(f[:50] == 1.0)
    assert np.all(np.diff(f) <= 0)
    assert f[-1] == pytest.approx(COMMISSIONING_FLOOR, abs=1e-15)
    # Linear in radial order: equal steps between consecutive orders after mode 50.
    orders = radial_order(np.arange(1, 501))
    per_order = np.array([f[orders == n][0] for n in range(radial_order(50), orders[-1] + 1)])
    np.testing.assert_allclose(np.diff(per_order), np.diff(per_order)[0], atol=1e-12)
    assert np.all(commissioning_forgetting_factor(40) == 1.0)


def test_fitted_profiles_match_paper_formulas() -> None:
    """Sec. 7.2 fits evaluated at x = 500 (1-based) against the closed forms."""
    x = 500
    assert fitted_forgetting_factor(500, "40x40_0.6")[x - 1] == pytest.approx(2 - np.exp((4.7e-4 * x) ** 2), rel=1e-14)
    assert fitted_forgetting_factor(500, "40x40_1.4")[x - 1] == pytest.approx(2 - np.exp((6.0e-4 * x) ** 2), rel=1e-14)
    assert fitted_forgetting_factor(500, "20x20")[x - 1] == pytest.approx(np.exp(-0.3 - 0.375), rel=1e-14)
    assert fitted_forgetting_factor(500, "10x10")[x - 1] == pytest.approx(np.exp(-0.75), rel=1e-14)
    # Seeing 1.4" forgets faster than 0.6" (paper: f decreases as seeing increases).
    assert np.all(fitted_forgetting_factor(500, "40x40_1.4") <= fitted_forgetting_factor(500, "40x40_0.6"))
    with pytest.raises(ParameterError, match="f <= 0"):
        fitted_forgetting_factor(2000, "40x40_0.6")


def test_soul_groups_and_registry() -> None:
    g, f = make_profile("soul_groups", 500)
    np.testing.assert_array_equal(g[[0, 29, 30, 99, 100, 199, 200, 499]], [0.55, 0.55, 0.45, 0.45, 0.40, 0.40, 0.35, 0.35])
    assert f[30] == 0.999996 and f[100] == 0.999365 and f[499] == 0.977895
    np.testing.assert_array_equal(piecewise_constant([2, 1], [1.0, 3.0]), [1.0, 1.0, 3.0])
    loop = LoopModel(delay_frames=2)
    for name in PROFILES:
        g, f = make_profile(name, 400)
        assert g.shape == f.shape == (400,)
        assert np.all(g < stability_limit_gain(f, loop)), name  # every profile is stable at d = 2
    g, f = pure_integrator(3, 0.2)
    assert np.all(f == 1) and np.all(g == 0.2)
    with pytest.raises(ParameterError, match="unknown gain profile"):
        make_profile("elephant", 10)
