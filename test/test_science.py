"""The science camera: PSF normalisation, Strehl ratio and the Marechal approximation."""

from __future__ import annotations

import numpy as np
import pytest

from soul_ao.errors import NonFiniteError, ShapeError
from soul_ao.physics.pupil import Pupil
from soul_ao.physics.science import SCIENCE_BANDS_NM, ScienceCamera, marechal_strehl, strehl_from_phase

PUPIL = Pupil(n_pixels=64)
H_NM = SCIENCE_BANDS_NM["H"]


def _random_residual(rms_nm: float, seed: int = 3) -> np.ndarray:
    opd = np.zeros(PUPIL.mask.shape)
    values = np.random.default_rng(seed).standard_normal(PUPIL.n_valid)
    values -= values.mean()
    opd[PUPIL.mask] = values * rms_nm / values.std()
    return opd


def _tilt(pixels: float, camera: ScienceCamera) -> np.ndarray:
    """An x tilt that moves the PSF by ``pixels`` PSF pixels (a 2 pi ramp over n_fft pupil pixels)."""
    x_pix = PUPIL.x_m / PUPIL.pixel_scale_m
    return camera.wavelength_nm * pixels * x_pix / camera.n_fft


def test_flat_residual_is_diffraction_limited() -> None:
    camera = ScienceCamera(PUPIL)
    sr = camera.add(np.zeros(PUPIL.mask.shape))
    assert sr == pytest.approx(1.0, abs=1e-12)
    assert camera.long_exposure_strehl == pytest.approx(1.0, abs=1e-12)
    assert camera.long_exposure_psf[camera.centre] == pytest.approx(1.0, abs=1e-12)
    # A constant OPD is a piston: no effect.
    assert camera.add(np.full(PUPIL.mask.shape, 300.0)) == pytest.approx(1.0, abs=1e-12)


def test_marechal_agrees_with_exact_for_small_residual() -> None:
    """50 nm rms at H (0.19 rad): exp(-sigma^2) within 1% of |<exp(i phi)>|^2."""
    opd = _random_residual(50.0)
    exact = strehl_from_phase(opd, PUPIL, H_NM)
    assert exact == pytest.approx(marechal_strehl(50.0, H_NM), rel=0.01)
    camera = ScienceCamera(PUPIL, wavelength_nm=H_NM)
    assert camera.add(opd) == pytest.approx(exact, rel=1e-10)  # on-axis PSF value = exact SR


def test_strehl_is_lower_at_shorter_wavelength() -> None:
    """The same OPD is a larger phase in J than in H; Marechal scaling SR_J = SR_H^((lambda_H/lambda_J)^2)."""
    opd = _random_residual(80.0)
    sr_h = strehl_from_phase(opd, PUPIL, H_NM)
    sr_j = strehl_from_phase(opd, PUPIL, SCIENCE_BANDS_NM["J"])
    assert sr_j < sr_h
    assert sr_j == pytest.approx(sr_h ** ((H_NM / SCIENCE_BANDS_NM["J"]) ** 2), rel=0.02)


def test_psf_conserves_energy() -> None:
    """Parseval: an aberration redistributes the light but the PSF total equals the perfect one's."""
    camera = ScienceCamera(PUPIL)
    total_perfect = camera.perfect_psf().sum()
    assert total_perfect == pytest.approx(camera.n_fft**2 / PUPIL.n_valid, rel=1e-12)
    assert camera.short_exposure_psf(_random_residual(300.0)).sum() == pytest.approx(total_perfect, rel=1e-10)


def test_tilt_moves_the_psf_without_blurring_it() -> None:
    """A tilt of one PSF pixel keeps the short-exposure peak at 1 but moves it off axis, so the on-axis
    SR drops; tip-tilt jitter of +-1 pixel blurs the long exposure below 1."""
    camera = ScienceCamera(PUPIL)
    perfect = camera.perfect_psf()
    psf = camera.short_exposure_psf(_tilt(1.0, camera))
    assert psf.max() == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(psf, np.roll(perfect, 1, axis=1), atol=1e-12)
    on_axis = camera.add(_tilt(1.0, camera))
    assert on_axis == pytest.approx(perfect[camera.centre[0], camera.centre[1] - 1], abs=1e-12)
    assert on_axis < 0.9
    camera.add(_tilt(-1.0, camera))
    expected = 0.5 * (np.roll(perfect, 1, axis=1) + np.roll(perfect, -1, axis=1)).max()
    assert camera.long_exposure_strehl == pytest.approx(expected, abs=1e-12)
    assert camera.long_exposure_strehl < 0.95
    assert camera.n_frames == 2
    camera.reset()
    assert camera.n_frames == 0 and np.isnan(camera.long_exposure_strehl)


def test_long_exposure_of_static_residual() -> None:
    """A static, tilt-free (defocus) residual: the long-exposure SR equals the instantaneous SR."""
    camera = ScienceCamera(PUPIL, wavelength_nm=SCIENCE_BANDS_NM["FeII"])
    r = np.hypot(PUPIL.x_m, PUPIL.y_m) / (PUPIL.diameter_m / 2)
    defocus = 60.0 * np.sqrt(3) * (2 * r**2 - 1)
    srs = [camera.add(defocus) for _ in range(3)]
    assert camera.long_exposure_strehl == pytest.approx(srs[0], rel=1e-12)


def test_bad_input_refused() -> None:
    camera = ScienceCamera(PUPIL)
    with pytest.raises(ShapeError):
        camera.add(np.zeros((10, 10)))
    bad = np.zeros(PUPIL.mask.shape)
    bad[PUPIL.mask.nonzero()[0][0], PUPIL.mask.nonzero()[1][0]] = np.nan
    with pytest.raises(NonFiniteError):
        camera.add(bad)
    assert camera.n_frames == 0
