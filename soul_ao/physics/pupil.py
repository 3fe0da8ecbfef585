"""The telescope pupil: LBT's 8.222 m aperture with its 0.111 central obscuration, sampled on a grid.

Every phase map in soul_ao (turbulence, mirror shape, residual) is an OPD in nm on this grid; the
pixels inside the annulus are the "valid" pixels, and 1-D vectors of pupil values hold those pixels
in row-major order (``opd_map[pupil.mask]``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from soul_ao.errors import ConfigError, ShapeError


@dataclass(frozen=True)
class Pupil:
    """An annular pupil sampled on ``n_pixels`` x ``n_pixels`` square pixels.

    Attributes:
        diameter_m: outer diameter of the aperture in m.
        obscuration: central obscuration as a fraction of the diameter.
        n_pixels: samples across the diameter; pixel size is ``diameter_m / n_pixels``.
    """

    diameter_m: float = 8.222
    obscuration: float = 0.111
    n_pixels: int = 80
    mask: np.ndarray = field(init=False, repr=False, compare=False)
    x_m: np.ndarray = field(init=False, repr=False, compare=False)
    y_m: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.diameter_m > 0:
            raise ConfigError(f"pupil diameter_m must be > 0, got {self.diameter_m}")
        if not 0 <= self.obscuration < 1:
            raise ConfigError(f"pupil obscuration must be in [0, 1), got {self.obscuration}")
        if int(self.n_pixels) != self.n_pixels or self.n_pixels < 4:
            raise ConfigError(f"pupil n_pixels must be an integer >= 4, got {self.n_pixels}")
        # Pixel centres, symmetric about the optical axis.
        centres = (np.arange(self.n_pixels) - (self.n_pixels - 1) / 2) * self.pixel_scale_m
        x_m, y_m = np.meshgrid(centres, centres)
        radius = np.hypot(x_m, y_m)
        mask = (radius <= self.diameter_m / 2) & (radius >= self.obscuration * self.diameter_m / 2)
        object.__setattr__(self, "x_m", x_m)
        object.__setattr__(self, "y_m", y_m)
        object.__setattr__(self, "mask", mask)

    @property
    def pixel_scale_m(self) -> float:
        """Size of one pupil pixel in m."""
        return self.diameter_m / self.n_pixels

    @property
    def n_valid(self) -> int:
        """Number of pixels inside the annulus."""
        return int(self.mask.sum())

    @property
    def area_m2(self) -> float:
        """Geometric collecting area of the annulus in m^2."""
        return np.pi / 4 * self.diameter_m**2 * (1 - self.obscuration**2)

    def to_vector(self, opd_map_nm: np.ndarray) -> np.ndarray:
        """Valid pixels of a 2-D map, as a 1-D vector."""
        if opd_map_nm.shape != self.mask.shape:
            raise ShapeError(f"pupil map: expected shape {self.mask.shape}, got {opd_map_nm.shape}")
        return opd_map_nm[self.mask]

    def to_map(self, opd_vector_nm: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """2-D map from a vector of valid pixels, ``fill`` outside the pupil."""
        if opd_vector_nm.shape != (self.n_valid,):
            raise ShapeError(f"pupil vector: expected {self.n_valid} values, got {opd_vector_nm.shape}")
        opd_map = np.full(self.mask.shape, fill, dtype=opd_vector_nm.dtype)
        opd_map[self.mask] = opd_vector_nm
        return opd_map
