"""PNG plots of run summaries like the paper's Figs. 5 to 7 (matplotlib, Agg backend, no display).

Every figure has a title naming the run (bag, profile, band, rate, seeing, guide-star magnitude:
:class:`RunInfo`). Welch PSDs lose their last bin (the Nyquist frequency, where a one-sided
periodogram of an even segment holds half the weight of the others: a step that is an artefact of
the estimator, not of the loop).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from soul_ao.bag.analysis import BagSummary, LongExposurePSF, force_densities, percent_diff  # noqa: E402
from soul_ao.errors import BagError  # noqa: E402

#: What the force "power" figure is, for legends and the text output.
POWER_WORDS = "power = mean over frames of the sum over actuators of force$^2$"


@dataclass(frozen=True)
class RunInfo:
    """What a figure's title says of a run (None: unknown)."""

    name: str
    profile: str | None = None
    band: str | None = None
    frame_rate_hz: float | None = None
    seeing_arcsec: float | None = None
    magnitude_r: float | None = None
    frames: tuple[int, int] | None = None
    force_limit_n: float | None = None
    wavelength_nm: float | None = None

    def describe(self) -> str:
        parts = [self.name]
        if self.profile:
            parts.append(f"profile {self.profile}")
        if self.band:
            parts.append(f"{self.band} band")
        if self.frame_rate_hz:
            parts.append(f"{self.frame_rate_hz:g} Hz")
        if self.seeing_arcsec:
            parts.append(f"seeing {self.seeing_arcsec:g}\"")
        if self.magnitude_r is not None:
            parts.append(f"R = {self.magnitude_r:g}")
        if self.frames:
            parts.append(f"frames {self.frames[0]}-{self.frames[1]}")
        return ", ".join(parts)


def _title(ax: plt.Axes, what: str, infos: Sequence[RunInfo | None]) -> None:
    runs = [i.describe() for i in infos if i is not None]
    ax.set_title(what + ("\n" + "\n".join(runs) if runs else ""), fontsize=9)


def _no_nyquist(f: np.ndarray, frame_rate_hz: float) -> slice:
    """Indices of ``f`` without the DC bin and without the Nyquist bin (if present)."""
    stop = f.size - 1 if f.size > 2 and abs(f[-1] - frame_rate_hz / 2) < 1e-9 * frame_rate_hz else f.size
    return slice(1, stop)


