"""The wavefront-sensor detector: photons from a star and SOUL's EMCCD read-out.

The noise model is the one behind the paper's eq. (3): a pixel that receives a mean of ``n`` signal
photons, ``b`` background photons and ``d`` dark electrons per frame has the variance
``F^2 (n + b + d) + sigma_r^2``, with ``F^2 = 2`` for an electron-multiplying CCD (excess noise on)
and 1 for a conventional one. All numbers are per pixel per frame, in detected photons or electrons
referred to the input of the EM register (i.e. divided by the EM gain), so a frame reads directly in
detected photons.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soul_ao.errors import NonFiniteError, ParameterError

# Bessell R band: 2.18e-11 W m^-2 nm^-1 for a 0 mag star, divided by the photon energy h c / lambda at
# 640 nm (3.10e-19 J), gives 7.0e7 photons s^-1 m^-2 nm^-1.
R_BAND_ZERO_POINT_PHOTONS_S_M2_NM = 2.18e-11 / (6.62607015e-34 * 2.99792458e8 / 640e-9)
# SOUL's pyramid WFS: ~300 nm band centred on 750 nm, QE x optical throughput 0.32 (facts.md).
SOUL_WFS_BANDWIDTH_NM = 300.0
SOUL_WFS_THROUGHPUT = 0.32


def photons_per_frame(
    magnitude_r: float,
    *,
    zero_point_photons_s_m2_nm: float = R_BAND_ZERO_POINT_PHOTONS_S_M2_NM,
    bandwidth_nm: float = SOUL_WFS_BANDWIDTH_NM,
    area_m2: float,
    throughput: float = SOUL_WFS_THROUGHPUT,
    frame_time_s: float,
) -> float:
    """Detected photons per frame from a star of R magnitude ``magnitude_r``.

    ``N = zero_point * 10^(-0.4 m) * bandwidth * area * throughput * frame_time``, where the throughput
    includes the detector QE. A 0 mag star on LBT's 52.6 m^2 gives ~3.5e8 photons in 1 ms.

    Raises:
        ParameterError: a parameter is not finite, or not > 0 (throughput must be in (0, 1]).
    """
    if not np.isfinite(magnitude_r):
        raise ParameterError(f"photons_per_frame: magnitude_r must be finite, got {magnitude_r}")
    for name, value in (
        ("zero_point_photons_s_m2_nm", zero_point_photons_s_m2_nm),
        ("bandwidth_nm", bandwidth_nm),
        ("area_m2", area_m2),
        ("frame_time_s", frame_time_s),
    ):
        if not (np.isfinite(value) and value > 0):
            raise ParameterError(f"photons_per_frame: {name} must be finite and > 0, got {value}")
    if not 0 < throughput <= 1:
        raise ParameterError(f"photons_per_frame: throughput must be in (0, 1], got {throughput}")
    flux = zero_point_photons_s_m2_nm * 10 ** (-0.4 * magnitude_r)
    return float(flux * bandwidth_nm * area_m2 * throughput * frame_time_s)


@dataclass(frozen=True)
class EMCCD:
    """An electron-multiplying CCD, with every quantity per pixel per frame and input-referred.

    Attributes:
        read_noise_e: read-out noise sigma_r in electrons RMS (after division by the EM gain).
        excess_noise: whether the EM register's excess noise is on (F^2 = 2) or not (F^2 = 1).
        dark_e_per_pixel_frame: mean dark electrons d.
        background_photons_per_pixel_frame: mean sky-background photons b.
    """

    read_noise_e: float = 0.5
    excess_noise: bool = True
    dark_e_per_pixel_frame: float = 0.0
    background_photons_per_pixel_frame: float = 0.0

    def __post_init__(self) -> None:
        for name in ("read_noise_e", "dark_e_per_pixel_frame", "background_photons_per_pixel_frame"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ParameterError(f"EMCCD: {name} must be finite and >= 0, got {value}")

    @property
    def excess_noise_factor_sq(self) -> float:
        """F^2 of eq. (3): 2 for an EMCCD in the high-gain limit, 1 without multiplication."""
        return 2.0 if self.excess_noise else 1.0

    @property
    def offset_e(self) -> float:
        """Mean background plus dark per pixel per frame, b + d, which :meth:`read` subtracts."""
        return self.background_photons_per_pixel_frame + self.dark_e_per_pixel_frame

    def pixel_variance(self, photons: np.ndarray) -> np.ndarray:
        """Eq. (3): variance ``F^2 (n + b + d) + sigma_r^2`` of each pixel with mean ``n`` photons."""
        photons = _check_photons(photons)
        return self.excess_noise_factor_sq * (photons + self.offset_e) + self.read_noise_e**2

    def read(self, photons: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One noisy frame, float32, in input-referred electrons with b + d subtracted.

        Poisson(n + b + d) electrons enter the EM register; with excess noise on, the register's output
        (divided by the gain) is Gamma(shape=electrons, scale=1), whose variance doubles the Poisson
        variance (F^2 = 2 exactly); Gaussian read noise sigma_r is then added. The mean of the returned
        frame is ``n``, and an empty pixel reads mean-zero noise.
        """
        photons = _check_photons(photons)
        electrons = rng.poisson(photons + self.offset_e).astype(np.float64)
        if self.excess_noise:
            electrons = rng.gamma(electrons, 1.0)
        frame = electrons - self.offset_e
        if self.read_noise_e > 0:
            frame += rng.normal(0.0, self.read_noise_e, size=frame.shape)
        return frame.astype(np.float32)


def _check_photons(photons: np.ndarray) -> np.ndarray:
    """``photons`` as a finite, non-negative float64 array, or raise naming the bad value."""
    photons = np.asarray(photons, dtype=np.float64)
    if not np.all(np.isfinite(photons)):
        bad = np.argwhere(~np.isfinite(photons))[0]
        raise NonFiniteError(f"EMCCD photons: non-finite value {photons[tuple(bad)]} at {tuple(bad)}")
    if np.any(photons < 0):
        bad = np.argwhere(photons < 0)[0]
        raise ParameterError(f"EMCCD photons: negative mean {photons[tuple(bad)]} at {tuple(bad)}")
    return photons
