"""The ASM and its KL basis: geometry, orthonormality, turbulence statistics, fitting error."""

from __future__ import annotations

import numpy as np
import pytest

from soul_ao.physics.asm import AdaptiveSecondary, apply_limits, ring_layout
from soul_ao.physics.atmosphere import Atmosphere, TurbulentLayer
from soul_ao.physics.modal_basis import build_kl_basis
from soul_ao.physics.pupil import Pupil
from soul_ao.physics.von_karman import r0_from_seeing

R0_M = r0_from_seeing(0.8)
L0_M = 40.0


@pytest.fixture(scope="module")
def pupil():
    return Pupil(8.222, 0.111, 80)


@pytest.fixture(scope="module")
def asm(pupil):
    return AdaptiveSecondary(pupil)


@pytest.fixture(scope="module")
def basis(asm):
    return build_kl_basis(asm, 600, r0_m=R0_M, outer_scale_m=L0_M)


@pytest.fixture(scope="module")
def screens(pupil):
    """40 single-layer screens 30 m apart (a 30 m/s wind, 1 s frames): nearly independent."""
    layer = [TurbulentLayer(0.0, 1.0, 30.0, 0.0)]
    atmosphere = Atmosphere(pupil, seeing_arcsec=0.8, outer_scale_m=L0_M, layers=layer, frame_time_s=1.0, seed=7)
    return np.array([atmosphere.step()[pupil.mask] for _ in range(40)])


def test_lbt672_geometry(pupil):
    x, y = ring_layout(672, 8.222, 0.111)
    r = np.hypot(x, y)
    assert x.size == 672
    assert r.min() == pytest.approx(0.111 * 8.222 / 2) and r.max() == pytest.approx(8.222 / 2)  # edge to edge
    assert np.unique(np.round(r, 6)).size == 14                       # 14 rings, as LBT672


def test_modes_are_orthonormal_and_piston_free(basis):
    n_pix = basis.modes_opd.shape[0]
    gram = basis.modes_opd.T @ basis.modes_opd / n_pix
    assert np.abs(gram - np.eye(basis.n_modes)).max() < 1e-10
    assert np.abs(basis.modes_opd.mean(axis=0)).max() < 1e-10


def test_modes_ordered_by_variance_and_made_by_the_mirror(basis, asm):
    assert np.all(np.diff(basis.variance_nm2) <= 1e-9 * basis.variance_nm2[0])
    # M gives the actuator positions (surface) that make each mode's OPD (twice the surface)
    assert np.abs(2 * asm.influence @ basis.modes_to_commands - basis.modes_opd).max() < 1e-9


def test_modal_variance_matches_von_karman(basis, screens):
    """Variance of the modal coefficients of simulated screens against the KL eigenvalues (theory).

    40 screens give each mode's variance to +-22% (1 sigma); averaged over groups of 20 modes the
    statistical error is ~5%, so we ask for 20% per group on the first 300 modes.
    """
    coefficients = np.array([basis.project(s - s.mean()) for s in screens])
    measured = (coefficients**2).mean(axis=0)
    for first in range(0, 300, 20):
        group = slice(first, first + 20)
        ratio = measured[group].sum() / basis.variance_nm2[group].sum()
        assert 0.8 < ratio < 1.2, f"modes {first + 1}-{first + 20}: measured/theory = {ratio:.2f}"


def test_fitting_error_falls_with_mode_count(basis, screens):
    """The residual after fitting N modes falls with N as the KL eigenvalues say.

    Residual(N) - residual(600) is the variance of modes N+1..600, which theory gives as the sum of
    their eigenvalues (15% tolerance: 40 screens); what remains at 600 modes is the mirror's own
    fitting error (shapes it cannot make), which must stay below the 50-mode residual by a wide margin.
    """
    counts = np.array([50, 100, 200, 400, 600])
    centred = screens - screens.mean(axis=1, keepdims=True)
    total = (centred**2).mean()
    coefficients = centred @ basis.modes_opd / basis.modes_opd.shape[0]
    residual = np.array([total - (coefficients[:, :n] ** 2).sum(axis=1).mean() for n in counts])
    assert np.all(np.diff(residual) < 0)
    for n, measured in zip(counts[:-1], residual[:-1] - residual[-1]):
        theory = basis.variance_nm2[n:].sum()
        assert measured == pytest.approx(theory, rel=0.15), f"modes {n + 1}-600"
    assert residual[-1] < 0.4 * residual[0]


def test_stiffness_makes_high_orders_cost_force(asm, basis):
    """Force = K x with K the shell's bending stiffness: a high-order mode needs far more force."""
    forces = asm.forces_n(basis.modes_to_commands * 100.0)          # every mode at 100 nm rms
    rms = np.sqrt((forces**2).mean(axis=0))
    assert rms[499] > 10 * rms[:10].max()
    assert np.all(np.diff(rms[::50]) > 0)                             # force grows with mode order
    eigenvalues = np.linalg.eigvalsh(asm.stiffness_n_per_m)
    assert eigenvalues.min() > 0                                      # stable, invertible


def test_limits_are_never_exceeded(asm, basis):
    inverse = np.linalg.inv(asm.stiffness_n_per_m)
    rng = np.random.default_rng(3)
    big = basis.modes_to_commands[:, 300:500] @ rng.normal(0, 2000, 200)   # a command far beyond the force limit
    report = apply_limits(asm, big, inverse)
    assert report.n_force_clipped > 0
    assert np.abs(report.forces_n).max() <= asm.force_limit_n * (1 + 1e-9)
    assert np.abs(report.positions_nm).max() <= asm.stroke_limit_nm
    small = basis.modes_to_commands[:, :10] @ rng.normal(0, 50, 10)
    ok = apply_limits(asm, small, inverse)
    assert not ok.violated and np.array_equal(ok.positions_nm, small)
