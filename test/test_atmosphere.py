"""Physical checks of the frozen-flow von Karman atmosphere (soul_ao.physics.atmosphere).

Measured fidelity (seeds 1-5, 40 frames 9 m of wind apart, 4 SOUL-weighted layers blowing at 45, 135,
225, 315 deg, 80-pixel pupil): D(r) / von Karman theory = 0.87 .. 0.91 at 0.1 m (one pupil pixel:
bilinear sampling between screen nodes smooths it; 0.98 .. 0.99 when winds are along the axes),
0.92 .. 1.04 from 0.2 m to 2 m, 0.89 .. 1.11 at 3 to 6 m where 40 frames of an 8 m pupil no longer
average the L0 = 40 m scales well. The structure-function test allows 15 % at 0.1 m and 10 % beyond.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from soul_ao.errors import ConfigError
from soul_ao.physics.atmosphere import SOUL_LAYERS, Atmosphere, TurbulentLayer
from soul_ao.physics.pupil import Pupil
from soul_ao.physics.von_karman import phase_structure_function_rad2, r0_from_seeing, rad_to_nm

PUPIL = Pupil(n_pixels=80)


def _one_layer(pupil: Pupil, speed_m_s: float, direction_deg: float, frame_time_s: float, seed: int = 3) -> Atmosphere:
    layer = TurbulentLayer(altitude_m=0.0, weight=1.0, wind_speed_m_s=speed_m_s, wind_direction_deg=direction_deg)
    return Atmosphere(pupil, seeing_arcsec=0.8, outer_scale_m=40.0, layers=[layer], frame_time_s=frame_time_s,
                      seed=seed)


def _structure_function_nm2(maps: list[np.ndarray], mask: np.ndarray, separations_px: np.ndarray) -> np.ndarray:
    """Mean squared OPD difference over pairs of valid pixels ``s`` apart along x and along y."""
    result = []
    for s in separations_px:
        total, count = 0.0, 0
        for opd in maps:
            for a, b, ma, mb in ((opd[:, s:], opd[:, :-s], mask[:, s:], mask[:, :-s]),
                                 (opd[s:, :], opd[:-s, :], mask[s:, :], mask[:-s, :])):
                diff = (a - b)[ma & mb]
                total += float(diff @ diff)
                count += diff.size
        result.append(total / count)
    return np.array(result)


def _corr_low_removed(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Correlation of two maps on the pupil after removing piston, tip and tilt from each."""
    basis = np.column_stack([np.ones(mask.sum()), PUPIL.x_m[mask], PUPIL.y_m[mask]])
    va, vb = a[mask], b[mask]
    ra = va - basis @ np.linalg.lstsq(basis, va, rcond=None)[0]
    rb = vb - basis @ np.linalg.lstsq(basis, vb, rcond=None)[0]
    return float(ra @ rb / np.sqrt((ra @ ra) * (rb @ rb)))


def test_structure_function_matches_von_karman() -> None:
    """Summed 4-layer screen: D(r) within 15 % of theory at 0.1 m, 10 % from 0.2 m to 2 m (40 frames 9 m apart)."""
    layers = [TurbulentLayer(layer.altitude_m, layer.weight, 10.0, 45.0 + 90.0 * k) for k, layer in enumerate(SOUL_LAYERS)]
    atmosphere = Atmosphere(PUPIL, seeing_arcsec=0.8, outer_scale_m=40.0, layers=layers, frame_time_s=0.9, seed=1)
    maps = [atmosphere.step() for _ in range(40)]
    separations_px = np.array([1, 2, 4, 8, 12, 20])
    measured = _structure_function_nm2(maps, PUPIL.mask, separations_px)
    theory = rad_to_nm(1.0) ** 2 * phase_structure_function_rad2(separations_px * PUPIL.pixel_scale_m,
                                                                  atmosphere.r0_m, 40.0)
    tolerance = np.array([0.15, 0.10, 0.10, 0.10, 0.10, 0.10])
    assert np.all(np.abs(measured / theory - 1.0) < tolerance), measured / theory


def test_r0_and_layer_r0_add_up() -> None:
    """r0 at 500 nm follows the seeing; layers' r0^(-5/3) add up to the full r0^(-5/3) (1e-12)."""
    atmosphere = Atmosphere(PUPIL, seeing_arcsec=0.8, outer_scale_m=40.0, layers=SOUL_LAYERS, frame_time_s=1e-3,
                            seed=0)
    assert atmosphere.r0_m == pytest.approx(r0_from_seeing(0.8), rel=1e-12)
    assert atmosphere.r0_m == pytest.approx(0.1263, abs=1e-4)
    total = sum(r ** (-5 / 3) for r in atmosphere.layer_r0_m)
    assert total == pytest.approx(atmosphere.r0_m ** (-5 / 3), rel=1e-12)


