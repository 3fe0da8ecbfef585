"""Offline analysis of recorded AO telemetry: pure numpy/scipy on arrays, a bag only as input.

Conventions: modal coefficients are in nm RMS of OPD (orthonormal modes, so the wavefront RMS is the
root sum of squares over modes); time series are (n_frames, n_modes) with one row per loop frame;
frequencies in Hz from the loop frame rate; forces in N (only relative figures are derived).
Pseudo-open-loop (POL) turbulence as SOUL estimates it: pol(k) = residual(k) + command(k - delay), the
modal command that was applied on the mirror when residual(k) was measured.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy import signal

from soul_ao.errors import BagError, NonFiniteError, ParameterError, ShapeError


@dataclass(frozen=True)
class TopicNames:
    """Topic names read by :func:`summarize_bag` (namespace ``/soul``)."""

    residual_modes: str = "/soul/modal_measurement"
    modal_commands: str = "/soul/modal_command"
    actuator_forces: str = "/soul/actuator_forces"
    actuator_positions: str = "/soul/actuator_positions"
    strehl: str = "/soul/strehl"


def _as_series(name: str, x: np.ndarray) -> np.ndarray:
    """Return ``x`` as a finite float64 (n_frames, n_channels) array, or raise naming ``name``."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise ShapeError(f"{name}: expected (n_frames, n_channels), got shape {a.shape}")
    if a.shape[0] < 2:
        raise ShapeError(f"{name}: need at least 2 frames, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        row, col = np.argwhere(~np.isfinite(a))[0]
        raise NonFiniteError(f"{name}: non-finite value at frame row {row}, channel {col}")
    return a


def modal_variance(residual_modes: np.ndarray, *, remove_mean: bool = True) -> np.ndarray:
    """Per-mode temporal variance (nm^2) of (n_frames, n_modes) residuals; mean kept if ``remove_mean`` False."""
    x = _as_series("residual_modes", residual_modes)
    return x.var(axis=0) if remove_mean else np.mean(x**2, axis=0)


def modal_psd(
    modes: np.ndarray, frame_rate_hz: float, *, nperseg: int = 256, window: str = "hann"
) -> tuple[np.ndarray, np.ndarray]:
    """One-sided Welch PSD per mode.

    Args:
        modes: (n_frames, n_modes) time series in nm.
        frame_rate_hz: loop frame rate in Hz.
        nperseg: Welch segment length in frames (clipped to n_frames).

    Returns:
        (f in Hz, PSD in nm^2/Hz of shape (n_f, n_modes)); the PSD integrates to the variance.
    """
    x = _as_series("modes", modes)
    if not frame_rate_hz > 0:
        raise ParameterError(f"frame_rate_hz must be > 0, got {frame_rate_hz}")
    f, p = signal.welch(x, fs=frame_rate_hz, window=window, nperseg=min(nperseg, x.shape[0]), axis=0, detrend="constant")
    return f, p


def pseudo_open_loop(residual_modes: np.ndarray, modal_commands: np.ndarray, delay_frames: int) -> np.ndarray:
    """Pseudo-open-loop modal turbulence pol(k) = residual(k) + command(k - delay).

    Both inputs are aligned by frame (row k is frame k). Returns (n_frames - delay, n_modes): row j
    is frame ``delay + j``.

    Raises:
        ParameterError: negative delay or delay >= n_frames.
        ShapeError: the inputs differ in shape.
    """
    r = _as_series("residual_modes", residual_modes)
    c = _as_series("modal_commands", modal_commands)
    if r.shape != c.shape:
        raise ShapeError(f"residual_modes {r.shape} and modal_commands {c.shape} differ in shape")
    if delay_frames < 0 or delay_frames >= r.shape[0]:
        raise ParameterError(f"delay_frames must be in [0, {r.shape[0]}), got {delay_frames}")
    return r[delay_frames:] + c[: r.shape[0] - delay_frames]


def mode_groups(n_modes: int, sizes: Sequence[int] = (30, 70, 100, 300)) -> list[slice]:
    """Slices of consecutive modes by group sizes (SOUL's 30/70/100/300), clipped to ``n_modes``."""
    groups, start = [], 0
    for size in sizes:
        if start >= n_modes:
            break
        groups.append(slice(start, min(start + size, n_modes)))
        start += size
    if start < n_modes:
        groups.append(slice(start, n_modes))
    return groups


def rejection_transfer(
    residual_modes: np.ndarray,
    pol_modes: np.ndarray,
    frame_rate_hz: float,
    groups: Sequence[slice] | None = None,
    *,
    nperseg: int = 256,
) -> tuple[np.ndarray, np.ndarray]:
    """Measured |RTF|^2(f) = PSD_residual / PSD_pol, summed over the modes of each group.

    ``residual_modes`` and ``pol_modes`` must cover the same frames (trim the residual by the delay).

    Returns:
        (f in Hz, |RTF|^2 of shape (n_f, n_groups)).
    """
    r = _as_series("residual_modes", residual_modes)
    p = _as_series("pol_modes", pol_modes)
    if r.shape != p.shape:
        raise ShapeError(f"residual_modes {r.shape} and pol_modes {p.shape} differ in shape")
    groups = list(groups) if groups is not None else [slice(0, r.shape[1])]
    f, pr = modal_psd(r, frame_rate_hz, nperseg=nperseg)
    _, pp = modal_psd(p, frame_rate_hz, nperseg=nperseg)
    out = np.empty((f.size, len(groups)))
    for i, g in enumerate(groups):
        den = pp[:, g].sum(axis=1)
        out[:, i] = pr[:, g].sum(axis=1) / np.where(den > 0, den, np.nan)
    return f, out


def force_power(forces: np.ndarray) -> float:
    """ASM power figure: mean over frames of the sum of squared actuator forces (N^2, relative)."""
    x = _as_series("forces", forces)
    return float(np.mean(np.sum(x**2, axis=1)))


def force_histogram(forces: np.ndarray, bins: int | np.ndarray = 100) -> tuple[np.ndarray, np.ndarray]:
    """Histogram of all actuator forces over all frames: (counts, bin edges in N)."""
    x = _as_series("forces", forces)
    return np.histogram(x.ravel(), bins=bins)


def marechal_strehl(residual_rms_nm: np.ndarray | float, wavelength_nm: float) -> np.ndarray:
    """Marechal SR estimate exp(-(2 pi sigma / lambda)^2) from a wavefront RMS in nm."""
    if not wavelength_nm > 0:
        raise ParameterError(f"wavelength_nm must be > 0, got {wavelength_nm}")
    sigma = np.asarray(residual_rms_nm, dtype=np.float64)
    return np.exp(-((2.0 * np.pi * sigma / wavelength_nm) ** 2))


def strehl_series(residual_modes: np.ndarray, wavelength_nm: float) -> np.ndarray:
    """Short-exposure SR per frame (Marechal) from the residual modes (nm RMS, orthonormal modes)."""
    x = _as_series("residual_modes", residual_modes)
    return marechal_strehl(np.sqrt(np.sum(x**2, axis=1)), wavelength_nm)


def long_exposure_strehl(residual_modes: np.ndarray, wavelength_nm: float) -> float:
    """Long-exposure SR (Marechal) from the total residual variance (mean included) over the run."""
    x = _as_series("residual_modes", residual_modes)
    return float(marechal_strehl(np.sqrt(np.mean(np.sum(x**2, axis=1))), wavelength_nm))


@dataclass
class BagSummary:
    """Figures of one run (one bag), aligned by frame index.

    Attributes:
        frames: frame indices used (intersection of the residual and command topics).
        residual_variance_nm2: per-mode residual variance (nm^2).
        residual_rms_nm: per-mode residual RMS (nm), mean removed.
        pol_rms_nm: per-mode POL turbulence RMS (nm), or None without commands.
        force_power: mean sum of squared forces (N^2), or None without forces.
        forces: (n_frames, n_actuators) forces for histograms, or None.
        strehl: SR per frame (from the SR topic if present, else Marechal), or None.
        strehl_source: 'topic' or 'marechal@<lambda> nm'.
        long_exposure_strehl: mean SR.
        gaps: per topic, missing frames found.
        uncontrolled_modes: modes of the residual topic beyond those the commands hold (the emulator's
            true ``residual_modes`` covers every mode, the controller commands ``n_controlled``): left
            out of the figures, their residual variance (nm^2, summed) in ``uncontrolled_variance_nm2``.
    """

    frame_rate_hz: float
    delay_frames: int
    frames: np.ndarray
    residual_variance_nm2: np.ndarray
    residual_rms_nm: np.ndarray
    pol_rms_nm: np.ndarray | None = None
    psd_f_hz: np.ndarray | None = None
    residual_psd: np.ndarray | None = None
    rtf2: np.ndarray | None = None
    pol_psd: np.ndarray | None = None
    groups: list[slice] = field(default_factory=list)
    force_power: float | None = None
    forces: np.ndarray | None = None
    strehl: np.ndarray | None = None
    strehl_source: str = ""
    long_exposure_strehl: float | None = None
    gaps: dict[str, np.ndarray] = field(default_factory=dict)
    uncontrolled_modes: int = 0
    uncontrolled_variance_nm2: float = 0.0


def summarize_arrays(
    *,
    residual_modes: np.ndarray,
    frame_rate_hz: float,
    delay_frames: int = 2,
    modal_commands: np.ndarray | None = None,
    forces: np.ndarray | None = None,
    strehl: np.ndarray | None = None,
    wavelength_nm: float = 1650.0,
    frames: np.ndarray | None = None,
    groups: Sequence[slice] | None = None,
    nperseg: int = 256,
) -> BagSummary:
    """Compute a :class:`BagSummary` from frame-aligned arrays (row k of each is the same frame)."""
    r = _as_series("residual_modes", residual_modes)
    n = r.shape[0]
    frames = np.arange(n, dtype=np.int64) if frames is None else np.asarray(frames, np.int64)
    f, psd = modal_psd(r, frame_rate_hz, nperseg=nperseg)
    out = BagSummary(
        groups=list(groups) if groups is not None else mode_groups(r.shape[1]),
        frame_rate_hz=frame_rate_hz,
        delay_frames=delay_frames,
        frames=frames,
        residual_variance_nm2=modal_variance(r),
        residual_rms_nm=np.sqrt(modal_variance(r)),
        psd_f_hz=f,
        residual_psd=psd,
    )
    if modal_commands is not None:
        pol = pseudo_open_loop(r, modal_commands, delay_frames)
        out.pol_rms_nm = np.sqrt(modal_variance(pol))
        grp = list(groups) if groups is not None else mode_groups(r.shape[1])
        out.groups = grp
        _, out.rtf2 = rejection_transfer(r[delay_frames:], pol, frame_rate_hz, grp, nperseg=nperseg)
        _, out.pol_psd = modal_psd(pol, frame_rate_hz, nperseg=nperseg)
    if forces is not None:
        fr = _as_series("forces", forces)
        if fr.shape[0] != n:
            raise ShapeError(f"forces has {fr.shape[0]} frames, residual_modes {n}")
        out.forces = fr
        out.force_power = force_power(fr)
    if strehl is not None:
        out.strehl = np.asarray(strehl, np.float64).reshape(n, -1)[:, 0]
        out.strehl_source = "topic"
    else:
        out.strehl = strehl_series(r, wavelength_nm)
        out.strehl_source = f"marechal@{wavelength_nm:g} nm"
    out.long_exposure_strehl = float(np.mean(out.strehl))
    return out


def common_frames(frames: Sequence[np.ndarray], first_frame: int | None = None,
                  last_frame: int | None = None) -> np.ndarray:
    """Frame indices present in every one of ``frames`` (sorted unique arrays), within ``first..last``."""
    common = frames[0]
    for f in frames[1:]:
        common = np.intersect1d(common, f, assume_unique=True)
    if first_frame is not None:
        common = common[common >= first_frame]
    if last_frame is not None:
        common = common[common <= last_frame]
    return common


def longest_consecutive_run(frames: np.ndarray) -> np.ndarray:
    """The longest run of consecutive indices in sorted ``frames`` (the first such run on a tie)."""
    if frames.size == 0:
        return frames
    breaks = np.flatnonzero(np.diff(frames) != 1)
    starts = np.concatenate([[0], breaks + 1])
    stops = np.concatenate([breaks + 1, [frames.size]])
    best = int(np.argmax(stops - starts))
    return frames[starts[best]:stops[best]]


def summarize_bag(
    path: str | os.PathLike[str],
    *,
    frame_rate_hz: float,
    delay_frames: int = 2,
    topics: TopicNames = TopicNames(),
    wavelength_nm: float = 1650.0,
    groups: Sequence[slice] | None = None,
    nperseg: int = 256,
    first_frame: int | None = None,
    last_frame: int | None = None,
    longest_run: bool = False,
) -> BagSummary:
    """Read a bag, align its topics by frame index (intersection of frames) and summarize it.

    ``first_frame``/``last_frame`` (inclusive) restrict the analysis to a frame window (e.g. after
    a gain change).

    The residual topic is required; commands, forces and SR are used when present. Frames missing
    in any topic are reported in ``summary.gaps``; the commands must cover every frame of the
    residual range used (POL needs consecutive frames), else BagError names the gap; with
    ``longest_run`` the longest run of consecutive frames is analysed instead (``summary.frames``).

    Raises:
        BagError: the bag or the residual topic is missing, or the command frames have gaps.
    """
    from soul_ao.bag.reader import open_bag, read_arrays

    info = open_bag(path)
    if topics.residual_modes not in info.topics:
        raise BagError(
            f"bag {path} has no residual topic {topics.residual_modes}; available topics: {sorted(info.topics)}"
        )
    series = {"residual": read_arrays(path, topics.residual_modes)}
    for key, name in (("commands", topics.modal_commands), ("forces", topics.actuator_forces), ("strehl", topics.strehl)):
        if name in info.topics:
            series[key] = read_arrays(path, name)
    common = common_frames([s.frames for s in series.values()], first_frame, last_frame)
    if common.size < 2:
        raise BagError(f"bag {path}: fewer than 2 frames common to topics {[s.topic for s in series.values()]}")
    gaps = {s.topic: s.missing_frames for s in series.values()}
    # Frames dropped from a topic by the intersection count as gaps of the topics that lack them.
    for s in series.values():
        lost = np.setdiff1d(np.arange(common[0], common[-1] + 1), s.frames)
        gaps[s.topic] = np.union1d(gaps[s.topic], lost)

    def pick(key: str) -> np.ndarray | None:
        s = series.get(key)
        if s is None:
            return None
        idx = np.searchsorted(s.frames, common)
        return s.data[idx].reshape(common.size, -1)

    if "commands" in series and np.any(np.diff(common) != 1) and not longest_run:
        holes = common[:-1][np.diff(common) != 1]
        raise BagError(
            f"bag {path}: frames are not consecutive after frame(s) {holes[:10].tolist()}; "
            "pseudo-open-loop needs every frame (longest_run=True analyses the longest run without gap)"
        )
    if "commands" in series and np.any(np.diff(common) != 1):
        # POL and PSDs need consecutive frames: keep the longest run without a gap (gaps reported).
        common = longest_consecutive_run(common)
        if common.size < 2:
            raise BagError(f"bag {path}: no two consecutive frames common to {[s.topic for s in series.values()]}")
    commands = pick("commands")
    residual = pick("residual")
    extra = 0 if commands is None else residual.shape[1] - commands.shape[1]
    if extra > 0:          # the true residual of every mode, commands of the controlled ones: analyse those
        uncontrolled = residual[:, commands.shape[1]:]
        residual = residual[:, :commands.shape[1]]
    summary = summarize_arrays(
        residual_modes=residual,
        frame_rate_hz=frame_rate_hz,
        delay_frames=delay_frames,
        modal_commands=commands,
        forces=pick("forces"),
        strehl=pick("strehl"),
        wavelength_nm=wavelength_nm,
        frames=common,
        groups=groups,
        nperseg=nperseg,
    )
    summary.gaps = gaps
    if extra > 0:
        summary.uncontrolled_modes = int(extra)
        summary.uncontrolled_variance_nm2 = float(modal_variance(uncontrolled.astype(np.float64)).sum())
    return summary


def pol_psd(summary_pol: np.ndarray, frame_rate_hz: float, *, nperseg: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD of POL modal turbulence (alias of :func:`modal_psd`, for clarity at call sites)."""
    return modal_psd(summary_pol, frame_rate_hz, nperseg=nperseg)


def theoretical_group_rtf2(
    freq_hz: np.ndarray,
    gain: np.ndarray,
    forgetting_factor: np.ndarray,
    pol_psd_modes: np.ndarray,
    groups: Sequence[slice],
    frame_rate_hz: float,
    delay_frames: float,
) -> np.ndarray:
    """Theoretical |RTF|^2 of each mode group, weighted as the measurement is.

    The measured group figure is sum_m PSD_res,m / sum_m PSD_pol,m; with PSD_res,m = |RTF_m|^2
    PSD_pol,m the theory is sum_m |RTF_m|^2 PSD_pol,m / sum_m PSD_pol,m, where RTF_m is the
    leaky integrator's rejection for mode m's (g, f) (:func:`soul_ao.physics.transfer.rejection_tf`).

    Args:
        freq_hz: (n_f,) frequencies in Hz.
        gain, forgetting_factor: per-mode effective gain and f (n_modes,).
        pol_psd_modes: (n_f, n_modes) POL PSD used as weights.

    Returns:
        (n_f, n_groups) |RTF|^2.
    """
    from soul_ao.physics.transfer import LoopModel, rejection_tf

    g = np.asarray(gain, np.float64)
    f = np.asarray(forgetting_factor, np.float64)
    w = np.asarray(pol_psd_modes, np.float64)
    n = w.shape[1]
    if g.size < n or f.size < n:
        raise ShapeError(f"gain ({g.size}) / forgetting_factor ({f.size}) shorter than the {n} modes analysed")
    loop = LoopModel(frame_rate_hz=frame_rate_hz, delay_frames=float(delay_frames))
    rtf2 = np.abs(rejection_tf(np.asarray(freq_hz)[:, None], g[None, :n], f[None, :n], loop)) ** 2
    out = np.empty((w.shape[0], len(groups)))
    for i, grp in enumerate(groups):
        den = w[:, grp].sum(axis=1)
        out[:, i] = (rtf2[:, grp] * w[:, grp]).sum(axis=1) / np.where(den > 0, den, np.nan)
    return out


def rejection_crossover_hz(freq_hz: np.ndarray, rtf2: np.ndarray) -> float:
    """Lowest frequency (Hz, linear interpolation) where |RTF|^2 reaches 1 (0 dB), nan if never."""
    x = np.asarray(rtf2, np.float64)
    f = np.asarray(freq_hz, np.float64)
    above = np.flatnonzero((x[1:] >= 1.0) & (x[:-1] < 1.0))
    if above.size == 0:
        return float("nan")
    i = above[0]
    return float(f[i] + (1.0 - x[i]) * (f[i + 1] - f[i]) / (x[i + 1] - x[i]))


def median_frequency_hz(freq_hz: np.ndarray, psd: np.ndarray) -> float:
    """Frequency below which half of a PSD's power lies (Hz)."""
    p = np.asarray(psd, np.float64)
    c = np.cumsum(p)
    if c[-1] <= 0:
        return float("nan")
    return float(np.interp(0.5 * c[-1], c, np.asarray(freq_hz, np.float64)))


@dataclass(frozen=True)
class Comparison:
    """B against A: differences in percent ((B - A) / A * 100)."""

    force_power_diff_percent: float | None
    residual_variance_diff_percent: float
    long_exposure_strehl_a: float | None
    long_exposure_strehl_b: float | None
    force_rms_a: float | None
    force_rms_b: float | None
    force_power_a: float | None = None
    force_power_b: float | None = None
    residual_variance_a: float | None = None
    residual_variance_b: float | None = None

    @property
    def strehl_diff_percent(self) -> float | None:
        """SR of B against A in percent (None without both)."""
        a, b = self.long_exposure_strehl_a, self.long_exposure_strehl_b
        return None if a is None or b is None or a == 0 else percent_diff(a, b)

    @property
    def force_rms_diff_percent(self) -> float | None:
        a, b = self.force_rms_a, self.force_rms_b
        return None if a is None or b is None or a == 0 else percent_diff(a, b)

    def table(self, label_a: str = "A", label_b: str = "B") -> str:
        """A plain-text table of the comparison: each quantity for A and B, and B against A in percent."""
        def fmt(v: float | None, spec: str) -> str:
            return "n/a" if v is None else format(v, spec)

        def pct(v: float | None) -> str:
            return "n/a" if v is None else f"{v:+.1f} %"

        rows = [
            ("quantity", label_a, label_b, f"diff ({label_b} vs {label_a})"),
            ("SR (mean per-frame Marechal)", fmt(self.long_exposure_strehl_a, ".4f"), fmt(self.long_exposure_strehl_b, ".4f"),
             pct(self.strehl_diff_percent)),
            ("residual variance [nm^2]", fmt(self.residual_variance_a, ".4g"), fmt(self.residual_variance_b, ".4g"),
             pct(self.residual_variance_diff_percent)),
            ("force RMS [N]", fmt(self.force_rms_a, ".4g"), fmt(self.force_rms_b, ".4g"), pct(self.force_rms_diff_percent)),
            ("force power [N^2]", fmt(self.force_power_a, ".4g"), fmt(self.force_power_b, ".4g"),
             pct(self.force_power_diff_percent)),
        ]
        widths = [max(len(r[i]) for r in rows) for i in range(4)]
        return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def percent_diff(a: float, b: float) -> float:
    """(b - a) / a * 100; raises ParameterError when ``a`` is 0."""
    if a == 0:
        raise ParameterError("reference value is 0: percent difference undefined")
    return (b - a) / a * 100.0


def compare(a: BagSummary, b: BagSummary) -> Comparison:
    """Compare two runs: force power, total residual variance and SR of B against A."""
    power = None
    rms_a = rms_b = None
    if a.force_power is not None and b.force_power is not None:
        power = percent_diff(a.force_power, b.force_power)
    if a.forces is not None:
        rms_a = float(np.sqrt(np.mean(a.forces**2)))
    if b.forces is not None:
        rms_b = float(np.sqrt(np.mean(b.forces**2)))
    return Comparison(
        force_power_diff_percent=power,
        residual_variance_diff_percent=percent_diff(float(a.residual_variance_nm2.sum()), float(b.residual_variance_nm2.sum())),
        long_exposure_strehl_a=a.long_exposure_strehl,
        long_exposure_strehl_b=b.long_exposure_strehl,
        force_rms_a=rms_a,
        force_rms_b=rms_b,
        force_power_a=a.force_power,
        force_power_b=b.force_power,
        residual_variance_a=float(a.residual_variance_nm2.sum()),
        residual_variance_b=float(b.residual_variance_nm2.sum()),
    )


def common_frame_range(a: BagSummary, b: BagSummary) -> tuple[int, int] | None:
    """The frames both runs analysed, (first, last) inclusive, or None when they do not overlap."""
    lo, hi = max(int(a.frames[0]), int(b.frames[0])), min(int(a.frames[-1]), int(b.frames[-1]))
    return (lo, hi) if hi - lo >= 1 else None


def residual_opd_frames(
    path: str | os.PathLike[str],
    frames: np.ndarray,
    *,
    turbulence_topic: str = "/soul/turbulence_opd",
    mirror_topic: str = "/soul/mirror_opd",
    max_frames: int = 200,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Residual OPD maps (turbulence minus mirror, nm) of up to ``max_frames`` frames of ``frames``.

    Frames are taken evenly over ``frames`` among those where both maps were recorded (the images may
    be decimated). Returns (frames used, maps (n, N, N)), or None when the bag lacks either topic.
    """
    from soul_ao.bag.cdr import decode_frame
    from soul_ao.bag.reader import iter_raw, open_bag

    info = open_bag(path)
    if turbulence_topic not in info.topics or mirror_topic not in info.topics:
        return None
    lo, hi = int(frames[0]), int(frames[-1])
    maps: dict[str, dict[int, np.ndarray]] = {turbulence_topic: {}, mirror_topic: {}}
    step = max(1, (hi - lo + 1) // (4 * max_frames))         # keep the memory bounded: a coarse pre-selection
    for topic, _, raw in iter_raw(path, [turbulence_topic, mirror_topic]):
        msg = decode_frame(raw)
        if lo <= msg.frame <= hi and (msg.frame - lo) % step == 0:
            maps[topic].setdefault(msg.frame, msg.array.reshape(msg.array.shape[-2:]))
    both = np.array(sorted(set(maps[turbulence_topic]) & set(maps[mirror_topic])), np.int64)
    if both.size == 0:
        return None
    if both.size > max_frames:
        both = both[np.linspace(0, both.size - 1, max_frames).round().astype(int)]
    stack = np.stack([maps[turbulence_topic][k].astype(np.float64) - maps[mirror_topic][k] for k in both])
    return both, stack


@dataclass
class LongExposurePSF:
    """A long-exposure PSF normalised to the diffraction-limited peak (its peak is the SR)."""

    image: np.ndarray
    pixel_lambda_over_d: float
    wavelength_nm: float
    strehl: float
    n_frames: int


def long_exposure_psf(opd_nm: np.ndarray, mask: np.ndarray, wavelength_nm: float, *, pad: int = 2,
                      half_width_lambda_over_d: float = 12.0) -> LongExposurePSF:
    """Mean of the short-exposure PSFs of the residual OPD maps ``opd_nm`` (n, N, N) over the pupil ``mask``.

    Sampling ``1/pad`` lambda/D per pixel; the image is cropped to +- ``half_width_lambda_over_d``.
    """
    maps = np.asarray(opd_nm, np.float64)
    if maps.ndim == 2:
        maps = maps[None]
    m = np.asarray(mask, bool)
    if maps.shape[1:] != m.shape:
        raise ShapeError(f"OPD maps {maps.shape[1:]} and pupil mask {m.shape} differ in shape")
    n = m.shape[0]
    size = pad * n
    reference = np.abs(np.fft.fft2(m.astype(np.complex128), s=(size, size))) ** 2
    peak = reference.max()
    acc = np.zeros((size, size))
    for w in maps:
        field = np.where(m, np.exp(2j * np.pi * w / wavelength_nm), 0)
        acc += np.abs(np.fft.fft2(field, s=(size, size))) ** 2
    psf = np.fft.fftshift(acc / maps.shape[0] / peak)
    half = min(size // 2, int(round(half_width_lambda_over_d * pad)))
    c = size // 2
    image = psf[c - half:c + half + 1, c - half:c + half + 1]
    return LongExposurePSF(image, 1.0 / pad, wavelength_nm, float(psf.max()), maps.shape[0])


def force_densities(a: np.ndarray, b: np.ndarray, bins: int = 100) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Histograms of two runs' forces on common bins, as probability densities (1/N): (edges, density A,
    density B). Densities, not counts: a run twice as long is not twice as tall."""
    fa, fb = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    edges = np.histogram_bin_edges(np.concatenate([fa, fb]), bins=bins)
    return edges, np.histogram(fa, bins=edges, density=True)[0], np.histogram(fb, bins=edges, density=True)[0]
