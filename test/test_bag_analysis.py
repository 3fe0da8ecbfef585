"""Offline analysis recovers known variances, PSDs, injected turbulence and force-power ratios."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from soul_ao.bag import analysis as an
from soul_ao.bag.cdr import encode_frame
from soul_ao.bag.plots import plot_force_histogram, plot_modal_rms
from soul_ao.bag.writer import BagWriter
from soul_ao.errors import BagError, NonFiniteError, ShapeError

FS = 1000.0  # Hz
T0 = 10**18


def _closed_loop(n: int, m: int, delay: int, gain: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrator loop on AR(1) turbulence: res(k) = turb(k) - cmd(k - delay), cmd(k) = cmd(k-1) + g res(k)."""
    rng = np.random.default_rng(seed)
    b, a = [1.0], [1.0, -0.99]
    turb = signal.lfilter(b, a, rng.normal(0, 10, (n, m)), axis=0) * (1.0 / (1 + np.arange(m)))
    res = np.zeros((n, m))
    cmd = np.zeros((n, m))
    for k in range(n):
        applied = cmd[k - delay] if k >= delay else 0.0
        res[k] = turb[k] - applied
        cmd[k] = (cmd[k - 1] if k else 0.0) + gain * res[k]
    return turb, res, cmd


def _write(path: Path, topics: dict[str, np.ndarray], skip: set[int] = frozenset()) -> Path:
    with BagWriter(path) as w:
        for t in topics:
            w.add_topic(t)
        n = len(next(iter(topics.values())))
        for k in range(n):
            if k in skip:
                continue
            for t, arr in topics.items():
                w.write(t, encode_frame(k, arr[k], ["modes"]), T0 + int(k * 1e6))
    return path


def test_variance_from_synthetic_bag(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    sigma = 100.0 / (1 + np.arange(20))  # nm
    res = rng.normal(0, 1, (10_000, 20)) * sigma
    bag = _write(tmp_path / "var", {"/soul/modal_measurement": res})
    s = an.summarize_bag(bag, frame_rate_hz=FS, delay_frames=2)
    rel = s.residual_variance_nm2 / sigma**2 - 1
    assert np.max(np.abs(rel)) < 0.05  # 1.4 % standard error at 10,000 frames
    assert s.strehl_source.startswith("marechal") and 0 < s.long_exposure_strehl < 1


def test_ar1_psd_matches_analytic() -> None:
    a, sig_e = 0.9, 5.0
    rng = np.random.default_rng(4)
    x = signal.lfilter([1.0], [1.0, -a], rng.normal(0, sig_e, (40_000, 3)), axis=0)
    f, p = an.modal_psd(x, FS, nperseg=512)
    analytic = 2 * sig_e**2 / FS / np.abs(1 - a * np.exp(-2j * np.pi * f / FS)) ** 2
    for lo, hi in ((5, 50), (50, 200), (200, 480)):
        band = (f >= lo) & (f <= hi)
        ratio = p[band].mean(axis=0) / analytic[band].mean()
        assert np.all(np.abs(ratio - 1) < 0.10), (lo, hi, ratio)
    # Parseval: the PSD integrates to the variance, within 8 % (per-segment mean removal drops the
    # lowest-frequency power of this red process: analytic variance 25 / (1 - 0.81) = 131.6 nm^2)
    var = np.trapezoid(p, f, axis=0)
    assert np.allclose(var, sig_e**2 / (1 - a**2), rtol=0.08)


def test_pseudo_open_loop_recovers_turbulence_exactly() -> None:
    turb, res, cmd = _closed_loop(2000, 10, delay=2, gain=0.4, seed=5)
    pol = an.pseudo_open_loop(res, cmd, 2)
    assert np.allclose(pol, turb[2:], rtol=0, atol=1e-9)
    # the loop rejects low frequencies: |RTF|^2 << 1 at low f, about 1 or more near Nyquist
    f, rtf2 = an.rejection_transfer(res[2:], pol, FS, [slice(0, 10)], nperseg=256)
    assert rtf2[(f > 0) & (f < 10), 0].mean() < 0.05
    assert rtf2[f > 300, 0].mean() > 0.8


def test_pol_through_bag_and_gaps(tmp_path: Path) -> None:
    turb, res, cmd = _closed_loop(3000, 8, delay=2, gain=0.5, seed=6)
    bag = _write(tmp_path / "loop", {"/soul/modal_measurement": res, "/soul/modal_command": cmd})
    s = an.summarize_bag(bag, frame_rate_hz=FS, delay_frames=2)
    assert np.allclose(s.pol_rms_nm, turb[2:].std(axis=0), rtol=1e-4)  # float32 storage
    assert s.rtf2 is not None and s.gaps["/soul/modal_command"].size == 0

    gap_bag = _write(tmp_path / "gap", {"/soul/modal_measurement": res[:100], "/soul/modal_command": cmd[:100]}, skip={40, 41})
    with pytest.raises(BagError, match=r"not consecutive after frame\(s\) \[39\]"):
        an.summarize_bag(gap_bag, frame_rate_hz=FS, delay_frames=2)
    only_res = _write(tmp_path / "res", {"/soul/modal_measurement": res[:100]}, skip={7})
    s2 = an.summarize_bag(only_res, frame_rate_hz=FS)
    assert s2.gaps["/soul/modal_measurement"].tolist() == [7] and s2.frames.size == 99


def test_compare_force_power_scaled_by_0_74() -> None:
    rng = np.random.default_rng(7)
    forces_a = rng.normal(0, 0.3, (500, 672))
    res = rng.normal(0, 10, (500, 50))
    a = an.summarize_arrays(residual_modes=res, frame_rate_hz=FS, forces=forces_a)
    b = an.summarize_arrays(residual_modes=res * 0.9, frame_rate_hz=FS, forces=0.74 * forces_a)
    c = an.compare(a, b)
    assert c.force_power_diff_percent == pytest.approx((0.74**2 - 1) * 100, abs=1e-9)  # -45.24 %
    assert round(c.force_power_diff_percent, 1) == -45.2
    assert c.residual_variance_diff_percent == pytest.approx(-19.0, abs=1e-9)
    assert c.long_exposure_strehl_b > c.long_exposure_strehl_a
    assert "-45.2 %" in c.table("pure", "leaky")
    power_a = an.force_power(forces_a)
    assert power_a == pytest.approx(672 * 0.09, rel=0.02)


def test_refuses_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ShapeError):
        an.modal_variance(np.zeros((5, 2, 2)))
    bad = np.ones((10, 3))
    bad[4, 1] = np.nan
    with pytest.raises(NonFiniteError, match="row 4, channel 1"):
        an.modal_variance(bad)
    with pytest.raises(BagError, match="no residual topic /soul/modal_measurement"):
        an.summarize_bag(_write(tmp_path / "other", {"/soul/strehl": np.ones((5, 1))}), frame_rate_hz=FS)


