"""The science camera (LUCI): long-exposure PSF and Strehl ratio (SR) from residual OPD maps.

Each frame's residual OPD (nm, piston removed) becomes a pupil field ``exp(2 pi i OPD / lambda)``,
zero-padded ``padding`` times (``padding = 2``: Nyquist sampling, pixels of ``lambda / (2 D)``) and
Fourier transformed; its intensity is the short-exposure PSF. PSFs are normalised by the peak of the
diffraction-limited (flat-phase) PSF, so a perfect frame peaks at exactly 1 and the SR of an image
is its peak value. The on-axis value of a short exposure, ``|<exp(i phi)>|^2`` over the pupil, is the
exact instantaneous SR; the long exposure is the mean of the short ones, and its SR is its peak
(its brightest pixel), which tip-tilt jitter lowers even when each frame is sharp.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft

from soul_ao.errors import NonFiniteError, ParameterError, ShapeError
from soul_ao.physics.pupil import Pupil

__all__ = ["SCIENCE_BANDS_NM", "ScienceCamera", "marechal_strehl", "strehl_from_phase"]

#: Central wavelengths in nm of LUCI's bands where SOUL's SR is quoted.
SCIENCE_BANDS_NM: dict[str, float] = {"H": 1650.0, "J": 1250.0, "FeII": 1644.0}

_ARCSEC_PER_RAD = 180 / np.pi * 3600


def _check_wavelength(wavelength_nm: float) -> float:
    if not (math.isfinite(wavelength_nm) and wavelength_nm > 0):
        raise ParameterError(f"wavelength_nm must be finite and > 0, got {wavelength_nm}")
    return float(wavelength_nm)


def _pupil_opd(residual_opd_nm: np.ndarray, pupil: Pupil) -> np.ndarray:
    """The residual on the valid pixels (a 2-D map or a vector of valid pixels), piston removed."""
    opd = np.asarray(residual_opd_nm, dtype=np.float64)
    if opd.shape == pupil.mask.shape:
        values = opd[pupil.mask]
    elif opd.shape == (pupil.n_valid,):
        values = opd
    else:
        raise ShapeError(
            f"residual OPD: expected a map of shape {pupil.mask.shape} or {pupil.n_valid} valid pixels, "
            f"got shape {opd.shape}"
        )
    if not np.all(np.isfinite(values)):
        raise NonFiniteError("residual OPD: NaN or infinity inside the pupil")
    return values - values.mean()


def marechal_strehl(residual_rms_nm: float, wavelength_nm: float) -> float:
    """Marechal approximation ``SR = exp(-(2 pi sigma / lambda)^2)`` for a residual rms ``sigma`` in nm."""
    sigma = float(residual_rms_nm)
    if not (math.isfinite(sigma) and sigma >= 0):
        raise ParameterError(f"residual_rms_nm must be finite and >= 0, got {residual_rms_nm}")
    lam = _check_wavelength(wavelength_nm)
    return math.exp(-((2 * math.pi * sigma / lam) ** 2))


def strehl_from_phase(residual_opd_map_nm: np.ndarray, pupil: Pupil, wavelength_nm: float) -> float:
    """Exact on-axis short-exposure SR, ``|<exp(i 2 pi OPD / lambda)>|^2`` over the valid pixels."""
    lam = _check_wavelength(wavelength_nm)
    phase = (2 * np.pi / lam) * _pupil_opd(residual_opd_map_nm, pupil)
    return float(np.abs(np.mean(np.exp(1j * phase))) ** 2)


class ScienceCamera:
    """Accumulates short-exposure PSFs of residual OPD maps into a long exposure.

    Args:
        pupil: the pupil the residual maps are sampled on.
        wavelength_nm: observing wavelength in nm (see :data:`SCIENCE_BANDS_NM`).
        padding: zero-padding factor of the FFT (integer >= 1); the PSF pixel is
            ``lambda / (padding D)``. 2 samples the PSF at Nyquist.

    Attributes:
        n_frames: number of frames accumulated since the last :meth:`reset`.
        last_strehl: instantaneous (on-axis) SR of the last frame, ``nan`` before the first.
    """

    def __init__(self, pupil: Pupil, *, wavelength_nm: float = 1650.0, padding: int = 2) -> None:
        if int(padding) != padding or padding < 1:
            raise ParameterError(f"padding must be an integer >= 1, got {padding}")
        self.pupil = pupil
        self.wavelength_nm = _check_wavelength(wavelength_nm)
        self.padding = int(padding)
        self.n_fft = self.padding * pupil.n_pixels
        self._valid_index = np.flatnonzero(pupil.mask)
        self._field_valid = np.empty(pupil.n_valid, dtype=np.complex128)
        self._field = np.zeros((pupil.n_pixels, pupil.n_pixels), dtype=np.complex128)   # zero-padded by the FFT
        # Peak of the diffraction-limited PSF, |sum of the pupil field|^2, at the zero frequency.
        self._peak_norm = float(pupil.n_valid) ** 2
        self._sum = np.zeros((self.n_fft, self.n_fft))
        self.n_frames = 0
        self.last_strehl = math.nan

    @property
    def pixel_scale_arcsec(self) -> float:
        """Angular size of one PSF pixel on the sky, ``lambda / (padding D)``, in arcsec."""
        return self.wavelength_nm * 1e-9 / (self.padding * self.pupil.diameter_m) * _ARCSEC_PER_RAD

    @property
    def centre(self) -> tuple[int, int]:
        """Pixel of the optical axis in the (centred) PSF arrays."""
        return self.n_fft // 2, self.n_fft // 2

    def short_exposure_psf(self, residual_opd_map_nm: np.ndarray) -> np.ndarray:
        """PSF of one residual (centred, normalised to the perfect peak), without accumulating it."""
        return np.fft.fftshift(self._psf_fft_order(residual_opd_map_nm))

    def _psf_fft_order(self, residual_opd_map_nm: np.ndarray) -> np.ndarray:
        """The PSF in FFT order (the optical axis at [0, 0]); the long exposure accumulates it so."""
        phase = (2 * np.pi / self.wavelength_nm) * _pupil_opd(residual_opd_map_nm, self.pupil)
        field = self._field_valid
        np.cos(phase, out=field.real)            # exp(i phase), as np.exp computes it
        np.sin(phase, out=field.imag)
        self._field.reshape(-1)[self._valid_index] = field
        # The 2-D FFT of the zero-padded field, one axis at a time: the padding rows are left out of
        # the first pass (the same numbers as numpy's fft2 of the padded field, in ~40% of the time).
        spectrum = scipy.fft.fft(scipy.fft.fft(self._field, n=self.n_fft, axis=1), n=self.n_fft, axis=0)
        psf = spectrum.real**2
        psf += spectrum.imag**2
        psf /= self._peak_norm
        return psf

    def perfect_psf(self) -> np.ndarray:
        """Diffraction-limited PSF (flat residual), peak 1 at :attr:`centre`."""
        return self.short_exposure_psf(np.zeros(self.pupil.n_valid))

    def add(self, residual_opd_map_nm: np.ndarray) -> float:
        """Accumulate one frame's PSF; return its instantaneous on-axis SR.

        Raises:
            ShapeError: the map matches neither the pupil grid nor its valid pixels.
            NonFiniteError: NaN or infinity inside the pupil (nothing is accumulated).
        """
        psf = self._psf_fft_order(residual_opd_map_nm)
        self._sum += psf                # in FFT order: shifted when read
        self.n_frames += 1
        self.last_strehl = float(psf[0, 0])
        return self.last_strehl

    @property
    def long_exposure_psf(self) -> np.ndarray:
        """Mean of the accumulated PSFs (perfect peak = 1); zeros before the first frame."""
        if self.n_frames == 0:
            return np.zeros_like(self._sum)
        return np.fft.fftshift(self._sum / self.n_frames)

    @property
    def long_exposure_strehl(self) -> float:
        """SR of the long exposure: its peak over the perfect PSF's peak (``nan`` with no frame)."""
        if self.n_frames == 0:
            return math.nan
        return float(self._sum.max() / self.n_frames)

    def reset(self) -> None:
        """Forget the accumulated frames."""
        self._sum.fill(0.0)
        self.n_frames = 0
        self.last_strehl = math.nan
