"""Figures and run figures as a reader sees them: titles naming the run, legends that explain the
lines, densities, the force limit, no Nyquist bin, the PSF's peak as the SR; parameter changes made
during a run told apart from the starting values."""

from __future__ import annotations

import numpy as np
import pytest

import soul_ao.bag.plots as plots
from soul_ao.bag import analysis as an
from soul_ao.bag.events import ParameterChange, split_timeline
from soul_ao.bag.plots import RunInfo

FS = 1000.0
INFO = RunInfo("soul_20260101_120000", profile="commissioning", band="H", frame_rate_hz=FS, seeing_arcsec=0.8,
               magnitude_r=9.0, frames=(0, 1999), force_limit_n=0.5, wavelength_nm=1650.0)


@pytest.fixture
def figures(monkeypatch):
    """The matplotlib figures the plot functions make (instead of writing them)."""
    made = []

    def keep(fig, path):
        made.append(fig)
        return path

    monkeypatch.setattr(plots, "_save", keep)
    return made


def _summary(n=2000, seed=0, force_scale=1.0):
    rng = np.random.default_rng(seed)
    res = rng.normal(0, 10, (n, 50))
    cmd = rng.normal(0, 50, (n, 50))
    forces = rng.normal(0, 0.1 * force_scale, (n, 672))
    return an.summarize_arrays(residual_modes=res, modal_commands=cmd, frame_rate_hz=FS, forces=forces,
                               strehl=np.concatenate([[0.0, 0.0], np.full(n - 2, 0.7)]))


def test_every_figure_is_titled_with_the_run(figures, tmp_path):
    s = _summary()
    plots.plot_modal_rms({"A": s}, tmp_path / "m.png", infos={"A": INFO})
    plots.plot_psd(s, tmp_path / "p.png", info=INFO)
    plots.plot_rtf(s, s.rtf2, tmp_path / "r.png", info=INFO)
    plots.plot_strehl(s, tmp_path / "s.png", info=INFO)
    plots.plot_forces(s, tmp_path / "f.png", info=INFO, force_limit_n=0.5)
    plots.plot_force_histogram(s, s, tmp_path / "h.png", infos=[INFO, INFO], force_limit_n=0.5)
    for fig in figures:
        title = fig.axes[0].get_title()
        assert "soul_20260101_120000, profile commissioning, H band, 1000 Hz, seeing 0.8\", R = 9" in title, title


def test_rtf_legend_explains_measured_and_theory_and_the_nyquist_bin_is_gone(figures, tmp_path):
    s = _summary()
    plots.plot_rtf(s, s.rtf2, tmp_path / "r.png", info=INFO)
    plots.plot_psd(s, tmp_path / "p.png", info=INFO)
    rtf, psd = figures
    labels = [t.get_text() for t in rtf.axes[0].get_legend().get_texts()]
    assert "solid: measured, PSD(residual) / PSD(pseudo-open loop)" in labels
    assert "dashed: theory for the g, f in use" in labels
    for fig in (rtf, psd):
        x = fig.axes[0].get_lines()[0].get_xdata()
        assert x[0] > 0 and x[-1] < FS / 2 and s.psd_f_hz[-1] == FS / 2     # DC and Nyquist not drawn


def test_strehl_axis_names_the_band_and_the_flat_mirror_frames_are_not_drawn(figures, tmp_path):
    s = _summary()
    plots.plot_strehl(s, tmp_path / "s.png", info=INFO)
    ax = figures[0].axes[0]
    assert ax.get_ylabel() == "Strehl ratio in H (1650 nm)"
    y = ax.get_lines()[0].get_ydata()
    assert y.min() == pytest.approx(0.7)                    # frames 0, 1 (SR 0, before the first correction)


def test_force_histograms_are_densities_with_the_limit_power_explained_and_log_option(figures, tmp_path):
    long, short = _summary(2000, seed=1), _summary(500, seed=2)
    edges, da, db = an.force_densities(long.forces, short.forces)
    width = np.diff(edges)
    assert (da * width).sum() == pytest.approx(1.0) and (db * width).sum() == pytest.approx(1.0)
    assert np.abs(da - db).max() < 0.1 * da.max()           # same distribution, 4x the frames: same heights
    plots.plot_force_histogram(long, short, tmp_path / "h.png", force_limit_n=0.5, log_counts=True)
    ax = figures[0].axes[0]
    assert ax.get_yscale() == "log" and ax.get_ylabel() == "probability density [1/N]"
    assert sorted(line.get_xdata()[0] for line in ax.get_lines()
                  if line.get_linestyle() == ":" and len(line.get_xdata()))[:2] == [-0.5, 0.5]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(t.startswith("power = mean over frames of the sum over actuators of force") for t in labels)
    assert any("force limit +-0.5 N" in t for t in labels)


def test_long_exposure_psf_peak_is_the_strehl_ratio():
    n = 64
    y, x = np.mgrid[:n, :n] - (n - 1) / 2
    mask = np.hypot(x, y) < n / 2 - 1
    flat = an.long_exposure_psf(np.zeros((3, n, n)), mask, 1650.0)
    assert flat.strehl == pytest.approx(1.0, abs=1e-12)
    rng = np.random.default_rng(0)
    sigma_rad = 0.3
    maps = rng.normal(0, sigma_rad * 1650.0 / (2 * np.pi), (20, n, n))
    psf = an.long_exposure_psf(maps, mask, 1650.0)
    assert psf.strehl == pytest.approx(np.exp(-sigma_rad**2), rel=0.02)   # Marechal, white phase


def _c(t, node, name, value, source, frame=None):
    return ParameterChange(t, node, name, value, frame, source)


def test_changes_during_the_run_are_told_apart_from_starting_values_and_paired_with_their_frame():
    timeline = [
        _c(1, "/soul/controller", "use_sim_time", False, "parameter_events:new"),
        _c(1, "/soul/controller", "start_type_description_service", True, "parameter_events:new"),
        _c(1, "/soul/controller", "gain_scale", 1.0, "parameter_events:new"),
        _c(1, "/soul/controller", "overrides", None, "parameter_events:new"),
        _c(50, "/soul/controller", "gain_scale", 0.5, "parameter_events:changed"),
        _c(60, "/soul/controller", "gain_scale", 0.5, "loop_events", frame=1234),
        _c(70, "/soul/recorder", "something", 3, "parameter_events:changed"),
        _c(80, "/soul/asm", "force_limit_n", 0.4, "loop_events", frame=2000),
    ]
    starting, changes = split_timeline(timeline)
    assert [(c.name, c.value) for c in starting] == [("gain_scale", 1.0), ("overrides", None)]
    assert [(c.node, c.name, c.value, c.set_time_ns, c.effect_time_ns, c.frame) for c in changes] == [
        ("/soul/controller", "gain_scale", 0.5, 50, 60, 1234),
        ("/soul/recorder", "something", 3, 70, None, None),
        ("/soul/asm", "force_limit_n", 0.4, None, 80, 2000),
    ]
