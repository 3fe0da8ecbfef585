"""SOUL's pyramid wavefront sensor: a diffractive, circularly modulated, 4-sided pyramid.

Geometry (facts.md): 40 x 40 sub-apertures, the four pupil images 48 sub-apertures apart centre to
centre on a 120 x 120 pixel detector (one pixel per sub-aperture), modulation radius 3 lambda/D,
750 nm. The pupil field is ``exp(i 2 pi OPD / lambda)`` on a :class:`Pupil` of ``40 * p`` pixels
(``p`` pixels per sub-aperture), zero-padded to an FFT grid of ``p * fft_subapertures`` pixels
(default ``2 * 48 = 96`` sub-apertures: the smallest grid in which the periodic pupil images sit
equally spaced, 8 sub-apertures apart also across the wrap). Light that falls outside that grid wraps
around instead of leaving the detector: the price of the small FFT.

Modulation (``modulation_method``): "tilt" (default) tilts the pupil field to each modulation point,
FFTs, applies the pyramid mask and inverse-FFTs, all points in one batch; "mask_shift" is a trick at
half the cost, described next, whose tilt sensitivity is ~7% off on the default grid.

Modulation trick ("mask_shift"): a tilt ``exp(i 2 pi m.x / N)`` of the pupil field shifts the focal field by ``m``
frequency pixels, which is the same as evaluating the pyramid mask at focal coordinates shifted by
``-m`` with the focal field left in place; the two differ only by a phase ramp on the output field,
which the intensity does not see. So one forward FFT serves every modulation point, and one batched
inverse FFT produces the modulated pupil images. The mask is the analytic phase
``-2 pi s (|u| + |v|) / N`` (``u, v`` focal coordinates in frequency pixels, periodic over the grid),
whose four facets shift the four quadrants of the focal plane by ``s = p * 48 / 2`` pixels, so that
the pupil images land 48 sub-apertures apart. :meth:`PyramidWFS.intensity_explicit` is the
tilt-then-FFT method the trick replaces, kept to validate it: the two agree to float precision when
the modulation offsets are whole frequency pixels. For fractional offsets (the SOUL circle) they are
two discretisations of the same integral: the default grid samples the focal plane at
``fft_subapertures / n_subapertures = 2.4`` pixels per lambda/D, where the trick's tilt sensitivity is
~7% above the converged value (a 384-sub-aperture grid) and the explicit method's 0.3%; for a generic
aberration the trick's slopes are within ~3% rms of converged. ``fft_subapertures=192`` brings both
within 1%, at ~4x the cost.

Slopes (the paper's eq. (2) quad-cell): with the pupil images Q1 (+x, +y), Q2 (-x, +y), Q3 (-x, -y),
Q4 (+x, -y), ``sx = (Q1 + Q4 - Q2 - Q3) / I_norm`` and ``sy = (Q1 + Q2 - Q3 - Q4) / I_norm`` per
valid sub-aperture, with ``I_norm`` the mean over valid sub-apertures of ``Q1 + Q2 + Q3 + Q4``.
This global normalisation (rather than each sub-aperture's own sum) keeps the slopes bounded and
nearly linear at low flux, where a sub-aperture's sum can be zero or negative after the EMCCD's
background subtraction. The slopes of a flat wavefront are subtracted, so a flat OPD reads zero.
A positive OPD gradient along +x gives a positive ``sx``.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft

from soul_ao.errors import ConfigError, NonFiniteError, ParameterError, ShapeError
from soul_ao.physics.detector import EMCCD
from soul_ao.physics.pupil import Pupil

# (qx, qy) of the four pupil images Q1..Q4: the side of the focal plane (sign of u, v) they come from.
_QUADRANTS = ((1, 1), (-1, 1), (-1, -1), (1, -1))


def pyramid_mask(u_px: np.ndarray, v_px: np.ndarray, shift_px: float, fft_size: int) -> np.ndarray:
    """Complex transmission of a 4-sided pyramid at focal coordinates ``u_px, v_px``.

    Coordinates are in frequency pixels of an ``fft_size`` grid, wrapped periodically into
    ``[-fft_size/2, fft_size/2)``; each facet shifts its quadrant's light by ``shift_px`` pupil pixels
    along x and y (sign of u and v), so the pupil images sit ``2 * shift_px`` apart.
    """
    half = fft_size / 2
    u = np.mod(u_px + half, fft_size) - half
    v = np.mod(v_px + half, fft_size) - half
    phase = -2 * np.pi * shift_px * (np.abs(u) + np.abs(v)) / fft_size
    return np.exp(1j * phase).astype(np.complex64)


class PyramidWFS:
    """Diffractive modulated pyramid WFS with SOUL's geometry.

    Args:
        pupil: the input pupil; ``pupil.n_pixels`` must be a multiple of ``n_subapertures``.
        n_subapertures: sub-apertures across a pupil image (even).
        pupil_separation_subap: centre-to-centre distance of the pupil images, in sub-apertures (even).
        detector_pixels: detector side in pixels (one pixel per sub-aperture).
        modulation_lambda_over_d: modulation radius in lambda/D (0: no modulation).
        modulation_points: points on the modulation circle; None picks the smallest multiple of 4
            that is >= 2 pi r (20 for r = 3 lambda/D).
        wavelength_nm: sensing wavelength (monochromatic).
        valid_threshold: least illuminated fraction of a sub-aperture for it to be valid.
        fft_subapertures: FFT grid side in sub-apertures (even, >= separation + n_subapertures);
            None gives ``2 * pupil_separation_subap``. ``detector_pixels`` models the whole detector.

    Raises:
        ConfigError: the geometry is inconsistent (names the offending value).
    """

    def __init__(
        self,
        pupil: Pupil,
        *,
        n_subapertures: int = 40,
        pupil_separation_subap: int = 48,
        detector_pixels: int = 120,
        modulation_lambda_over_d: float = 3.0,
        modulation_points: int | None = None,
        wavelength_nm: float = 750.0,
        valid_threshold: float = 0.5,
        fft_subapertures: int | None = None,
        modulation_method: str = "tilt",
    ) -> None:
        n_pix = pupil.n_pixels
        if n_subapertures < 2 or n_subapertures % 2:
            raise ConfigError(f"pyramid n_subapertures must be even and >= 2, got {n_subapertures}")
        if n_pix % n_subapertures:
            raise ConfigError(
                f"pyramid: pupil n_pixels {n_pix} is not a multiple of n_subapertures {n_subapertures}"
            )
        if pupil_separation_subap % 2 or pupil_separation_subap < n_subapertures:
            raise ConfigError(
                f"pyramid pupil_separation_subap must be even and >= n_subapertures "
                f"({n_subapertures}), got {pupil_separation_subap}"
            )
        if detector_pixels % 2 or detector_pixels < pupil_separation_subap + n_subapertures:
            raise ConfigError(
                f"pyramid detector_pixels must be even and >= separation + n_subapertures "
                f"({pupil_separation_subap + n_subapertures}), got {detector_pixels}"
            )
        grid_subap = 2 * pupil_separation_subap if fft_subapertures is None else int(fft_subapertures)
        if grid_subap % 2 or grid_subap < pupil_separation_subap + n_subapertures:
            raise ConfigError(
                f"pyramid fft_subapertures must be even and >= separation + n_subapertures "
                f"({pupil_separation_subap + n_subapertures}), got {fft_subapertures}"
            )
        if not (np.isfinite(modulation_lambda_over_d) and modulation_lambda_over_d >= 0):
            raise ConfigError(
                f"pyramid modulation_lambda_over_d must be finite and >= 0, got {modulation_lambda_over_d}"
            )
        if modulation_points is None:
            modulation_points = max(1, 4 * math.ceil(2 * math.pi * modulation_lambda_over_d / 4))
        if int(modulation_points) != modulation_points or modulation_points < 1:
            raise ConfigError(f"pyramid modulation_points must be an integer >= 1, got {modulation_points}")
        if not (np.isfinite(wavelength_nm) and wavelength_nm > 0):
            raise ConfigError(f"pyramid wavelength_nm must be finite and > 0, got {wavelength_nm}")
        if not 0 < valid_threshold <= 1:
            raise ConfigError(f"pyramid valid_threshold must be in (0, 1], got {valid_threshold}")

        self.pupil = pupil
        self.n_subapertures = int(n_subapertures)
        self.pixels_per_subaperture = n_pix // n_subapertures
        self.pupil_separation_subap = int(pupil_separation_subap)
        self.detector_pixels = int(detector_pixels)
        self.modulation_lambda_over_d = float(modulation_lambda_over_d)
        self.modulation_points = int(modulation_points)
        self.wavelength_nm = float(wavelength_nm)
        self.fft_subapertures = grid_subap
        p = self.pixels_per_subaperture
        self.fft_size = p * grid_subap
        n_fft = self.fft_size
        self.shift_px = p * pupil_separation_subap // 2
        self._pupil_start = n_fft // 2 - n_pix // 2

        # Modulation offsets in frequency pixels: lambda/D is n_fft / n_pix frequency pixels.
        angles = 2 * np.pi * np.arange(self.modulation_points) / self.modulation_points
        radius_px = self.modulation_lambda_over_d * n_fft / n_pix
        self.modulation_offsets_px = radius_px * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        k = scipy.fft.fftfreq(n_fft, d=1.0 / n_fft)  # integer frequencies in FFT order
        ku, kv = np.meshgrid(k, k)  # u along columns (x), v along rows (y)
        if modulation_method not in ("tilt", "mask_shift"):
            raise ConfigError(f"pyramid modulation_method must be 'tilt' or 'mask_shift', got {modulation_method!r}")
        self.modulation_method = modulation_method
        if modulation_method == "mask_shift":
            self._masks = np.stack(
                [pyramid_mask(ku + mu, kv + mv, self.shift_px, n_fft) for mu, mv in self.modulation_offsets_px]
            )
        else:
            # one tilt per modulation point, one mask: the explicit route, batched
            xx, yy = np.meshgrid(np.arange(n_fft), np.arange(n_fft))
            self._tilts = np.exp(2j * np.pi * (self.modulation_offsets_px[:, 0, None, None] * xx
                                               + self.modulation_offsets_px[:, 1, None, None] * yy) / n_fft
                                 ).astype(np.complex64)
            self._masks = pyramid_mask(ku, kv, self.shift_px, n_fft)[None].astype(np.complex64)
        self._buffer = np.empty((self.modulation_points, n_fft, n_fft), dtype=np.complex64)
        self._field = np.zeros((n_fft, n_fft), dtype=np.complex64)

        # Valid sub-apertures: illuminated fraction of the pupil geometry.
        fraction = self.illuminated_fractions(pupil, n_subapertures)
        self.illuminated_fraction = fraction
        self.valid_subapertures = fraction >= valid_threshold
        self.n_valid_subapertures = int(self.valid_subapertures.sum())
        self.n_slopes = 2 * self.n_valid_subapertures

        # Detector pixel (flat index) of each valid sub-aperture in each pupil image Q1..Q4.
        grid_offset = (self.detector_pixels - grid_subap) // 2
        iy, ix = np.nonzero(self.valid_subapertures)
        self._quadrant_index = []
        self.pupil_image_origins: list[tuple[int, int]] = []
        for qx, qy in _QUADRANTS:
            row0 = grid_offset + grid_subap // 2 + qy * pupil_separation_subap // 2 - n_subapertures // 2
            col0 = grid_offset + grid_subap // 2 + qx * pupil_separation_subap // 2 - n_subapertures // 2
            if not (0 <= row0 and row0 + n_subapertures <= self.detector_pixels):
                raise ConfigError(
                    f"pyramid: pupil images fall off the {self.detector_pixels}-pixel detector "
                    f"(fft_subapertures={grid_subap})"
                )
            self.pupil_image_origins.append((row0, col0))
            self._quadrant_index.append((row0 + iy) * self.detector_pixels + col0 + ix)

        self._reference_slopes = np.zeros(self.n_slopes)
        self._reference_slopes = self.slopes(self.intensity(np.zeros(pupil.mask.shape), 1.0))

    @staticmethod
    def illuminated_fractions(pupil: Pupil, n_subapertures: int) -> np.ndarray:
        """Illuminated fraction of each sub-aperture, (n_subapertures, n_subapertures)."""
        p = pupil.n_pixels // n_subapertures
        return pupil.mask.reshape(n_subapertures, p, n_subapertures, p).mean(axis=(1, 3))

    @classmethod
    def count_slopes(cls, pupil: Pupil, n_subapertures: int, valid_threshold: float = 0.5) -> int:
        """Slopes of a pyramid of this geometry (2 per valid sub-aperture), without building its optics."""
        return 2 * int((cls.illuminated_fractions(pupil, n_subapertures) >= valid_threshold).sum())

    # -- optics ------------------------------------------------------------------------------------

    def _pupil_field(self, opd_map_nm: np.ndarray) -> np.ndarray:
        """The pupil field ``exp(i 2 pi OPD / lambda)`` zero-padded into the FFT grid (shared buffer)."""
        opd = self._check_opd(opd_map_nm)
        n_pix = self.pupil.n_pixels
        start = self._pupil_start
        phase = (2 * np.pi / self.wavelength_nm) * opd
        block = np.where(self.pupil.mask, np.exp(1j * phase), 0).astype(np.complex64)
        self._field[start : start + n_pix, start : start + n_pix] = block
        return self._field

    def _to_detector(self, grid_intensity: np.ndarray, photons_per_frame: float) -> np.ndarray:
        """Bin the FFT-grid intensity to sub-apertures, scale to photons and place it on the detector."""
        p = self.pixels_per_subaperture
        k = self.fft_subapertures
        binned = grid_intensity.reshape(k, p, k, p).sum(axis=(1, 3), dtype=np.float64)
        # Parseval: each modulation point carries the pupil's sum of |E|^2 = number of pupil pixels.
        binned *= photons_per_frame / (self.modulation_points * self.pupil.n_valid)
        det = self.detector_pixels
        frame = np.zeros((det, det))
        off = (det - k) // 2
        if off >= 0:
            frame[off : off + k, off : off + k] = binned
        else:
            frame[:] = binned[-off : -off + det, -off : -off + det]
        return frame

    def intensity(self, opd_map_nm: np.ndarray, photons_per_frame: float) -> np.ndarray:
        """Noiseless mean photons per detector pixel, shape (detector_pixels, detector_pixels).

        The frame sums to ``photons_per_frame`` (all light that reaches the FFT grid is on the detector).
        """
        photons = _check_flux(photons_per_frame)
        field = self._pupil_field(opd_map_nm)
        if self.modulation_method == "mask_shift":
            focal = scipy.fft.fft2(field, workers=2)
            np.multiply(self._masks, focal, out=self._buffer)
        else:
            np.multiply(self._tilts, field, out=self._buffer)
            focal = scipy.fft.fft2(self._buffer, workers=2, overwrite_x=True)
            np.multiply(focal, self._masks, out=self._buffer)
        images = scipy.fft.ifft2(self._buffer, workers=2, overwrite_x=True)
        # Sum of |E|^2 over modulation points, on the interleaved (re, im) float32 view.
        parts = images.view(np.float32)
        total = np.einsum("ijk,ijk->jk", parts, parts).reshape(self.fft_size, self.fft_size, 2).sum(axis=2)
        return self._to_detector(total, photons)

    def intensity_explicit(self, opd_map_nm: np.ndarray, photons_per_frame: float) -> np.ndarray:
        """Same as :meth:`intensity` by the slow route: tilt the pupil field, FFT, mask, inverse FFT.

        For validation of the modulation trick only (one forward FFT per modulation point).
        """
        photons = _check_flux(photons_per_frame)
        field = self._pupil_field(opd_map_nm).astype(np.complex128)
        n_fft = self.fft_size
        x = np.arange(n_fft)
        xx, yy = np.meshgrid(x, x)
        k = scipy.fft.fftfreq(n_fft, d=1.0 / n_fft)
        ku, kv = np.meshgrid(k, k)
        mask = pyramid_mask(ku, kv, self.shift_px, n_fft).astype(np.complex128)
        total = np.zeros((n_fft, n_fft))
        for mu, mv in self.modulation_offsets_px:
            tilted = field * np.exp(2j * np.pi * (mu * xx + mv * yy) / n_fft)
            image = scipy.fft.ifft2(mask * scipy.fft.fft2(tilted))
            total += np.abs(image) ** 2
        return self._to_detector(total, photons)

    # -- slopes ------------------------------------------------------------------------------------

    def _quadrants(self, frame: np.ndarray) -> list[np.ndarray]:
        """The four pixel values Q1..Q4 of each valid sub-aperture."""
        frame = np.asarray(frame, dtype=np.float64)
        shape = (self.detector_pixels, self.detector_pixels)
        if frame.shape != shape:
            raise ShapeError(f"pyramid frame: expected shape {shape}, got {frame.shape}")
        if not np.all(np.isfinite(frame)):
            bad = tuple(np.argwhere(~np.isfinite(frame))[0])
            raise NonFiniteError(f"pyramid frame: non-finite value {frame[bad]} at pixel {bad}")
        flat = frame.ravel()
        return [flat[index] for index in self._quadrant_index]

    def slopes(self, frame: np.ndarray) -> np.ndarray:
        """Quad-cell slopes ``[sx..., sy...]`` (float64, length ``n_slopes``) from a detector frame.

        Normalised by the mean 4-pixel sum over valid sub-apertures, minus the flat-wavefront slopes.
        A frame with no light (mean sum <= 0) gives zero slopes: there is no measurement.
        """
        q1, q2, q3, q4 = self._quadrants(frame)
        norm = float(np.mean(q1 + q2 + q3 + q4))
        if norm <= 0:
            return np.zeros(self.n_slopes)
        sx = (q1 + q4 - q2 - q3) / norm
        sy = (q1 + q2 - q3 - q4) / norm
        return np.concatenate([sx, sy]) - self._reference_slopes

    def slope_noise_variance(self, frame_photons: np.ndarray, detector: EMCCD) -> np.ndarray:
        """Per-slope noise variance, eqs. (2)-(3), for a frame whose mean is ``frame_photons``.

        ``sigma_s^2 = sum_k x_k^2 sigma_Ik^2 / I_norm^2`` over a sub-aperture's 4 pixels (x_k = +-1),
        ``sigma_Ik^2`` from eq. (3), ``I_norm`` the global normalisation of :meth:`slopes`. The small
        fluctuation of ``I_norm`` itself (an average over all valid sub-apertures) is neglected.
        """
        q_photons = self._quadrants(frame_photons)
        norm = float(np.mean(sum(q_photons)))
        if norm <= 0:
            raise ParameterError(f"pyramid slope_noise_variance: frame has no light (mean sum {norm})")
        pixel_var = detector.pixel_variance(np.asarray(frame_photons, dtype=np.float64)).ravel()
        var = sum(pixel_var[index] for index in self._quadrant_index) / norm**2
        return np.concatenate([var, var])

    def measure(
        self,
        opd_map_nm: np.ndarray,
        photons_per_frame: float,
        detector: EMCCD | None = None,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """Slopes of an OPD map (nm): intensity, then the detector's noise if one is given, then slopes.

        ``rng`` defaults to a fresh, unseeded generator; pass one for reproducible noise.
        """
        frame = self.intensity(opd_map_nm, photons_per_frame)
        if detector is not None:
            frame = detector.read(frame, rng if rng is not None else np.random.default_rng())
        return self.slopes(frame)

    def _check_opd(self, opd_map_nm: np.ndarray) -> np.ndarray:
        opd = np.asarray(opd_map_nm, dtype=np.float64)
        if opd.shape != self.pupil.mask.shape:
            raise ShapeError(f"pyramid OPD map: expected shape {self.pupil.mask.shape}, got {opd.shape}")
        if not np.all(np.isfinite(opd)):
            bad = tuple(np.argwhere(~np.isfinite(opd))[0])
            raise NonFiniteError(f"pyramid OPD map: non-finite value {opd[bad]} nm at pixel {bad}")
        return opd


def _check_flux(photons_per_frame: float) -> float:
    if not (np.isfinite(photons_per_frame) and photons_per_frame >= 0):
        raise ParameterError(f"pyramid photons_per_frame must be finite and >= 0, got {photons_per_frame}")
    return float(photons_per_frame)
