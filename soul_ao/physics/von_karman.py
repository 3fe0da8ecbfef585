"""Von Karman turbulence theory: Fried parameter, phase covariance and structure function.

These closed forms serve two purposes: the KL modal basis is built from the covariance, and the tests
check the simulated atmosphere against them. Phases are in rad at the reference wavelength (500 nm,
where seeing is quoted); the OPD in nm is ``phase * 500 / (2 pi)`` and does not depend on wavelength.
"""

from __future__ import annotations

import numpy as np
from scipy.special import gamma, kv

REFERENCE_WAVELENGTH_NM = 500.0
ARCSEC_RAD = np.pi / 180 / 3600

# (24/5 Gamma(6/5))^(5/6), the constant of Kolmogorov's 6.88 (r/r0)^(5/3) law.
_KOLMOGOROV = (24 / 5 * gamma(6 / 5)) ** (5 / 6)


def r0_from_seeing(seeing_arcsec: float, wavelength_nm: float = REFERENCE_WAVELENGTH_NM) -> float:
    """Fried parameter r0 in m at ``wavelength_nm`` for a seeing FWHM quoted at 500 nm.

    Uses the Kolmogorov relation FWHM = 0.98 lambda / r0 at 500 nm, then r0 ~ lambda^(6/5).
    """
    if not seeing_arcsec > 0:
        raise ValueError(f"seeing_arcsec must be > 0, got {seeing_arcsec}")
    r0_500_m = 0.98 * REFERENCE_WAVELENGTH_NM * 1e-9 / (seeing_arcsec * ARCSEC_RAD)
    return r0_500_m * (wavelength_nm / REFERENCE_WAVELENGTH_NM) ** 1.2


def phase_variance_rad2(r0_m: float, outer_scale_m: float) -> float:
    """Total phase variance of von Karman turbulence, 0.0863 (L0/r0)^(5/3) rad^2."""
    return float(phase_covariance_rad2(np.zeros(1), r0_m, outer_scale_m)[0])


def phase_covariance_rad2(separation_m: np.ndarray, r0_m: float, outer_scale_m: float) -> np.ndarray:
    """Phase covariance B(r) in rad^2 of von Karman turbulence at separations ``separation_m``."""
    r = np.asarray(separation_m, dtype=np.float64)
    x = 2 * np.pi * r / outer_scale_m
    scale = (outer_scale_m / r0_m) ** (5 / 3) * 2 ** (-5 / 6) * gamma(11 / 6) / np.pi ** (8 / 3) * _KOLMOGOROV
    with np.errstate(invalid="ignore"):
        shape = np.where(x > 0, x ** (5 / 6) * kv(5 / 6, np.maximum(x, 1e-300)), 0.0)
    # x^nu K_nu(x) -> 2^(nu-1) Gamma(nu) as x -> 0.
    shape = np.where(x > 1e-10, shape, 2 ** (-1 / 6) * gamma(5 / 6))
    return scale * shape


def phase_structure_function_rad2(separation_m: np.ndarray, r0_m: float, outer_scale_m: float) -> np.ndarray:
    """Phase structure function D(r) = 2 (B(0) - B(r)) in rad^2; tends to 6.88 (r/r0)^(5/3) for r << L0."""
    r = np.asarray(separation_m, dtype=np.float64)
    return 2 * (phase_covariance_rad2(np.zeros(1), r0_m, outer_scale_m)[0] - phase_covariance_rad2(r, r0_m, outer_scale_m))


def rad_to_nm(phase_rad, wavelength_nm: float = REFERENCE_WAVELENGTH_NM):
    """Convert a phase in rad at ``wavelength_nm`` to an OPD in nm."""
    return np.asarray(phase_rad) * wavelength_nm / (2 * np.pi)
