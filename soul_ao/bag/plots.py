"""PNG plots of run summaries like the paper's Figs. 5 to 7 (matplotlib, Agg backend, no display)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from soul_ao.bag.analysis import BagSummary, percent_diff  # noqa: E402
from soul_ao.errors import BagError  # noqa: E402


def plot_modal_rms(summaries: Mapping[str, BagSummary], path: str | os.PathLike[str]) -> Path:
    """Modal turbulence (POL RMS, dashed) and residual RMS (solid) against mode number, log y, in nm."""
    if not summaries:
        raise BagError("plot_modal_rms: no summary to plot")
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    for label, s in summaries.items():
        modes = np.arange(1, s.residual_rms_nm.size + 1)
        (line,) = ax.semilogy(modes, s.residual_rms_nm, label=f"{label} residual")
        if s.pol_rms_nm is not None:
            ax.semilogy(modes, s.pol_rms_nm, "--", color=line.get_color(), label=f"{label} turbulence (POL)")
    ax.set_xlabel("mode number")
    ax.set_ylabel("RMS [nm]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return _save(fig, path)


def plot_force_histogram(
    a: BagSummary, b: BagSummary, path: str | os.PathLike[str], *, label_a: str = "A", label_b: str = "B", bins: int = 100
) -> Path:
    """Histogram of ASM forces of runs A and B, the power difference (B vs A) in percent in the legend."""
    if a.forces is None or b.forces is None or a.force_power is None or b.force_power is None:
        raise BagError("plot_force_histogram: both summaries need actuator forces")
    edges = np.histogram_bin_edges(np.concatenate([a.forces.ravel(), b.forces.ravel()]), bins=bins)
    diff = percent_diff(a.force_power, b.force_power)
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    ax.hist(a.forces.ravel(), bins=edges, histtype="step", label=label_a)
    ax.hist(b.forces.ravel(), bins=edges, histtype="step", label=f"{label_b} (power {diff:+.1f} %)")
    ax.set_xlabel("actuator force [N]")
    ax.set_ylabel("count")
    ax.legend()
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


def plot_psd(s: BagSummary, path: str | os.PathLike[str]) -> Path:
    """Residual temporal PSD summed over each mode group (nm^2/Hz, log-log)."""
    if s.psd_f_hz is None or s.residual_psd is None:
        raise BagError("plot_psd: the summary has no PSD")
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    f = s.psd_f_hz[1:]
    for g in s.groups or [slice(0, s.residual_psd.shape[1])]:
        ax.loglog(f, s.residual_psd[1:, g].sum(axis=1), label=f"modes {g.start + 1}-{g.stop}")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("residual PSD [nm$^2$/Hz]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return _save(fig, path)


def plot_rtf(s: BagSummary, theory: np.ndarray | None, path: str | os.PathLike[str]) -> Path:
    """Measured |RTF|^2 per mode group (solid) and the theory for the (g, f) in use (dashed), in dB."""
    if s.rtf2 is None or s.psd_f_hz is None:
        raise BagError("plot_rtf: the summary has no measured RTF (modal commands missing?)")
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    f = s.psd_f_hz[1:]
    for i, g in enumerate(s.groups):
        (line,) = ax.semilogx(f, 10 * np.log10(s.rtf2[1:, i]), label=f"modes {g.start + 1}-{g.stop}")
        if theory is not None:
            ax.semilogx(f, 10 * np.log10(theory[1:, i]), "--", color=line.get_color())
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("|RTF|$^2$ [dB] (dashed: theory)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return _save(fig, path)


def plot_strehl(s: BagSummary, path: str | os.PathLike[str]) -> Path:
    """SR against frame, with the long-exposure value."""
    if s.strehl is None:
        raise BagError("plot_strehl: the summary has no SR")
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    ax.plot(s.frames, s.strehl, lw=0.7, label=f"SR ({s.strehl_source})")
    ax.axhline(float(s.long_exposure_strehl or 0.0), color="k", ls="--", label=f"long exposure {s.long_exposure_strehl:.3f}")
    ax.set_xlabel("frame")
    ax.set_ylabel("Strehl ratio")
    ax.legend()
    return _save(fig, path)


def plot_forces(s: BagSummary, path: str | os.PathLike[str], bins: int = 100) -> Path:
    """Histogram of the ASM forces of one run, its power in the legend."""
    if s.forces is None:
        raise BagError("plot_forces: the summary has no actuator forces")
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    ax.hist(s.forces.ravel(), bins=bins, histtype="step", label=f"power {s.force_power:.4g} N$^2$")
    ax.set_xlabel("actuator force [N]")
    ax.set_ylabel("count")
    ax.legend()
    return _save(fig, path)
