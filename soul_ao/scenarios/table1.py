"""``table1``: the paper's Table 1, SOUL's daytime commissioning test, pure against leaky integrator.

Twelve columns (R 13-14.3, seeing 0.6/1.0", 300/500 controlled modes, 250/500 Hz, P.I. or L.I.),
each a run of the in-process loop from open loop (flat mirror, controller state 0: the bootstrap)
with the scenario's ``config`` (the daytime injection and the other disturbances) and the column's
own settings, the same seed for all. The report gives, per column, the paper's SR in H beside the
emulator's (long exposure, after ``discard`` frames), the residual, the mirror's force rms and peak,
and whether the loop closed: if the ASM's limits or the RTC's safety opened it, at which frame and
why (which limit, how many actuators); then, per pair of columns, whether the L.I. is at least the
P.I.'s SR, and the SR differences to the paper's.

Keys besides ``description``/``config``/``short``: ``frames``, ``discard``, ``columns`` (a list of
``{label, profile, magnitude_r, seeing_arcsec, n_controlled, frame_rate_hz, paper_sr}``, P.I. then
L.I. for each pair; ``paper_sr`` null where the paper's P.I. did not close), ``only`` (column
numbers, 1-based, to run; all if absent), ``goal_sr_points`` (the tolerance, default 10), ``record``
(true: each column recorded into ``bags/<number>_<label>``) and ``exclude`` (topics not recorded,
regular expression).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from soul_ao.config import load_config
from soul_ao.errors import ConfigError
from soul_ao.loop import LockstepLoop, RunSummary
from soul_ao.system import SoulSystem

NAME = "table1"
COLUMN_KEYS = {"label": str, "profile": str, "magnitude_r": (int, float), "seeing_arcsec": (int, float),
               "n_controlled": int, "frame_rate_hz": (int, float)}


@dataclass
class ColumnResult:
    """One column's run."""

    number: int
    column: dict
    summary: RunSummary
    peak_force_n: float                               # after the bootstrap (frames >= discard)
    bootstrap_peak_force_n: float                     # during the bootstrap (frames < discard)
    first_violation: tuple[int, int, int] | None     # (frame, stroke-clipped, force-clipped) actuators

    @property
    def opened(self) -> str | None:
        """Why the loop did not stay closed, in words (None: it closed and stayed closed)."""
        s = self.summary
        if s.loop_opened_at_frame is not None:
            frame, stroke, force = self.first_violation or (s.loop_opened_at_frame, 0, 0)
            limits = " and ".join(w for w, n in ((f"stroke limit ({stroke} actuators)", stroke),
                                                  (f"force limit ({force} actuators)", force)) if n)
            return f"ASM {limits} exceeded at frame {frame}: mirror flattened, loop opened"
        if s.safety_trip is not None:
            return f"RTC safety at frame {s.safety_trip[0]}: {s.safety_trip[1]}"
        return None


def _require(spec: dict, key: str, kind: Any) -> Any:
    if key not in spec:
        raise ConfigError(f"scenario {NAME}: missing key {key!r}")
    value = spec[key]
    if isinstance(value, bool) or not isinstance(value, kind):
        raise ConfigError(f"scenario {NAME}: {key} has the wrong type ({type(value).__name__})")
    return value


def check_columns(columns: list) -> None:
    """Each column names its settings with the right types; P.I./L.I. pairs need an even count."""
    for i, column in enumerate(columns, 1):
        if not isinstance(column, dict):
            raise ConfigError(f"scenario {NAME}: columns[{i}] must be a mapping")
        for key, kind in COLUMN_KEYS.items():
            if key not in column:
                raise ConfigError(f"scenario {NAME}: columns[{i}] lacks {key!r}")
            if isinstance(column[key], bool) or not isinstance(column[key], kind):
                raise ConfigError(f"scenario {NAME}: columns[{i}].{key} has the wrong type")
        extra = set(column) - set(COLUMN_KEYS) - {"paper_sr"}
        if extra:
            raise ConfigError(f"scenario {NAME}: columns[{i}]: unknown keys {sorted(extra)}")


