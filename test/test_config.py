"""Configuration: the default loads as SOUL; a malformed configuration is refused naming the key."""

from __future__ import annotations

import pytest

from soul_ao.config import load_config, parse_override
from soul_ao.errors import ConfigError
from soul_ao.physics.von_karman import r0_from_seeing


def test_default_is_soul(default_config):
    c = default_config
    assert c.telescope.diameter_m == 8.222 and c.telescope.obscuration == 0.111
    assert c.wfs.n_subapertures == 40 and c.wfs.detector_pixels == 120
    assert c.wfs.modulation_lambda_over_d == 3.0 and c.wfs.wavelength_nm == 750.0
    assert c.asm.n_actuators == 672 and c.controller.n_controlled == 500
    assert c.loop.delay_frames == 2 and len(c.atmosphere.layers) == 4
    assert sum(layer.weight for layer in c.atmosphere.layers) == pytest.approx(1.0)
    # 0.8" at 500 nm is r0 = 12.6 cm
    assert r0_from_seeing(c.atmosphere.seeing_arcsec) == pytest.approx(0.1263, abs=5e-4)


def test_overrides_and_second_file(tmp_path):
    extra = tmp_path / "faint.yaml"
    extra.write_text("guide_star:\n  magnitude_r: 14.3\nloop:\n  frame_rate_hz: 250.0\n")
    c = load_config(extra, ["controller.profile=integrator", "atmosphere.seeing_arcsec=1.0"])
    assert c.guide_star.magnitude_r == 14.3 and c.loop.frame_rate_hz == 250.0
    assert c.controller.profile == "integrator" and c.atmosphere.seeing_arcsec == 1.0
    assert c.asm.n_actuators == 672          # untouched keys keep the default


@pytest.mark.parametrize("override, key, reason", [
    ("asm.voltage=3", "asm.voltage", "unknown key"),
    ("loop.frame_rate_hz=fast", "loop.frame_rate_hz", "expected a number"),
    ("loop.frame_rate_hz=-5", "loop.frame_rate_hz", "must be > 0"),
    ("loop.delay_frames=1.5", "loop.delay_frames", "expected an integer"),
    ("wfs.model=curvature", "wfs.model", "must be one of"),
    ("detector.excess_noise=1", "detector.excess_noise", "true or false"),
    ("telescope.obscuration=1.2", "telescope.obscuration", "[0, 1)"),
    ("atmosphere.seeing_arcsec=.nan", "atmosphere.seeing_arcsec", "finite"),
    ("controller.n_controlled=650", "controller.n_controlled", "<= modes.n_modes"),
    ("modes.n_modes=700", "modes.n_modes", "< asm.n_actuators"),
    ("wfs.modulation_points=8", "wfs.modulation_points", "2 pi"),
    ("safety.residual_limit_nm=0", "safety.residual_limit_nm", "must be > 0 nm"),
    ("safety.residual_limit_nm=.nan", "safety.residual_limit_nm", "finite"),
    ("safety.command_limit_nm=-5", "safety.command_limit_nm", "must be > 0 nm"),
    ("safety.command_limit_nm=.inf", "safety.command_limit_nm", "finite"),
    ("safety.trip_frames=0", "safety.trip_frames", "must be >= 1"),
    ("safety.trip_frames=2.5", "safety.trip_frames", "expected an integer"),
    ("safety.limit_nm=3", "safety.limit_nm", "unknown key"),
])
def test_bad_values_are_refused_naming_the_key(override, key, reason):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[override])
    assert key in str(info.value) and reason in str(info.value)


def test_layer_weights_must_sum_to_one():
    layers = "[{altitude_m: 0.0, weight: 0.5, wind_speed_m_s: 5.0, wind_direction_deg: 0.0}]"
    with pytest.raises(ConfigError, match="sum to 1"):
        load_config(overrides=[f"atmosphere.layers={layers}"])


def test_malformed_files(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("loop: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="key=value"):
        parse_override("seed")