def test_plots_draw_the_summaries_numbers_and_write_a_png_that_reads_back(tmp_path: Path, monkeypatch) -> None:
    """What a plot draws is the summary's (each curve's points, the densities' unit area, the power
    difference of 0.74 x the forces: 0.74^2 - 1 = -45.2 %), and the file is a PNG of the figure's size."""
    import matplotlib.image
    from soul_ao.bag import plots

    turb, res, cmd = _closed_loop(600, 20, delay=2, gain=0.4, seed=8)
    rng = np.random.default_rng(9)
    f = rng.normal(0, 0.3, (600, 672))
    a = an.summarize_arrays(residual_modes=res, modal_commands=cmd, frame_rate_hz=FS, forces=f)
    b = an.summarize_arrays(residual_modes=res, modal_commands=0.5 * cmd, frame_rate_hz=FS, forces=0.74 * f)
    figures = []
    save = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path: (figures.append(fig), save(fig, path))[1])
    modal = plot_modal_rms({"A": a, "B": b}, tmp_path / "modal.png")
    forces = plot_force_histogram(a, b, tmp_path / "forces.png")
    modal_ax, forces_ax = (fig.axes[0] for fig in figures)

    curves = {line.get_label(): line.get_ydata() for line in modal_ax.get_lines()}
    assert set(curves) == {"A: residual", "A: turbulence (pseudo-open loop)", "B: residual",
                           "B: turbulence (pseudo-open loop)"}
    for label, s in (("A", a), ("B", b)):
        np.testing.assert_array_equal(curves[f"{label}: residual"], s.residual_rms_nm)
        np.testing.assert_array_equal(curves[f"{label}: turbulence (pseudo-open loop)"], s.pol_rms_nm)
    assert modal_ax.get_yscale() == "log"

    stairs = [p for p in forces_ax.patches if hasattr(p, "get_data")]
    assert len(stairs) == 2
    for step in stairs:
        values, edges = step.get_data()[:2]
        assert np.sum(values * np.diff(edges)) == pytest.approx(1.0)          # a probability density
    legend = [t.get_text() for t in forces_ax.get_legend().get_texts()]
    assert any("(-45.2 % vs A)" in t for t in legend), legend
    assert b.force_power / a.force_power == pytest.approx(0.74**2)

    for out in (modal, forces):
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        image = matplotlib.image.imread(out)
        assert image.shape[:2] == (500, 750)                                  # 7.5 x 5 in at 100 dpi
        assert image[..., :3].std() > 0.05                                     # not a blank canvas