def column_config(spec: dict, column: dict):
    """The configuration of one column: the scenario's ``config``, then the column's settings."""
    own = {"guide_star": {"magnitude_r": float(column["magnitude_r"])},
           "atmosphere": {"seeing_arcsec": float(column["seeing_arcsec"])},
           "controller": {"n_controlled": column["n_controlled"], "profile": column["profile"]},
           "loop": {"frame_rate_hz": float(column["frame_rate_hz"])}}
    return load_config(None, [dict(spec.get("config") or {}), own])


def run_column(number: int, spec: dict, column: dict, frames: int, discard: int,
               bags: Path | None = None) -> ColumnResult:
    """Bootstrap from open loop and run ``frames`` frames; note the first frame beyond the ASM's limits.

    ``bags``: a directory to record the run into (``<number>_<label>``, as ``soul-ao sim --record``
    records one; topics matching the spec's ``exclude`` left out), or None.
    """
    system = SoulSystem.build(column_config(spec, column))
    loop = LockstepLoop(system, discard_frames=discard)
    first_violation, peaks = None, [0.0, 0.0]
    recording = None
    if bags is not None:
        from soul_ao.loop_recording import LoopRecording       # the bag writer only when recording
        bags.mkdir(parents=True, exist_ok=True)
        name = f"{number:02d}_{column['label'].replace('.', '')}"
        recording = LoopRecording(loop, bags / name, max_frames=frames, exclude=str(spec.get("exclude", "")))

    def watch(result) -> None:
        nonlocal first_violation
        report = result.applied.report
        if first_violation is None and report is not None and report.violated:
            first_violation = (result.frame, report.n_stroke_clipped, report.n_force_clipped)
        after = int(result.frame >= discard)
        peaks[after] = max(peaks[after], float(np.abs(result.mirror.forces_n).max()))
        if recording is not None:
            recording.add(result)

    try:
        summary = loop.run(frames, on_frame=watch)
    finally:
        if recording is not None:
            recording.close()
    return ColumnResult(number, column, summary, peaks[1], peaks[0], first_violation)


def marechal_error_nm(strehl: float, wavelength_nm: float) -> float:
    """The rms wavefront error (nm) that gives ``strehl`` by Marechal's ``SR = exp(-(2 pi sigma / lambda)^2)``."""
    return wavelength_nm / (2 * np.pi) * np.sqrt(-np.log(strehl))


def _sr(value: float | None) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{100 * value:.1f}"


