"""Loop transfer functions: the paper's phase margins and classic stability results."""

from __future__ import annotations

import numpy as np
import pytest

from soul_ao.errors import ParameterError
from soul_ao.physics.transfer import (
    LoopModel,
    closed_loop_poles,
    is_stable,
    margins,
    noise_propagation,
    noise_tf,
    open_loop,
    plant,
    rejection_bandwidth_hz,
    rejection_tf,
    stability_limit_gain,
)

PAPER_LOOP = LoopModel(frame_rate_hz=1000.0, delay_frames=2.5)  # "pure delay of 2.5 ms", T = 1 ms


def test_paper_phase_margins() -> None:
    """Paper Sec. 3: g = 0.5 gives 34 deg (integrator) and 44 deg (f = 0.9), 10 deg more."""
    pm_integrator = margins(0.5, 1.0, PAPER_LOOP).phase_margin_deg
    pm_leaky = margins(0.5, 0.9, PAPER_LOOP).phase_margin_deg
    assert pm_integrator == pytest.approx(34.0, abs=0.5)          # the paper's numbers, not the code's 33.9
    assert pm_leaky == pytest.approx(44.0, abs=0.5)               # and 43.7
    assert pm_leaky - pm_integrator == pytest.approx(10.0, abs=0.5)


def test_phase_margin_is_read_at_unit_loop_gain() -> None:
    """At the reported crossover |L| = 1 and 180 + arg L equals the phase margin."""
    m = margins(0.5, 0.9, PAPER_LOOP)
    loop_value = open_loop(m.crossover_hz, 0.5, 0.9, PAPER_LOOP)
    assert abs(loop_value) == pytest.approx(1.0, abs=1e-9)
    assert 180 + np.degrees(np.angle(loop_value)) == pytest.approx(m.phase_margin_deg, abs=1e-6)


@pytest.mark.parametrize(("delay", "limit"), [(1, 2.0), (2, 1.0), (3, (np.sqrt(5) - 1) / 2)])
def test_integrator_stability_limit(delay: int, limit: float) -> None:
    """Classic: a pure integrator with z^-d is stable up to g = 2 (d=1), 1 (d=2), 0.618 (d=3)."""
    loop = LoopModel(1000.0, delay)
    g_max = stability_limit_gain(1.0, loop)
    assert g_max == pytest.approx(limit, rel=1e-9)
    assert is_stable(0.999 * g_max, 1.0, loop)
    assert not is_stable(1.001 * g_max, 1.0, loop)


def test_stability_limit_matches_poles_for_leaky_integrators() -> None:
    """The vectorised limit puts the largest closed-loop pole on the unit circle (to 1e-6)."""
    f = np.linspace(0.5, 1.0, 11)
    for loop in (LoopModel(1000.0, 2), PAPER_LOOP):
        g_max = stability_limit_gain(f, loop)
        radius = np.abs(closed_loop_poles(g_max, f, loop)).max(axis=-1)
        np.testing.assert_allclose(radius, 1.0, atol=1e-6)
        assert is_stable(0.999 * g_max, f, loop)
        # Smaller f is more stable (paper Sec. 3): the limit never decreases as f decreases.
        assert np.all(np.diff(g_max) <= 1e-12)


def test_gain_margin_consistent_with_limit() -> None:
    """Gain margin = 20 log10(g_limit / g): 6.02 dB for g = 1 with a 1-frame integrator."""
    m = margins(1.0, 1.0, LoopModel(1000.0, 1))
    assert m.gain_margin_db == pytest.approx(20 * np.log10(2.0), abs=1e-9)
    assert m.phase_crossover_hz == pytest.approx(500.0)  # at Nyquist


def test_rtf_plus_ntf_is_one() -> None:
    freq = np.linspace(0, 500, 257)
    total = rejection_tf(freq, 0.4, 0.95, PAPER_LOOP) + noise_tf(freq, 0.4, 0.95, PAPER_LOOP)
    np.testing.assert_allclose(total, 1.0, atol=1e-12)


@pytest.mark.parametrize("f", [0.9, 0.99, 1.0])
def test_rtf_at_dc(f: float) -> None:
    """A leaky integrator leaves |RTF(0)| = (1-f)/(1-f+g), not 0; the integrator rejects DC fully."""
    g = 0.5
    assert abs(rejection_tf(0.0, g, f, PAPER_LOOP)) == pytest.approx((1 - f) / (1 - f + g), abs=1e-12)


def test_noise_propagation_closed_form_and_integral() -> None:
    """Integrator with 1-frame delay: g/(2-g); and equals (1/pi) int_0^pi |NTF|^2 d(wT)."""
    loop1 = LoopModel(1000.0, 1)
    for g in (0.1, 0.5, 1.5):
        assert noise_propagation(g, 1.0, loop1) == pytest.approx(g / (2 - g), rel=1e-10)
    freq = (np.arange(200_000) + 0.5) / 200_000 * 500.0  # midpoint rule on (0, Nyquist)
    integral = np.mean(np.abs(noise_tf(freq, 0.5, 0.9, PAPER_LOOP)) ** 2)
    assert noise_propagation(0.5, 0.9, PAPER_LOOP) == pytest.approx(integral, rel=1e-6)
    # f < 1 propagates less noise (paper: f acts on the low temporal frequencies).
    assert noise_propagation(0.5, 0.9, PAPER_LOOP) < noise_propagation(0.5, 1.0, PAPER_LOOP)
    assert noise_propagation(2.5, 1.0, loop1) == np.inf


def test_rejection_bandwidth() -> None:
    """|RTF| = 1 at the bandwidth; a smaller f widens it (paper Sec. 3: f increases the bandwidth)."""
    bw_int = rejection_bandwidth_hz(0.5, 1.0, PAPER_LOOP)
    bw_leaky = rejection_bandwidth_hz(0.5, 0.9, PAPER_LOOP)
    assert abs(rejection_tf(bw_int, 0.5, 1.0, PAPER_LOOP)) == pytest.approx(1.0, abs=1e-9)
    assert np.all(np.abs(rejection_tf(np.linspace(0, bw_int * 0.999, 50), 0.5, 1.0, PAPER_LOOP)) < 1)
    assert bw_leaky > bw_int
    # A larger gain widens the bandwidth too.
    assert rejection_bandwidth_hz(0.3, 1.0, PAPER_LOOP) < bw_int


def test_plant_model() -> None:
    """Integer delays are z^-d; a fractional delay interpolates linearly between neighbours."""
    z = np.exp(1j * np.linspace(0.1, 3.0, 7))
    np.testing.assert_allclose(plant(z, 2), z**-2, atol=1e-14)
    np.testing.assert_allclose(plant(z, 2.5), 0.5 * z**-2 + 0.5 * z**-3, atol=1e-14)
    assert plant(1.0, 2.5) == pytest.approx(1.0)  # unit DC gain


def test_bad_inputs_refused() -> None:
    with pytest.raises(ParameterError, match="delay_frames"):
        LoopModel(1000.0, -1)
    with pytest.raises(ParameterError, match="forgetting_factor"):
        stability_limit_gain(1.2, PAPER_LOOP)
    with pytest.raises(ParameterError, match="forgetting_factor"):
        stability_limit_gain(np.nan, PAPER_LOOP)
