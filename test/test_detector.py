"""Photon budget and EMCCD noise: the detector behind the paper's eq. (3)."""

from __future__ import annotations

import numpy as np
import pytest

from soul_ao.errors import NonFiniteError, ParameterError
from soul_ao.physics.detector import (
    EMCCD,
    R_BAND_ZERO_POINT_PHOTONS_S_M2_NM,
    SOUL_WFS_BANDWIDTH_NM,
    SOUL_WFS_THROUGHPUT,
    photons_per_frame,
)
from soul_ao.physics.pupil import Pupil


def test_r_band_zero_point_is_bessell_in_photons() -> None:
    # 2.18e-11 W m^-2 nm^-1 at 640 nm is 7.0e7 photons s^-1 m^-2 nm^-1 (within 1%).
    assert R_BAND_ZERO_POINT_PHOTONS_S_M2_NM == pytest.approx(7.0e7, rel=0.01)
    one = photons_per_frame(0.0, bandwidth_nm=1.0, area_m2=1.0, throughput=1.0, frame_time_s=1.0)
    assert one == pytest.approx(R_BAND_ZERO_POINT_PHOTONS_S_M2_NM, rel=1e-12)


def test_photons_scale_with_magnitude_area_band_throughput_and_time() -> None:
    area = Pupil().area_m2
    base = photons_per_frame(10.0, area_m2=area, frame_time_s=1e-3)
    # SOUL defaults (300 nm, 0.32): a 10 mag star on LBT's 52.6 m^2 gives ~3.5e4 photons per ms.
    assert base == pytest.approx(
        R_BAND_ZERO_POINT_PHOTONS_S_M2_NM * 1e-4 * SOUL_WFS_BANDWIDTH_NM * area * SOUL_WFS_THROUGHPUT * 1e-3,
        rel=1e-12,
    )
    assert 3.3e4 < base < 3.7e4
    # 5 magnitudes = a factor 100 in flux; each other factor enters linearly.
    assert photons_per_frame(15.0, area_m2=area, frame_time_s=1e-3) == pytest.approx(base / 100, rel=1e-12)
    assert photons_per_frame(11.0, area_m2=area, frame_time_s=1e-3) == pytest.approx(
        base * 10**-0.4, rel=1e-12
    )
    assert photons_per_frame(10.0, area_m2=2 * area, frame_time_s=1e-3) == pytest.approx(2 * base, rel=1e-12)
    assert photons_per_frame(10.0, area_m2=area, frame_time_s=3e-3) == pytest.approx(3 * base, rel=1e-12)
    assert photons_per_frame(10.0, bandwidth_nm=150.0, area_m2=area, frame_time_s=1e-3) == pytest.approx(
        base / 2, rel=1e-12
    )
    assert photons_per_frame(10.0, throughput=0.16, area_m2=area, frame_time_s=1e-3) == pytest.approx(
        base / 2, rel=1e-12
    )


@pytest.mark.parametrize("excess_noise", [True, False])
def test_pixel_variance_matches_eq3(excess_noise: bool) -> None:
    """Measured variance over 200,000 reads is within 5% of F^2 (n + b + d) + sigma_r^2; mean is n."""
    ccd = EMCCD(
        read_noise_e=0.5,
        excess_noise=excess_noise,
        dark_e_per_pixel_frame=0.05,
        background_photons_per_pixel_frame=0.2,
    )
    rng = np.random.default_rng(1234)
    n_reads = 200_000
    for flux in (0.0, 0.5, 5.0, 50.0, 500.0):
        photons = np.full(n_reads, flux)
        frame = ccd.read(photons, rng)
        assert frame.dtype == np.float32
        expected = ccd.pixel_variance(np.array([flux]))[0]
        assert expected == pytest.approx((2.0 if excess_noise else 1.0) * (flux + 0.25) + 0.25)
        assert frame.var() == pytest.approx(expected, rel=0.05), f"flux {flux}"
        # Background and dark subtracted: the mean is the signal (5 standard errors).
        assert abs(frame.mean() - flux) < 5 * np.sqrt(expected / n_reads), f"flux {flux}"


def test_excess_noise_doubles_photon_variance() -> None:
    """At high flux the EMCCD variance is twice the conventional CCD's (F^2 = 2), within 3%."""
    rng = np.random.default_rng(7)
    photons = np.full(100_000, 200.0)
    on = EMCCD(read_noise_e=0.0, excess_noise=True).read(photons, rng).var()
    off = EMCCD(read_noise_e=0.0, excess_noise=False).read(photons, rng).var()
    assert on / off == pytest.approx(2.0, rel=0.03)


def test_bad_input_is_refused() -> None:
    ccd = EMCCD()
    rng = np.random.default_rng(0)
    with pytest.raises(NonFiniteError):
        ccd.read(np.array([1.0, np.nan]), rng)
    with pytest.raises(ParameterError):
        ccd.read(np.array([1.0, -2.0]), rng)
    with pytest.raises(ParameterError):
        EMCCD(read_noise_e=-0.1)
    with pytest.raises(ParameterError):
        photons_per_frame(10.0, area_m2=0.0, frame_time_s=1e-3)
    with pytest.raises(ParameterError):
        photons_per_frame(float("nan"), area_m2=50.0, frame_time_s=1e-3)
    with pytest.raises(ParameterError):
        photons_per_frame(10.0, area_m2=50.0, frame_time_s=1e-3, throughput=1.5)