@pytest.mark.parametrize(("n_pixels", "direction_deg", "shift_px"),
                         [(80, 0.0, (0, 2)), (80, 90.0, (2, 0)), (80, 225.0, (-1, -1)), (160, 180.0, (0, -3))])
def test_frozen_flow_shifts_the_screen(n_pixels: int, direction_deg: float, shift_px: tuple[int, int]) -> None:
    """After n frames the map is the earlier one moved by v n dt along the wind (correlation > 0.99)."""
    pupil = PUPIL if n_pixels == 80 else Pupil(n_pixels=n_pixels)
    frames = 8
    shift_m = math.hypot(*shift_px) * pupil.pixel_scale_m
    atmosphere = _one_layer(pupil, speed_m_s=10.0, direction_deg=direction_deg, frame_time_s=shift_m / 10.0 / frames)
    before = atmosphere.step()
    for _ in range(frames):
        after = atmosphere.step()
    dy, dx = shift_px
    n = pupil.n_pixels
    rows, cols = slice(max(dy, 0), n + min(dy, 0)), slice(max(dx, 0), n + min(dx, 0))
    rows0, cols0 = slice(max(-dy, 0), n + min(-dy, 0)), slice(max(-dx, 0), n + min(-dx, 0))
    both = pupil.mask[rows, cols] & pupil.mask[rows0, cols0]
    a, b = after[rows, cols][both], before[rows0, cols0][both]
    assert np.corrcoef(a, b)[0, 1] > 0.99
    # The same pixels, unshifted, have moved on: the check is not trivially true.
    assert np.corrcoef(after[pupil.mask], before[pupil.mask])[0, 1] < np.corrcoef(a, b)[0, 1]


def test_same_seed_same_sequence_other_seed_differs() -> None:
    """Bit-identical sequence for one seed; another seed gives an uncorrelated field (|corr| < 0.5)."""
    kwargs = dict(seeing_arcsec=0.8, outer_scale_m=40.0, layers=SOUL_LAYERS, frame_time_s=1e-3)
    first, again, other = (Atmosphere(PUPIL, seed=s, **kwargs) for s in (5, 5, 6))
    for _ in range(30):
        a, b, c = first.step(), again.step(), other.step()
        assert np.array_equal(a, b)
    assert first.frame == 30
    assert abs(_corr_low_removed(a, c, PUPIL.mask)) < 0.5