def run(spec: dict, output_dir: Path) -> str:
    frames, discard = _require(spec, "frames", int), _require(spec, "discard", int)
    if not 0 <= discard < frames:
        raise ConfigError(f"scenario {NAME}: discard must be in [0, frames), got {discard} of {frames}")
    columns = _require(spec, "columns", list)
    check_columns(columns)
    only = spec.get("only") or list(range(1, len(columns) + 1))
    if not all(isinstance(n, int) and 1 <= n <= len(columns) for n in only):
        raise ConfigError(f"scenario {NAME}: only must list column numbers 1..{len(columns)}, got {only}")
    goal = float(spec.get("goal_sr_points", 10.0))
    bags = output_dir / "bags" if spec.get("record", False) else None
    results = {n: run_column(n, spec, columns[n - 1], frames, discard, bags) for n in only}

    first = next(iter(results.values())).summary
    c = column_config(spec, columns[only[0] - 1])
    d = c.disturbances
    lines = [f"# Scenario table1: {spec.get('description', '')}", "",
             f"Bootstrap from open loop, {frames} frames per column (the first {discard} left out of SR and "
             f"forces), seed {c.seed}, WFS model {c.wfs.model}, gain {c.controller.gain:g}, ASM limits "
             f"{c.asm.stroke_limit_nm:g} nm / {c.asm.force_limit_n:g} N ({c.asm.limit_action}), science band "
             f"{c.science.band} ({first.science_wavelength_nm:g} nm).",
             f"Disturbances: daytime {'on' if d.daytime.enabled else 'off'}, optical gain "
             f"{'on' if d.optical_gain.enabled else 'off'}, mis-registration {d.misregistration.shift_x_subap:g} / "
             f"{d.misregistration.shift_y_subap:g} sub-apertures, {d.misregistration.rotation_deg:g} deg, "
             f"{len(d.vibrations)} vibration line(s), NCPA {d.ncpa.rms_nm:g} nm rms.", "",
             "| # | control | R | seeing | modes | Hz | SR(H) paper % | SR(H) emulator % | residual nm | "
             "force rms / peak mN | bootstrap peak force mN | loop |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for n, r in results.items():
        col, s = r.column, r.summary
        state = r.opened or (f"closed ({s.clipped_frames} frames clipped)" if s.clipped_frames else "closed")
        lines.append(f"| {n} | {col['label']} | {col['magnitude_r']:g} | {col['seeing_arcsec']:g} | "
                     f"{col['n_controlled']} | {col['frame_rate_hz']:g} | {_sr(col.get('paper_sr'))} | "
                     f"{_sr(s.long_exposure_strehl if r.opened is None else None)} | {s.residual_rms_nm:.0f} | "
                     f"{s.force_rms_n * 1e3:.0f} / {r.peak_force_n * 1e3:.0f} | "
                     f"{r.bootstrap_peak_force_n * 1e3:.0f} | {state} |")
    lines += ["", "## Pairs and goals", ""]
    for pi in range(1, len(columns), 2):
        if pi not in results or pi + 1 not in results:
            continue
        a, b = results[pi], results[pi + 1]
        sr_a = None if a.opened else a.summary.long_exposure_strehl
        sr_b = None if b.opened else b.summary.long_exposure_strehl
        verdict = "L.I. >= P.I." if sr_b is not None and (sr_a is None or sr_b >= sr_a) else "L.I. < P.I."
        lines.append(f"- columns {pi}-{pi + 1}: P.I. {_sr(sr_a)} %, L.I. {_sr(sr_b)} %: {verdict}"
                     + (f"; P.I. did not close: {a.opened}" if a.opened else ""))
    within = []
    for n, r in results.items():
        paper = r.column.get("paper_sr")
        ours = None if r.opened else r.summary.long_exposure_strehl
        if paper is None:
            within.append(f"{n}: the paper's P.I. failed to bootstrap (too large ASM strokes), the emulator's "
                          + (f"failed too: {r.opened}" if r.opened else "closed (not reproduced)"))
        elif ours is not None:
            within.append(f"{n}: {100 * (ours - paper):+.1f} points"
                          + (" (within goal)" if abs(ours - paper) * 100 <= goal else ""))
        else:
            within.append(f"{n}: the emulator's loop did not close ({r.opened})")
    lines += ["", f"SR against the paper's (goal: within {goal:g} points): " + "; ".join(within) + "."]
    missing = []
    for n, r in results.items():
        paper, s = r.column.get("paper_sr"), r.summary
        if paper is not None and r.opened is None and s.long_exposure_strehl > paper:
            extra = np.sqrt(marechal_error_nm(paper, s.science_wavelength_nm) ** 2
                            - marechal_error_nm(s.long_exposure_strehl, s.science_wavelength_nm) ** 2)
            missing.append(f"{n}: {extra:.0f} nm")
    if missing:
        lines += ["", "Error the paper's SR implies beyond the emulator's (Marechal, added in quadrature): "
                  + "; ".join(missing) + "."]
    _plot(results, output_dir / "table1_sr.png")
    return "\n".join(lines) + "\n"


def _plot(results: dict[int, ColumnResult], path: Path) -> None:
    """Bar chart of the paper's SR beside the emulator's, per column (no file if matplotlib is missing)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:            # pragma: no cover - matplotlib is a dependency of the plots
        return
    numbers = list(results)
    paper = [100 * (results[n].column.get("paper_sr") or 0.0) for n in numbers]
    ours = [0.0 if results[n].opened else 100 * results[n].summary.long_exposure_strehl for n in numbers]
    x = np.arange(len(numbers))
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.bar(x - 0.2, paper, 0.4, label="paper (SOUL, daytime)")
    ax.bar(x + 0.2, ours, 0.4, label="emulator")
    ax.set_xticks(x, [f"{n}\n{results[n].column['label']}" for n in numbers])
    ax.set_ylabel("SR(H) %  (0 = loop did not close)")
    ax.set_title("Table 1: SOUL daytime test, P.I. vs L.I.")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
