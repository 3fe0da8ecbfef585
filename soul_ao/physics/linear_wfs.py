"""The fast WFS model for real-time runs: a linear model calibrated on the diffractive pyramid.

``s = D a + n``: ``a`` are the modal coefficients (nm rms) of the residual OPD over ALL the modes of the
basis, ``D`` the pyramid's push-pull interaction matrix on those modes, ``n`` white Gaussian slope noise
whose per-slope variance comes from the pyramid's eqs. (1)-(3) at the configured flux. The modes beyond
the controlled ones are sensed too and, being uncontrolled, carry the aliasing into the controlled
modes' measurements. What it leaves out, against the diffractive model (measured in
``test/test_calibration.py`` and docs/physics.md): the pyramid's non-linearity (optical gain loss at
large residuals; ``disturbances.optical_gain`` adds a calibrated model of it,
:mod:`soul_ao.physics.optical_gain`), aliasing of the turbulence beyond the mirror's modes, and photon
noise that depends on the residual (the noise is that of a flat wavefront).
"""

from __future__ import annotations

import numpy as np

from soul_ao.errors import ShapeError, check_vector


class LinearWFS:
    """Slopes from residual modal coefficients: ``s = D a + sigma * N(0, 1)``.

    Args:
        interaction: D, (n_slopes, n_modes), slopes per nm rms of each mode.
        slope_noise_std: per-slope noise rms (n_slopes,) or a scalar, in slope units.
    """

    def __init__(self, interaction: np.ndarray, slope_noise_std: np.ndarray | float) -> None:
        if interaction.ndim != 2 or not np.all(np.isfinite(interaction)):
            raise ShapeError(f"interaction matrix: expected a finite 2-D array, got shape {interaction.shape}")
        self.interaction = np.ascontiguousarray(interaction, dtype=np.float64)
        self._interaction32 = np.ascontiguousarray(interaction, dtype=np.float32)   # the hot-path copy
        std = np.broadcast_to(np.asarray(slope_noise_std, dtype=np.float64), (self.n_slopes,))
        self.slope_noise_std = check_vector("slope_noise_std", std.copy(), self.n_slopes)

    @property
    def n_slopes(self) -> int:
        return self.interaction.shape[0]

    @property
    def n_modes(self) -> int:
        return self.interaction.shape[1]

    def set_noise(self, slope_noise_std: np.ndarray | float) -> None:
        """Change the noise level (a new guide-star magnitude), validated."""
        std = np.broadcast_to(np.asarray(slope_noise_std, dtype=np.float64), (self.n_slopes,))
        self.slope_noise_std = check_vector("slope_noise_std", std.copy(), self.n_slopes)

    def measure_modes(self, residual_modes_nm: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Slopes for residual modal coefficients; noiseless when ``rng`` is None."""
        a = check_vector("residual modal coefficients", residual_modes_nm, self.n_modes)
        slopes = (self._interaction32 @ a.astype(np.float32)).astype(np.float64)
        if rng is not None:
            slopes += self.slope_noise_std * rng.standard_normal(self.n_slopes)
        return slopes

    def measure_modes32(self, residual_modes_nm: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """:meth:`measure_modes` for float32 coefficients, slopes rounded to float32 (the same numbers)."""
        a = np.asarray(residual_modes_nm, dtype=np.float32)
        if a.shape != (self.n_modes,):
            raise ShapeError(f"residual modal coefficients: expected {self.n_modes} values, got shape {a.shape}")
        if not np.isfinite(a).all():
            check_vector("residual modal coefficients", a, self.n_modes)      # raises, naming the index
        slopes = self._interaction32 @ a
        if rng is None:
            return slopes
        noise = rng.standard_normal(self.n_slopes)
        noise *= self.slope_noise_std
        noise += slopes
        return noise.astype(np.float32)
