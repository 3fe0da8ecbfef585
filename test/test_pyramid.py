"""The diffractive modulated pyramid WFS: geometry, flux, linearity, the modulation trick, noise."""

from __future__ import annotations

import numpy as np
import pytest

from soul_ao.errors import ConfigError, NonFiniteError, ShapeError
from soul_ao.physics.detector import EMCCD
from soul_ao.physics.pupil import Pupil
from soul_ao.physics.pyramid import PyramidWFS

WAVELENGTH_NM = 750.0


@pytest.fixture(scope="module")
def pupil() -> Pupil:
    return Pupil(n_pixels=80)


@pytest.fixture(scope="module")
def wfs(pupil: Pupil) -> PyramidWFS:
    return PyramidWFS(pupil)


def tilt_x(pupil: Pupil, lambda_over_d: float) -> np.ndarray:
    """OPD in nm of a tilt of ``lambda_over_d`` lambda/D along +x."""
    return lambda_over_d * WAVELENGTH_NM * pupil.x_m / pupil.diameter_m


def test_soul_geometry(wfs: PyramidWFS) -> None:
    assert wfs.modulation_points == 20  # >= 2 pi * 3
    assert wfs.valid_subapertures.shape == (40, 40)
    assert wfs.n_slopes == 2 * int(wfs.valid_subapertures.sum())
    rows = sorted({r for r, _ in wfs.pupil_image_origins})
    cols = sorted({c for _, c in wfs.pupil_image_origins})
    assert rows[1] - rows[0] == 48 and cols[1] - cols[0] == 48  # pupils 48 sub-apertures apart
    assert (rows[0] + rows[1] + 40) / 2 == 60  # centred on the 120-pixel detector


def test_flat_and_piston_give_zero_slopes(wfs: PyramidWFS, pupil: Pupil) -> None:
    flat = np.zeros(pupil.mask.shape)
    assert np.abs(wfs.measure(flat, 1e4)).max() < 1e-12
    # A piston is not a wavefront error: 100 nm of it changes no slope (float32 fields: 1e-5).
    assert np.abs(wfs.measure(flat + 100.0, 1e4)).max() < 1e-5


def test_flux_is_conserved_and_lands_in_the_pupils(wfs: PyramidWFS, pupil: Pupil) -> None:
    frame = wfs.intensity(np.zeros(pupil.mask.shape), 1e4)
    assert frame.shape == (120, 120)
    assert frame.sum() == pytest.approx(1e4, rel=1e-5)
    inside = sum(frame[r : r + 40, c : c + 40].sum() for r, c in wfs.pupil_image_origins)
    assert inside / frame.sum() >= 0.95
    # The four pupil images of a flat wavefront are equally bright (symmetric pyramid), within 0.1%.
    quads = [frame[r : r + 40, c : c + 40].sum() for r, c in wfs.pupil_image_origins]
    assert np.ptp(quads) / np.mean(quads) < 1e-3


def test_x_tilt_sign_and_linearity(wfs: PyramidWFS, pupil: Pupil) -> None:
    nv = wfs.n_valid_subapertures
    s1 = wfs.measure(tilt_x(pupil, 0.1), 1e4)
    s2 = wfs.measure(tilt_x(pupil, 0.2), 1e4)
    sx1, sy1 = s1[:nv].mean(), s1[nv:]
    assert sx1 > 0  # an OPD rising towards +x gives positive sx
    # No net sy; the diffractive cross-talk left in sy is odd under the mirror y -> -y.
    assert abs(sy1.mean()) < 1e-3 * sx1
    sy_map = np.zeros((40, 40))
    sy_map[wfs.valid_subapertures] = sy1
    assert np.abs(sy_map + sy_map[::-1]).max() < 1e-3 * sx1
    assert s2[:nv].mean() / sx1 == pytest.approx(2.0, rel=0.01)
    # Geometric-optics order of magnitude: sx = (2/pi) arcsin(t / r) for t << r, within 25%.
    assert sx1 == pytest.approx(2 / np.pi * np.arcsin(0.1 / 3.0), rel=0.25)


def test_defocus_response_is_linear(wfs: PyramidWFS, pupil: Pupil) -> None:
    rho2 = (pupil.x_m**2 + pupil.y_m**2) / (pupil.diameter_m / 2) ** 2
    defocus = 10.0 * (2 * rho2 - 1)  # 10 nm amplitude
    s1 = wfs.measure(defocus, 1e4)
    s2 = wfs.measure(2 * defocus, 1e4)
    assert np.linalg.norm(s2 - 2 * s1) / np.linalg.norm(2 * s1) < 0.03