def plot_modal_rms(summaries: Mapping[str, BagSummary], path: str | os.PathLike[str], *,
                   infos: Mapping[str, RunInfo] | None = None) -> Path:
    """Modal turbulence (POL RMS, dashed) and residual RMS (solid) against mode number, log y, in nm
    (the left panels of the paper's Figs. 5 and 6)."""
    if not summaries:
        raise BagError("plot_modal_rms: no summary to plot")
    fig, ax = plt.subplots(figsize=(7.5, 5), dpi=100)
    for label, s in summaries.items():
        modes = np.arange(1, s.residual_rms_nm.size + 1)
        (line,) = ax.semilogy(modes, s.residual_rms_nm, label=f"{label}: residual")
        if s.pol_rms_nm is not None:
            ax.semilogy(modes, s.pol_rms_nm, "--", color=line.get_color(), label=f"{label}: turbulence (pseudo-open loop)")
    ax.set_xlabel("mode number")
    ax.set_ylabel("RMS per mode [nm of wavefront]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    _title(ax, "modal turbulence and residual", list((infos or {}).values()))
    return _save(fig, path)


def _force_limits(ax: plt.Axes, limit: float | None, forces: np.ndarray) -> None:
    """Mark the force limit: lines when they fall near the data, else a note (the forces keep the axis)."""
    if not limit:
        return
    span = float(np.max(np.abs(forces))) if forces.size else 0.0
    if span >= limit / 3:
        for x in (-limit, limit):
            ax.axvline(x, color="r", lw=0.8, ls=":")
        ax.plot([], [], color="r", lw=0.8, ls=":", label=f"force limit +-{limit:g} N")
    else:
        ax.plot([], [], " ", label=f"force limit +-{limit:g} N (off the axis: largest |force| {span:.3g} N)")


def plot_force_histogram(
    a: BagSummary, b: BagSummary, path: str | os.PathLike[str], *, label_a: str = "A", label_b: str = "B",
    bins: int = 100, log_counts: bool = False, force_limit_n: float | None = None,
    infos: Sequence[RunInfo | None] = (),
) -> Path:
    """Density histograms of the ASM forces of runs A and B (the paper's Fig. 7), the power difference
    (B vs A) in percent in the legend; densities, so runs of different lengths compare."""
    if a.forces is None or b.forces is None or a.force_power is None or b.force_power is None:
        raise BagError("plot_force_histogram: both summaries need actuator forces")
    edges, density_a, density_b = force_densities(a.forces, b.forces, bins)
    diff = percent_diff(a.force_power, b.force_power)
    fig, ax = plt.subplots(figsize=(7.5, 5), dpi=100)
    ax.stairs(density_a, edges, label=f"{label_a}: power {a.force_power:.4g} N$^2$")
    ax.stairs(density_b, edges, label=f"{label_b}: power {b.force_power:.4g} N$^2$ ({diff:+.1f} % vs {label_a})")
    _force_limits(ax, force_limit_n, np.concatenate([a.forces.ravel(), b.forces.ravel()]))
    ax.plot([], [], " ", label=POWER_WORDS)
    ax.set_xlabel("actuator force [N]")
    ax.set_ylabel("probability density [1/N]")
    if log_counts:
        ax.set_yscale("log")
    ax.legend(fontsize=8)
    _title(ax, "ASM force histogram", list(infos))
    return _save(fig, path)


def _save(fig: plt.Figure, path: str | os.PathLike[str]) -> Path:
    out = Path(path)
    try:
        fig.tight_layout()
        fig.savefig(out, format="png")
    except OSError as err:
        raise BagError(f"cannot write plot {out}: {err.strerror or err}") from err
    finally:
        plt.close(fig)
    return out


def plot_psd(s: BagSummary, path: str | os.PathLike[str], *, info: RunInfo | None = None) -> Path:
    """Residual temporal PSD summed over each mode group (nm^2/Hz, log-log), Nyquist bin left out."""
    if s.psd_f_hz is None or s.residual_psd is None:
        raise BagError("plot_psd: the summary has no PSD")
    fig, ax = plt.subplots(figsize=(7.5, 5), dpi=100)
    keep = _no_nyquist(s.psd_f_hz, s.frame_rate_hz)
    f = s.psd_f_hz[keep]
    for g in s.groups or [slice(0, s.residual_psd.shape[1])]:
        ax.loglog(f, s.residual_psd[keep, g].sum(axis=1), label=f"modes {g.start + 1}-{g.stop}")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("residual PSD, sum over the group's modes [nm$^2$/Hz]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    _title(ax, "residual temporal PSD", [info])
    return _save(fig, path)


def plot_rtf(s: BagSummary, theory: np.ndarray | None, path: str | os.PathLike[str], *,
             info: RunInfo | None = None) -> Path:
    """Measured |RTF|^2 per mode group (solid) and the theory for the (g, f) in use (dashed), in dB."""
    if s.rtf2 is None or s.psd_f_hz is None:
        raise BagError("plot_rtf: the summary has no measured RTF (modal commands missing?)")
    fig, ax = plt.subplots(figsize=(7.5, 5), dpi=100)
    keep = _no_nyquist(s.psd_f_hz, s.frame_rate_hz)
    f = s.psd_f_hz[keep]
    handles = []
    for i, g in enumerate(s.groups):
        (line,) = ax.semilogx(f, 10 * np.log10(s.rtf2[keep, i]), label=f"modes {g.start + 1}-{g.stop}")
        handles.append(line)
        if theory is not None:
            ax.semilogx(f, 10 * np.log10(theory[keep, i]), "--", color=line.get_color())
    ax.axhline(0.0, color="k", lw=0.5)
    handles.append(Line2D([], [], color="gray", label="solid: measured, PSD(residual) / PSD(pseudo-open loop)"))
    if theory is not None:
        handles.append(Line2D([], [], color="gray", ls="--", label="dashed: theory for the g, f in use"))
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("rejection |RTF|$^2$ [dB]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(handles=handles, fontsize=8)
    _title(ax, "rejection transfer function", [info])
    return _save(fig, path)


def plot_strehl(s: BagSummary, path: str | os.PathLike[str], *, info: RunInfo | None = None,
                band: str | None = None, wavelength_nm: float | None = None) -> Path:
    """SR against frame, with the long-exposure value; the first ``delay`` frames (flat mirror,
    before the first correction) are not drawn."""
    if s.strehl is None:
        raise BagError("plot_strehl: the summary has no SR")
    fig, ax = plt.subplots(figsize=(7.5, 5), dpi=100)
    skip = max(int(s.delay_frames) - int(s.frames[0]), 0)
    ax.plot(s.frames[skip:], s.strehl[skip:], lw=0.7, label=f"SR per frame ({s.strehl_source})")
    ax.axhline(float(s.long_exposure_strehl or 0.0), color="k", ls="--", label=f"mean per-frame SR {s.long_exposure_strehl:.3f}")
    note = f"frames < {s.delay_frames} (flat mirror, before the first correction) not drawn" if skip else ""
    settle = skip + 20 * max(int(s.delay_frames), 1)                  # the loop closing: a transient
    if s.strehl.size > 2 * settle:
        lo, hi = float(np.min(s.strehl[settle:])), float(np.max(s.strehl[settle:]))
        if float(np.min(s.strehl[skip:])) < lo - 0.5 * (hi - lo):
            ax.set_ylim(max(lo - 0.5 * (hi - lo), 0.0), min(hi + 0.3 * (hi - lo), 1.0))
            note += ("\n" if note else "") + "the loop's closing transient runs below the axis"
    ax.set_xlabel("frame" + (f"\n{note}" if note else ""), fontsize=9)
    where = band or (info.band if info else None)
    wl = wavelength_nm or (info.wavelength_nm if info else None)
    ax.set_ylabel("Strehl ratio" + (f" in {where}" if where else "") + (f" ({wl:g} nm)" if wl else ""))
    ax.legend(fontsize=8)
    _title(ax, "Strehl ratio", [info])
    return _save(fig, path)


def plot_forces(s: BagSummary, path: str | os.PathLike[str], bins: int = 100, *, log_counts: bool = False,
                force_limit_n: float | None = None, info: RunInfo | None = None) -> Path:
    """Histogram of the ASM forces of one run (counts of actuator-frames), its power and the force limit."""
    if s.forces is None:
        raise BagError("plot_forces: the summary has no actuator forces")
    fig, ax = plt.subplots(figsize=(7.5, 5), dpi=100)
    ax.hist(s.forces.ravel(), bins=bins, histtype="step", label=f"{s.forces.shape[1]} actuators x {s.forces.shape[0]} frames")
    _force_limits(ax, force_limit_n, s.forces.ravel())
    ax.plot([], [], " ", label=f"{POWER_WORDS}: {s.force_power:.4g} N$^2$")
    ax.set_xlabel("actuator force [N]")
    ax.set_ylabel("count (actuator-frames)")
    if log_counts:
        ax.set_yscale("log")
    ax.legend(fontsize=8)
    _title(ax, "ASM force histogram", [info])
    return _save(fig, path)


def plot_psfs(psfs: Mapping[str, LongExposurePSF], path: str | os.PathLike[str], *,
              infos: Sequence[RunInfo | None] = ()) -> Path:
    """Long-exposure PSFs side by side, log scale, normalised to the diffraction-limited peak (the right
    panels of the paper's Figs. 5 and 6)."""
    if not psfs:
        raise BagError("plot_psfs: no PSF to plot")
    fig, axes = plt.subplots(1, len(psfs), figsize=(4.2 * len(psfs) + 0.8, 4.8), dpi=100, squeeze=False)
    image = None
    for ax, (label, p) in zip(axes[0], psfs.items()):
        half = (p.image.shape[0] // 2) * p.pixel_lambda_over_d
        image = ax.imshow(np.log10(np.maximum(p.image, 1e-6)), origin="lower", cmap="inferno", vmin=-5, vmax=0,
                          extent=(-half, half, -half, half))
        ax.set_title(f"{label}: SR {p.strehl:.3f} at {p.wavelength_nm:g} nm\n({p.n_frames} frames averaged)", fontsize=9)
        ax.set_xlabel("x [lambda/D]")
        if ax is axes[0][0]:
            ax.set_ylabel("y [lambda/D]")
    fig.colorbar(image, ax=axes[0].tolist(), label="log10 PSF / diffraction-limited peak", shrink=0.85)
    runs = [i.describe() for i in infos if i is not None]
    fig.suptitle("long-exposure PSFs" + ("\n" + "\n".join(runs) if runs else ""), fontsize=9)
    out = Path(path)
    try:
        fig.savefig(out, format="png", bbox_inches="tight")
    except OSError as err:
        raise BagError(f"cannot write plot {out}: {err.strerror or err}") from err
    finally:
        plt.close(fig)
    return out
