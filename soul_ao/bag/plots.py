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