def test_modulation_trick_equals_tilt_then_fft(pupil: Pupil) -> None:
    """With whole-pixel modulation offsets the trick is exact: equal to 1e-4 of the peak."""
    # lambda/D = 192/80 = 2.4 frequency pixels, so 2.5 lambda/D is 6 pixels; 4 points on the axes.
    wfs = PyramidWFS(pupil, modulation_lambda_over_d=2.5, modulation_points=4, modulation_method="mask_shift")
    assert np.allclose(wfs.modulation_offsets_px, np.round(wfs.modulation_offsets_px), atol=1e-12)
    opd = tilt_x(pupil, 0.3) + 40.0 * np.cos(2 * np.pi * pupil.y_m / 1.5) + 25.0 * np.sin(pupil.x_m * 3)
    fast = wfs.intensity(opd, 1e4)
    slow = wfs.intensity_explicit(opd, 1e4)
    assert np.abs(fast - slow).max() < 1e-4 * slow.max()


def test_modulation_trick_converges_to_tilt_then_fft(pupil: Pupil) -> None:
    """On SOUL's circle (fractional offsets) the two discretisations agree within 1% of the tilt
    sensitivity once the focal plane is sampled at 4.8 pixels per lambda/D."""
    wfs = PyramidWFS(pupil, fft_subapertures=192, detector_pixels=192, modulation_method="mask_shift")
    nv = wfs.n_valid_subapertures
    opd = tilt_x(pupil, 0.1)
    fast = wfs.slopes(wfs.intensity(opd, 1e4))[:nv].mean()
    slow = wfs.slopes(wfs.intensity_explicit(opd, 1e4))[:nv].mean()
    assert fast == pytest.approx(slow, rel=0.01)


def test_default_batched_tilts_equal_tilt_then_fft_on_soul_circle(wfs: PyramidWFS, pupil: Pupil) -> None:
    """The default method (batched tilts) is the explicit tilt-then-FFT route, on SOUL's 3 lambda/D circle."""
    assert wfs.modulation_method == "tilt"
    opd = tilt_x(pupil, 0.3) + 40.0 * np.cos(2 * np.pi * pupil.y_m / 1.5)
    batched = wfs.intensity(opd, 1e4)
    explicit = wfs.intensity_explicit(opd, 1e4)
    assert np.abs(batched - explicit).max() < 1e-4 * explicit.max()


def test_slope_noise_variance_matches_eqs_2_3(wfs: PyramidWFS, pupil: Pupil) -> None:
    """500 noisy frames of a flat wavefront at low flux: measured slope variance within 5% of
    eqs. (2)-(3) on average, and within 10% per slope once averaged over 50 sub-aperture groups."""
    ccd = EMCCD(read_noise_e=0.5, excess_noise=True, dark_e_per_pixel_frame=0.02,
                background_photons_per_pixel_frame=0.1)
    rng = np.random.default_rng(42)
    for photons in (2_000.0, 20_000.0):
        mean_frame = wfs.intensity(np.zeros(pupil.mask.shape), photons)
        predicted = wfs.slope_noise_variance(mean_frame, ccd)
        slopes = np.array([wfs.slopes(ccd.read(mean_frame, rng)) for _ in range(500)])
        measured = slopes.var(axis=0)
        assert measured.mean() / predicted.mean() == pytest.approx(1.0, abs=0.05), f"{photons} photons"
        groups = np.array_split(np.argsort(predicted), 50)
        ratios = [measured[g].mean() / predicted[g].mean() for g in groups]
        assert np.all(np.abs(np.array(ratios) - 1) < 0.10), f"{photons} photons"


def test_four_pixels_per_subaperture(pupil: Pupil) -> None:
    """At 4 px per sub-aperture (160 px pupil) the tilt signal is that of 2 px, within 1%."""
    fine = Pupil(n_pixels=160)
    wfs4 = PyramidWFS(fine)
    wfs2 = PyramidWFS(pupil)
    s4 = wfs4.measure(tilt_x(fine, 0.1), 1e4)[: wfs4.n_valid_subapertures].mean()
    s2 = wfs2.measure(tilt_x(pupil, 0.1), 1e4)[: wfs2.n_valid_subapertures].mean()
    assert s4 == pytest.approx(s2, rel=0.01)


def test_bad_input_is_refused(wfs: PyramidWFS, pupil: Pupil) -> None:
    with pytest.raises(ShapeError):
        wfs.measure(np.zeros((81, 80)), 1e4)
    bad = np.zeros(pupil.mask.shape)
    bad[40, 40] = np.nan
    with pytest.raises(NonFiniteError):
        wfs.measure(bad, 1e4)
    with pytest.raises(ShapeError):
        wfs.slopes(np.zeros((100, 100)))
    frame = np.ones((120, 120))
    frame[3, 3] = np.inf
    with pytest.raises(NonFiniteError):
        wfs.slopes(frame)
    with pytest.raises(ConfigError):
        PyramidWFS(Pupil(n_pixels=90))  # not a multiple of 40 sub-apertures
    with pytest.raises(ConfigError):
        PyramidWFS(pupil, pupil_separation_subap=30)  # pupil images would overlap
