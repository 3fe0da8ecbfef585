"""The geometric Shack-Hartmann: exact tilt, and aliasing of frequencies beyond its Nyquist limit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from soul_ao.errors import ConfigError, NonFiniteError, ShapeError
from soul_ao.physics.pupil import Pupil
from soul_ao.physics.shack_hartmann import ShackHartmannWFS


@pytest.fixture(scope="module")
def pupil() -> Pupil:
    return Pupil(n_pixels=160)


@pytest.fixture(scope="module")
def wfs(pupil: Pupil) -> ShackHartmannWFS:
    return ShackHartmannWFS(pupil)


def test_geometry(wfs: ShackHartmannWFS) -> None:
    assert wfs.valid_subapertures.shape == (40, 40)
    assert wfs.pixels_per_subaperture == 4
    assert np.all(wfs.illuminated_fraction[wfs.valid_subapertures] >= 0.5)
    assert wfs.n_slopes == 2 * int(wfs.valid_subapertures.sum())


def test_pure_tilt_gives_its_gradient_everywhere(wfs: ShackHartmannWFS, pupil: Pupil) -> None:
    """An OPD of 300 nm/m along x and -120 nm/m along y reads exactly that in every sub-aperture."""
    slopes = wfs.measure(300.0 * pupil.x_m - 120.0 * pupil.y_m)
    nv = wfs.n_valid_subapertures
    np.testing.assert_allclose(slopes[:nv], 300.0, rtol=1e-12)
    np.testing.assert_allclose(slopes[nv:], -120.0, rtol=1e-12, atol=1e-9)


def test_high_frequency_aliases_to_a_low_frequency(wfs: ShackHartmannWFS, pupil: Pupil) -> None:
    """A sinusoid of period 1.5 sub-apertures (beyond Nyquist, 2 sub-apertures) is not filtered out:
    it reads as a sinusoid of period 3 sub-apertures (its alias, 1 - 2/3 = 1/3 cycle/sub-aperture),
    with the amplitude of the sub-aperture-mean gradient, A sqrt(3) / w (times cos(pi dx / P) for
    edges taken as the mean of the two straddling pixels), to 1e-10 in interior sub-apertures."""
    width_m = pupil.diameter_m / 40
    period_m = 1.5 * width_m
    amplitude_nm = 10.0
    slopes = wfs.measure(amplitude_nm * np.sin(2 * np.pi * pupil.x_m / period_m))
    nv = wfs.n_valid_subapertures
    sx, sy = slopes[:nv], slopes[nv:]
    assert np.abs(sy).max() < 1e-9
    # Interior sub-apertures: fully lit, and so are their neighbours (the edges need both pixels).
    interior = binary_erosion(wfs.illuminated_fraction == 1)[wfs.valid_subapertures]
    iy, ix = np.nonzero(wfs.valid_subapertures)
    centre_m = (ix + 0.5) * width_m - pupil.diameter_m / 2
    gain = np.sqrt(3) / width_m * np.cos(np.pi * pupil.pixel_scale_m / period_m)
    predicted = amplitude_nm * gain * np.cos(2 * np.pi * centre_m / period_m)
    np.testing.assert_allclose(sx[interior], predicted[interior], atol=1e-10 * np.abs(predicted).max())
    # The measured signal is large (comparable to a 40 nm/m tilt) and periodic with 3 sub-apertures.
    assert np.abs(sx[interior]).max() > 0.5 * amplitude_nm * gain
    sx_map = np.full((40, 40), np.nan)
    sx_map[wfs.valid_subapertures] = sx
    row = sx_map[20, 24:37]  # 13 interior sub-apertures between the obscuration and the rim
    np.testing.assert_allclose(row[3:], row[:-3], atol=1e-9)
    assert not np.allclose(row[1:], row[:-1])


def test_bad_input_is_refused(wfs: ShackHartmannWFS, pupil: Pupil) -> None:
    with pytest.raises(ShapeError):
        wfs.measure(np.zeros((80, 80)))
    bad = np.zeros(pupil.mask.shape)
    bad[80, 10] = np.nan
    with pytest.raises(NonFiniteError):
        wfs.measure(bad)
    with pytest.raises(ConfigError):
        ShackHartmannWFS(Pupil(n_pixels=80))  # 2 px per sub-aperture: too coarse
    with pytest.raises(ConfigError):
        ShackHartmannWFS(Pupil(n_pixels=170))  # not a multiple of 40
