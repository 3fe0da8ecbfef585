"""Independent anchors for the turbulence: textbook numbers, not the project's own von Karman closed form.

The atmosphere's, the KL variances' and the fitting-error tests compare against
:mod:`soul_ao.physics.von_karman`, the same functions that make the screens and the basis, so a wrong
constant there would pass them all. These tests pin that module, and the screens made from it, to
numbers written in the literature:

- Kolmogorov's structure function ``D(r) = 6.88 (r/r0)^(5/3)`` (Fried 1966; Roddier 1981, Prog. Opt. 19)
  and its first von Karman correction ``1 - 1.485 (r/L0)^(1/3)`` (the small-``r`` series of
  ``x^(5/6) K_(5/6)(x)``, as in Conan 2000 / Sasiela 1994);
- Roddier's (1981) phase power spectrum ``W(f) = 0.023 r0^(-5/3) f^(-11/3)`` (``f`` in cycles/m), in its
  von Karman form ``0.023 r0^(-5/3) (f^2 + L0^-2)^(-11/6)``, integrated numerically here: its integral is
  the phase variance ``(6 pi / 5) 0.0229 (L0/r0)^(5/3) = 0.0863 (L0/r0)^(5/3)`` and its Hankel transform
  the structure function;
- the fitting error of 600 modes at 0.8": between the continuous-facesheet fitting law
  ``0.23 (d/r0)^(5/3)`` (Hudgin 1977, the coefficient quoted in Hardy 1998 for Gaussian influence
  functions) on the pitch ``d`` of 600 modes over the pupil's area, and Noll's (1976) residual after
  ``J`` Zernike modes, ``0.2944 J^(-sqrt(3)/2) (D/r0)^(5/3)`` with ``J = 601`` (the KL modes do better
  than Zernikes), 77-88 nm; measured on the project's own screens and KL basis.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate
from scipy.special import j0

from soul_ao.physics.asm import AdaptiveSecondary
from soul_ao.physics.atmosphere import Atmosphere, TurbulentLayer
from soul_ao.physics.modal_basis import build_kl_basis
from soul_ao.physics.pupil import Pupil
from soul_ao.physics.von_karman import (phase_structure_function_rad2, phase_variance_rad2, r0_from_seeing,
                                        rad_to_nm)

R0_M = r0_from_seeing(0.8)                      # 0.126 m at 500 nm
L0_M = 40.0
RODDIER_PSD = 0.023                             # rad^2 m^(5/3) per (cycles/m)^2, Roddier 1981


def roddier_psd(f_cycles_m: np.ndarray | float, r0_m: float, outer_scale_m: float):
    """Roddier's phase PSD, von Karman form: ``0.023 r0^(-5/3) (f^2 + L0^-2)^(-11/6)`` (rad^2 m^2)."""
    return RODDIER_PSD * r0_m ** (-5 / 3) * (np.asarray(f_cycles_m) ** 2 + outer_scale_m ** -2) ** (-11 / 6)


@pytest.mark.parametrize("outer_scale_m", [40.0, 1000.0])
def test_structure_function_tends_to_kolmogorov_6_88(outer_scale_m):
    """D(r) = 6.88 (r/r0)^(5/3) (1 - 1.485 (r/L0)^(1/3)) for r << L0, to 0.2 % (6.88 is 6.8839 rounded)."""
    r = np.array([0.01, 0.03, 0.1, 0.3]) * outer_scale_m / 40.0
    textbook = 6.88 * (r / R0_M) ** (5 / 3) * (1 - 1.485 * (r / outer_scale_m) ** (1 / 3))
    ratio = phase_structure_function_rad2(r, R0_M, outer_scale_m) / textbook
    np.testing.assert_allclose(ratio, 1.0, atol=2e-3)


def test_phase_variance_is_0_0863_L0_over_r0_to_the_5_3():
    """The total phase variance is 0.0863 (L0/r0)^(5/3) rad^2, whatever r0 and L0."""
    for r0_m, outer_scale_m in ((R0_M, L0_M), (0.2, 25.0), (0.05, 100.0)):
        coefficient = phase_variance_rad2(r0_m, outer_scale_m) / (outer_scale_m / r0_m) ** (5 / 3)
        assert coefficient == pytest.approx(0.0863, abs=5e-5)


def test_variance_and_structure_function_agree_with_roddiers_spectrum():
    """Numerical integrals of Roddier's 0.023 spectrum give the module's variance and D(r) to 1 %.

    (0.023 is 0.0229 rounded: the integrals are 0.46 % above the exact closed form.)
    """
    variance = integrate.quad(lambda f: roddier_psd(f, R0_M, L0_M) * 2 * np.pi * f, 0, np.inf, limit=500)[0]
    assert variance == pytest.approx(phase_variance_rad2(R0_M, L0_M), rel=0.01)
    assert variance / (L0_M / R0_M) ** (5 / 3) == pytest.approx(0.0863, rel=0.01)
    for r in (0.1, 1.0, 5.0):
        structure = integrate.quad(lambda f: 2 * roddier_psd(f, R0_M, L0_M) * (1 - j0(2 * np.pi * f * r))
                                   * 2 * np.pi * f, 0, 200 / r, limit=2000)[0]
        assert structure == pytest.approx(phase_structure_function_rad2(np.array([r]), R0_M, L0_M)[0], rel=0.01)


def test_fitting_error_of_600_modes_at_0_8_arcsec_is_77_to_88_nm():
    """The project's screens minus their 600-mode KL fit: 77-88 nm rms, the textbook range at 0.8"."""
    pupil = Pupil(8.222, 0.111, 80)
    area_m2 = np.pi / 4 * 8.222 ** 2 * (1 - 0.111 ** 2)
    pitch_m = np.sqrt(area_m2 / 600)                                          # 0.296 m per mode
    hudgin_nm = rad_to_nm(np.sqrt(0.23 * (pitch_m / R0_M) ** (5 / 3)))          # 77.5 nm
    noll_nm = rad_to_nm(np.sqrt(0.2944 * 601 ** (-np.sqrt(3) / 2) * (8.222 / R0_M) ** (5 / 3)))   # 87.7 nm
    assert 77 < hudgin_nm < noll_nm < 88
    basis = build_kl_basis(AdaptiveSecondary(pupil), 600, r0_m=R0_M, outer_scale_m=L0_M)
    layer = [TurbulentLayer(0.0, 1.0, 30.0, 0.0)]                              # 30 m between screens
    atmosphere = Atmosphere(pupil, seeing_arcsec=0.8, outer_scale_m=L0_M, layers=layer, frame_time_s=1.0, seed=7)
    screens = np.array([atmosphere.step()[pupil.mask] for _ in range(40)])
    screens -= screens.mean(axis=1, keepdims=True)
    coefficients = screens @ basis.modes_opd / basis.modes_opd.shape[0]
    fitting_nm = np.sqrt(((screens ** 2).mean(axis=1) - (coefficients ** 2).sum(axis=1)).mean())
    assert hudgin_nm < fitting_nm < noll_nm, f"600-mode fitting error {fitting_nm:.1f} nm"
