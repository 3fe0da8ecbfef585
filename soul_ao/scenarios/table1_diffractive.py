"""``table1_diffractive``: Table 1's faint-star bootstrap on the diffractive pyramid, beside the fast model.

SOUL's pure integrator (P.I.) could not finish the bootstrap at R = 14.3 in the daytime test ("it
asked for too large ASM actuator strokes", paper Sec. 4) where the leaky integrator (L.I.) closed.
The fast WFS model is linear in the residual but for a per-group optical gain; the diffractive
pyramid (``wfs.model: pyramid``) is not linear at a bootstrap's large residuals and its faint-star
slopes are noisiest where its gain is lowest. This runner asks whether that difference makes the
P.I. fail: each column of Table 1 (and a bright control) runs from open loop (flat mirror,
controller state 0), the same seed for P.I. and L.I., once per WFS model in ``models``.

Reported per run: closed or not and the frame the bootstrap ended at (the first frame at which the
residual's 10-frame running mean is within ``closed_factor`` of the median residual of the run's
second half, in a run the ASM's limits and the RTC's safety never opened; a run whose late residual
is not below half its first frame's is not closed), peak stroke and peak force during the bootstrap
(frames < ``discard``) and after it, the peak of the RTC's own command ``c(k)`` (in the daytime test
the shell holds ``c(k)`` plus the disturbance: ``c`` is what the controller asks for), SR(H) after it, and per mode the rms of the modal command
``m(k)`` after the bootstrap; per P.I./L.I. pair, the modes where the two differ most. Figures:
``pair_<columns>.png`` (residual against frame, command rms per mode, both models).

Keys besides ``description``/``config``/``short``: ``models`` (name -> configuration merged over
``config``, e.g. ``{pyramid: {wfs: {model: pyramid}}}``), ``frames``, ``discard``, ``closed_factor``,
``columns`` (Table 1's column keys, see :mod:`.table1`, plus ``paper_column``: the column's number
in Table 1, null for a case the paper does not have), ``only`` (1-based positions in ``columns`` to
run, in that order; all if absent).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
import numpy as np

from soul_ao.errors import ConfigError
from soul_ao.loop import LockstepLoop, RunSummary
from soul_ao.scenarios.runs import fmt, markdown_table
from soul_ao.scenarios.spec import merged, require
from soul_ao.scenarios.table1 import check_columns, column_config
from soul_ao.system import SoulSystem

NAME = "table1_diffractive"
RUNNING_MEAN_FRAMES = 10
TOP_MODES = 5


@dataclass
class BootstrapRun:
    """One column on one WFS model, from open loop."""

    model: str
    column: dict
    summary: RunSummary
    residual_nm: np.ndarray              # per frame: true residual rms (modal + fitting), nm
    peak_stroke_nm: tuple[float, float]  # max |surface position| held, during / after the bootstrap
    peak_force_n: tuple[float, float]    # max |force|, during / after the bootstrap
    peak_command_nm: tuple[float, float] # max |c(k)|, the RTC's own command (surface nm), during / after
    command_rms_nm: np.ndarray           # per mode, rms of the modal command m(k) after the bootstrap
    closed_at_frame: int | None          # the bootstrap's end (None: not closed)

    @property
    def opened(self) -> str | None:
        """What opened the loop, in words (None: nothing did)."""
        s = self.summary
        if s.loop_opened_at_frame is not None:
            return f"ASM limits exceeded at frame {s.loop_opened_at_frame}: mirror flattened, loop opened"
        if s.safety_trip is not None:
            return f"RTC safety at frame {s.safety_trip[0]}: {s.safety_trip[1]}"
        return None

    @property
    def state(self) -> str:
        if self.opened:
            return self.opened
        return "not closed" if self.closed_at_frame is None else f"closed at frame {self.closed_at_frame}"


def bootstrap_end_frame(residual_nm: np.ndarray, closed_factor: float) -> int | None:
    """The first frame whose trailing running mean of the residual is within ``closed_factor`` of the
    median of the second half (None: the late residual is not below half the first frame's)."""
    late = float(np.median(residual_nm[residual_nm.size // 2:]))
    if not late < 0.5 * float(residual_nm[0]):
        return None
    n = min(RUNNING_MEAN_FRAMES, residual_nm.size)
    running = np.convolve(residual_nm, np.ones(n) / n, mode="valid")     # running[i]: frames i .. i + n - 1
    return int(np.flatnonzero(running <= closed_factor * late)[0]) + n - 1


def run_one(model: str, spec: dict, column: dict, frames: int, discard: int, closed_factor: float) -> BootstrapRun:
    """Bootstrap ``column`` on ``model`` from open loop for ``frames`` frames."""
    config = column_config(merged(spec, {"config": spec["models"][model]}), column)
    loop = LockstepLoop(SoulSystem.build(config), discard_frames=discard)
    residual = np.zeros(frames)
    stroke, force, asked = [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
    command_sq: np.ndarray | None = None

    def watch(result) -> None:
        nonlocal command_sq
        k, after = result.frame, int(result.frame >= discard)
        residual[k] = result.wfs.residual_rms_nm
        stroke[after] = max(stroke[after], float(np.abs(result.mirror.positions_nm).max()))
        force[after] = max(force[after], float(np.abs(result.mirror.forces_n).max()))
        asked[after] = max(asked[after], float(np.abs(result.controller.commands_nm).max()))
        if after:
            m = result.controller.modal_command_nm.astype(np.float64)
            command_sq = m * m if command_sq is None else command_sq + m * m

    summary = loop.run(frames, on_frame=watch)
    command_rms = np.sqrt(command_sq / (frames - discard))
    run = BootstrapRun(model, column, summary, residual, (stroke[0], stroke[1]), (force[0], force[1]),
                       (asked[0], asked[1]), command_rms, None)
    if run.opened is None:
        run.closed_at_frame = bootstrap_end_frame(residual, closed_factor)
    return run


def _check(spec: dict) -> tuple[int, int, float, list, list[int]]:
    frames, discard = require(spec, "frames", int, NAME), require(spec, "discard", int, NAME)
    if not 0 < discard < frames:
        raise ConfigError(f"scenario {NAME}: discard must be in (0, frames), got {discard} of {frames}")
    closed_factor = float(require(spec, "closed_factor", (int, float), NAME))
    if not closed_factor > 1:
        raise ConfigError(f"scenario {NAME}: closed_factor must be > 1, got {closed_factor}")
    models = require(spec, "models", dict, NAME)
    if not models or not all(isinstance(v, dict) for v in models.values()):
        raise ConfigError(f"scenario {NAME}: models must map each model's name to a configuration mapping")
    columns = require(spec, "columns", list, NAME)
    if not all(isinstance(c, dict) and "paper_column" in c for c in columns):
        raise ConfigError(f"scenario {NAME}: every column needs paper_column (Table 1's number, or null)")
    check_columns([{k: v for k, v in c.items() if k != "paper_column"} for c in columns])
    only = spec.get("only") or list(range(1, len(columns) + 1))
    if not all(isinstance(n, int) and 1 <= n <= len(columns) for n in only):
        raise ConfigError(f"scenario {NAME}: only must list positions 1..{len(columns)}, got {only}")
    return frames, discard, closed_factor, columns, only


def _name(column: dict) -> str:
    number = column["paper_column"]
    return f"{column['label']} col {number}" if number is not None else f"{column['label']} control"


def run(spec: dict, output_dir: Path) -> str:
    frames, discard, closed_factor, columns, only = _check(spec)
    results: dict[tuple[str, int], BootstrapRun] = {}
    for n in only:
        for model in spec["models"]:
            r = results[model, n] = run_one(model, spec, columns[n - 1], frames, discard, closed_factor)
            print(f"{NAME}: {_name(r.column)} on {model}: {r.state}, peak force {1e3 * r.peak_force_n[0]:.0f} / "
                  f"{1e3 * r.peak_force_n[1]:.0f} mN, SR(H) {100 * r.summary.long_exposure_strehl:.1f} %, "
                  f"{r.summary.frames_per_s:.0f} frames/s", file=sys.stderr, flush=True)

    lines = [f"# Scenario {NAME}: {spec.get('description', '')}", "",
             f"Bootstrap from open loop, {frames} frames per run; 'during' = frames 0-{discard - 1}, SR and "
             f"'after' from frame {discard}; closed = 10-frame running mean of the residual within "
             f"{closed_factor:g}x the second half's median. Stroke: surface nm held by the shell; force: N.", ""]
    rows = []
    for (model, n), r in results.items():
        c, s = r.column, r.summary
        rows.append([n, _name(c), model, f"{c['magnitude_r']:g}", f"{c['seeing_arcsec']:g}", c["n_controlled"],
                     f"{c['frame_rate_hz']:g}", r.state,
                     f"{r.peak_stroke_nm[0]:.0f} / {r.peak_stroke_nm[1]:.0f}",
                     f"{1e3 * r.peak_force_n[0]:.0f} / {1e3 * r.peak_force_n[1]:.0f}",
                     f"{r.peak_command_nm[0]:.0f} / {r.peak_command_nm[1]:.0f}",
                     "-" if r.opened else fmt(100 * s.long_exposure_strehl, ".1f"), f"{s.residual_rms_nm:.0f}",
                     "-" if c.get("paper_sr") is None else f"{100 * c['paper_sr']:.1f}"])
    lines.append(markdown_table(["#", "case", "WFS", "R", "seeing", "modes", "Hz", "loop",
                                 "peak stroke during / after nm", "peak force during / after mN",
                                 "RTC command peak during / after nm", "SR(H) %",
                                 "residual nm", "paper SR %"], rows))
    lines += ["", "## P.I. against L.I., per pair and model", ""]
    for a, b in zip(only[::2], only[1::2]):
        if columns[a - 1]["label"] != "P.I." or columns[b - 1]["label"] != "L.I.":
            continue
        for model in spec["models"]:
            pi, li = results[model, a], results[model, b]
            n = min(pi.command_rms_nm.size, li.command_rms_nm.size)
            ratio = pi.command_rms_nm[:n] / np.maximum(li.command_rms_nm[:n], 1e-12)
            top = np.argsort(ratio)[::-1][:TOP_MODES]
            lines.append(
                f"- {_name(pi.column)} / {_name(li.column)}, {model}: peak force during the bootstrap P.I. / L.I. "
                f"{pi.peak_force_n[0] / li.peak_force_n[0]:.3f}, after {pi.peak_force_n[1] / li.peak_force_n[1]:.3f}; "
                f"peak stroke during {pi.peak_stroke_nm[0] / li.peak_stroke_nm[0]:.3f}; RTC command peak during "
                f"{pi.peak_command_nm[0] / li.peak_command_nm[0]:.3f}, after {pi.peak_command_nm[1] / li.peak_command_nm[1]:.3f}; "
                f"command rms P.I. / L.I. largest at modes "
                + ", ".join(f"{i + 1} ({ratio[i]:.2f}: {pi.command_rms_nm[i]:.1f} / {li.command_rms_nm[i]:.1f} nm)"
                            for i in top))
        _plot_pair(results, a, b, list(spec["models"]), output_dir / f"pair_{a:02d}_{b:02d}.png")
    return "\n".join(lines) + "\n"


def _plot_pair(results: dict, a: int, b: int, models: list[str], path: Path) -> None:
    """Residual against frame and command rms per mode, P.I. and L.I., one column of panels per model."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(models), figsize=(5 * len(models), 7), squeeze=False)
    for j, model in enumerate(models):
        for n, colour in ((a, "C0"), (b, "C1")):
            r: BootstrapRun = results[model, n]
            axes[0, j].semilogy(r.residual_nm, colour, lw=0.8, label=f"{_name(r.column)}: {r.state}")
            axes[1, j].semilogy(np.arange(1, r.command_rms_nm.size + 1), r.command_rms_nm, colour, lw=0.8,
                                label=_name(r.column))
        axes[0, j].set(title=f"{model}: residual rms", xlabel="frame", ylabel="nm")
        axes[1, j].set(title=f"{model}: modal command rms after the bootstrap", xlabel="mode", ylabel="nm")
        axes[0, j].legend(fontsize=7)
        axes[1, j].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)