def _laplacian(opd: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Discrete Laplacian of the OPD where all five pixels are valid: a white, pixel-scale statistic.

    Von Karman power is concentrated in the lowest modes, so two independent 8 m maps correlate by
    +-0.3 even after piston and tilt are removed; their Laplacians (PSD ~ f^(1/3)) do not (~0.02).
    """
    inner = mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    lap = opd[:-2, 1:-1] + opd[2:, 1:-1] + opd[1:-1, :-2] + opd[1:-1, 2:] - 4 * opd[1:-1, 1:-1]
    return lap[inner]


def test_sequence_does_not_repeat() -> None:
    """After the wind carried the layer > 10 buffer lengths (~650 m), no frame repeats the first.

    Laplacian correlation with the first frame stays < 0.1 (a repeat would give ~1; a shift by a few
    pixels, as the next test shows, gives > 0.99 on the OPD itself).
    """
    atmosphere = _one_layer(PUPIL, speed_m_s=25.0, direction_deg=30.0, frame_time_s=0.33)  # 8.25 m per frame
    start = _laplacian(atmosphere.opd_nm(), PUPIL.mask)
    correlations = [np.corrcoef(start, _laplacian(atmosphere.step(), PUPIL.mask))[0, 1] for _ in range(80)]
    assert max(abs(c) for c in correlations) < 0.1
    assert np.isfinite(atmosphere.opd_nm()).all()


def test_live_seeing_change_scales_opd() -> None:
    """set_seeing rescales the OPD by (seeing ratio)^(5/6), and the later frames stay the same field."""
    kwargs = dict(outer_scale_m=40.0, layers=SOUL_LAYERS, frame_time_s=1e-3, seed=9)
    changed, reference = Atmosphere(PUPIL, seeing_arcsec=0.8, **kwargs), Atmosphere(PUPIL, seeing_arcsec=0.8, **kwargs)
    for _ in range(5):
        changed.step(), reference.step()
    before = changed.opd_nm()[PUPIL.mask]
    changed.set_seeing(1.2)
    factor = (1.2 / 0.8) ** (5 / 6)
    assert changed.opd_nm()[PUPIL.mask].std() / before.std() == pytest.approx(factor, rel=1e-9)
    assert changed.r0_m == pytest.approx(r0_from_seeing(1.2), rel=1e-12)
    for _ in range(10):
        np.testing.assert_allclose(changed.step(), factor * reference.step(), rtol=1e-9, atol=1e-9)


def test_set_wind_speed_zero_freezes_layer() -> None:
    """A layer with its wind set to 0 m/s stops moving (continuity at the change: same map)."""
    atmosphere = _one_layer(PUPIL, speed_m_s=20.0, direction_deg=0.0, frame_time_s=1e-3)
    for _ in range(7):
        atmosphere.step()
    current = atmosphere.opd_nm()
    atmosphere.set_wind(0, 0.0, 0.0)
    np.testing.assert_array_equal(atmosphere.step(), current)
    with pytest.raises(ConfigError, match="layer_index"):
        atmosphere.set_wind(1, 1.0, 0.0)
    with pytest.raises(ConfigError, match="wind_speed_m_s"):
        atmosphere.set_wind(0, -1.0, 0.0)


@pytest.mark.parametrize(("change", "match"), [
    (dict(seeing_arcsec=0.0), "seeing_arcsec"),
    (dict(seeing_arcsec=float("nan")), "seeing_arcsec"),
    (dict(outer_scale_m=-1.0), "outer_scale_m"),
    (dict(frame_time_s=0.0), "frame_time_s"),
    (dict(layers=[TurbulentLayer(0.0, 0.5, 1.0, 0.0)]), "sum to 1"),
    (dict(layers=[TurbulentLayer(0.0, 1.2, 1.0, 0.0), TurbulentLayer(0.0, -0.2, 1.0, 0.0)]), r"weight .*-0\.2"),
    (dict(layers=[TurbulentLayer(0.0, 1.0, -3.0, 0.0)]), r"wind_speed_m_s .*-3\.0"),
    (dict(layers=[TurbulentLayer(0.0, 1.0, 3.0, float("nan"))]), "wind_direction_deg"),
    (dict(layers=[]), "layers"),
])
def test_bad_input_refused(change: dict, match: str) -> None:
    """Impossible configurations raise ConfigError naming the value."""
    kwargs = dict(seeing_arcsec=0.8, outer_scale_m=40.0, layers=[TurbulentLayer(0.0, 1.0, 5.0, 0.0)],
                  frame_time_s=1e-3, seed=0)
    kwargs.update(change)
    with pytest.raises(ConfigError, match=match):
        Atmosphere(PUPIL, **kwargs)


def test_bad_live_seeing_refused() -> None:
    """set_seeing refuses a non-positive or NaN seeing and leaves the OPD untouched."""
    atmosphere = _one_layer(PUPIL, speed_m_s=5.0, direction_deg=0.0, frame_time_s=1e-3)
    current = atmosphere.opd_nm()
    for bad in (-0.5, float("nan")):
        with pytest.raises(ConfigError, match="seeing_arcsec"):
            atmosphere.set_seeing(bad)
    np.testing.assert_array_equal(atmosphere.opd_nm(), current)


@pytest.mark.parametrize("direction_deg", [0.0, 90.0, 180.0, 270.0])
def test_axis_aligned_sampling_matches_the_general_path(direction_deg: float) -> None:
    """Winds along the grid axes are sampled by strided slices; a wind 1e-6 deg off the axis takes
    the general (gathered) path: the two maps agree to 1e-5 of the OPD's range over 30 frames."""
    fast = _one_layer(PUPIL, speed_m_s=17.0, direction_deg=direction_deg, frame_time_s=1e-3)
    general = _one_layer(PUPIL, speed_m_s=17.0, direction_deg=direction_deg + 1e-6, frame_time_s=1e-3)
    assert fast._screens[0].axis_aligned and not general._screens[0].axis_aligned
    for _ in range(30):
        a, b = fast.step(), general.step()
        assert np.abs(a - b).max() < 1e-5 * np.abs(a).max()
        assert not a[~PUPIL.mask].any() and not b[~PUPIL.mask].any()
