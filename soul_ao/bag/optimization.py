"""The optimiser on a recorded run (Sec. 7.2): per-mode gain and forgetting factor from a bag.

From the bag's ``<ns>/modal_measurement`` and ``<ns>/modal_command`` (required) and, when recorded, the
emulator's true residual ``<ns>/residual_modes``, with the run's configuration (loop rate and delay
above all): the modal turbulence, noise and aliasing PSDs (:mod:`soul_ao.bag.disturbance`), then per
mode the ``(g, f)`` that minimises the predicted residual within the stability limit
(:mod:`soul_ao.physics.optimizer`); the predicted residual of the recorded gains beside it; the report
``soul-ao optimize`` prints and the profile YAML it writes. Used by that command and by the
``optimize`` scenario.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soul_ao.errors import BagError, ParameterError
from soul_ao.physics.optimizer import DEFAULT_MAX_GAIN_FRACTION, DEFAULT_MIN_FORGETTING

#: The start-up transient left out by default: the slowest controlled mode's closed-loop settling to
#: 1e-3 of its start, ln(1000) / g_min frames (a leaky integrator's dominant pole is ~1 - g), plus the
#: delay, and at least this many frames.
TRANSIENT_MIN_FRAMES = 100
#: Closed-loop frames the optimiser needs at least (two Welch segments of the shortest length).
MIN_CLOSED_FRAMES = 256


@dataclass
class OptimizeOptions:
    """What to optimise from (the options of ``soul-ao optimize``; ``None``: from the bag or configuration)."""

    bag: str
    config: str | None = None                  #: configuration YAML over the built-in one
    overrides: list[str] = field(default_factory=list)  #: ``KEY=VALUE`` over it
    namespace: str = "/soul"
    frame_rate: float | None = None            #: loop frame rate [Hz]
    delay: int | None = None                   #: loop delay [frames]
    first_frame: int | None = None             #: default: after the start-up transient
    last_frame: int | None = None              #: default: the last frame the loop was closed
    nperseg: int = 1024                        #: Welch segment length [frames]
    aliasing_ratio: float | None = None        #: aliasing PSD / turbulence PSD, instead of the true residual
    max_gain_fraction: float = DEFAULT_MAX_GAIN_FRACTION
    min_forgetting: float = DEFAULT_MIN_FORGETTING


@dataclass
class BagOptimization:
    """What ``optimize`` found for one bag (all per mode over the measured modes)."""

    path: str
    frames: np.ndarray
    frame_rate_hz: float
    delay_frames: int
    estimate: object                       # soul_ao.bag.disturbance.DisturbanceEstimate
    optimized: object                      # soul_ao.physics.optimizer.OptimizedGains
    recorded_gain: np.ndarray | None
    recorded_forgetting: np.ndarray | None
    recorded_source: str
    predicted_recorded_nm2: np.ndarray | None
    measured_recorded_nm2: np.ndarray | None
    config_source: str = ""
    notes: list[str] = field(default_factory=list)     #: frames left out, and why


def _aligned(path: str, topics: dict[str, str], first: int | None, last: int | None) -> tuple[np.ndarray, dict]:
    """Frames common to every topic (within ``first..last``), their longest run without a gap, and the
    arrays (float64, one row per frame) of each topic on it."""
    from soul_ao.bag.analysis import common_frames, longest_consecutive_run
    from soul_ao.bag.reader import read_arrays

    series = {key: read_arrays(path, topic) for key, topic in topics.items()}
    common = common_frames([s.frames for s in series.values()], first, last)
    if common.size < 2:
        raise BagError(f"bag {path}: fewer than 2 frames common to {sorted(topics.values())} in the range asked")
    common = longest_consecutive_run(common)
    arrays = {key: s.data[np.searchsorted(s.frames, common)].reshape(common.size, -1).astype(np.float64)
              for key, s in series.items()}
    return common, arrays


def run_configuration(options: OptimizeOptions, timeline: list) -> tuple[object, str]:
    """The run's configuration and where it came from: the bag's run record with ``--config``/``--set``
    over it (:func:`soul_ao.bag.run_info.analysis_config`); for an older bag, ``--config``/``--set``
    when given, else the ``config_file`` and ``overrides`` the controller node declared (recorded on
    ``/parameter_events``), else the built-in one."""
    from soul_ao.bag.run_info import read_run, analysis_config
    from soul_ao.config import load_config

    if read_run(options.bag) is not None:
        ac = analysis_config(options.bag, options.config, options.overrides)
        return ac.config, ac.note
    if options.config or options.overrides:
        return load_config(options.config, options.overrides), "given (--config/--set)"
    recorded = {c.name: c.value for c in timeline if c.source == "parameter_events:new"
                and c.node.rstrip("/").endswith("controller") and c.name in ("config_file", "overrides")}
    if not recorded:
        return load_config(), "built-in (the bag records none: give the run's with --config/--set)"
    overrides = [str(x) for x in recorded.get("overrides") or []]
    config_file = str(recorded.get("config_file") or "")
    config = load_config(config_file or None, overrides)
    return config, (f"the run's, recorded in the bag (config_file {config_file or 'built-in'}, "
                    f"overrides {' '.join(overrides) or 'none'})")


def _frame_window(options: OptimizeOptions, timeline: list, gain: np.ndarray | None, delay: int,
                  frames: tuple[int, int]) -> tuple[int | None, int | None, list[str]]:
    """(first, last, notes): the frames to use, the closed-loop ones after the start-up transient unless
    ``--first-frame``/``--last-frame`` say otherwise.

    Raises:
        BagError: the loop was open on frames asked for, or too few closed-loop frames are left.
    """
    first, last, notes = options.first_frame, options.last_frame, []
    from soul_ao.bag.events import loop_opened

    opened = loop_opened(options.bag, timeline)
    if opened is not None:
        at, why = opened
        if last is not None and last >= at:
            raise BagError(f"bag {options.bag}: the loop opened at frame {at} ({why}): frames from {at} on are open "
                           f"loop, not what the optimiser models; give --last-frame {at - 1} or less")
        last = at - 1
        notes.append(f"warning: the loop opened at frame {at} ({why}): frames {at}.. left out (open loop)")
    if first is None:
        g = None if gain is None else gain[gain > 0]
        settle = int(np.ceil(np.log(1000.0) / float(g.min()))) + delay if g is not None and g.size else 0
        first = frames[0] + max(TRANSIENT_MIN_FRAMES, settle)
        notes.append(f"start-up transient left out: frames {frames[0]}..{first - 1} (the slowest mode's settling, "
                     f"ln(1000) / g_min + delay, at least {TRANSIENT_MIN_FRAMES} frames; --first-frame to choose)")
    end = frames[1] if last is None else min(last, frames[1])
    if end - first + 1 < MIN_CLOSED_FRAMES:
        raise BagError(f"bag {options.bag}: too few closed-loop frames, {max(end - first + 1, 0)} ({first}..{end}), after the "
                       f"start-up transient{' and before the loop opened' if opened else ''}; the optimiser needs "
                       f"{MIN_CLOSED_FRAMES} at least")
    return first, last, notes


def optimize_bag(options: OptimizeOptions, config: object | None = None,
                 config_source: str = "given by the caller") -> BagOptimization:
    """Read the bag, estimate the disturbance, optimise, predict the recorded gains' residual.

    ``config``, when given, is the run's configuration (a scenario's), instead of the one ``options`` or
    the bag name."""
    from soul_ao.bag.disturbance import estimate_disturbance
    from soul_ao.bag.events import controller_state, read_parameter_timeline
    from soul_ao.bag.reader import open_bag
    from soul_ao.physics.optimizer import optimize_gains, predicted_residual
    from soul_ao.physics.transfer import LoopModel
    from soul_ao.system import controller_gains

    timeline = read_parameter_timeline(options.bag)
    if config is None:
        config, config_source = run_configuration(options, timeline)
    rate = options.frame_rate or config.loop.frame_rate_hz
    delay = config.loop.delay_frames if options.delay is None else options.delay
    loop = LoopModel(frame_rate_hz=rate, delay_frames=float(delay))
    ns = options.namespace.rstrip("/")
    info = open_bag(options.bag)
    topics = {"measurement": f"{ns}/modal_measurement", "commands": f"{ns}/modal_command"}
    missing = [t for t in topics.values() if t not in info.topics]
    if missing:
        raise BagError(f"bag {options.bag} lacks {', '.join(missing)} (the optimiser needs the modal measurements and "
                       f"commands); it has: {', '.join(sorted(info.topics)) or 'no topics'}")
    if f"{ns}/residual_modes" in info.topics:
        topics["residual"] = f"{ns}/residual_modes"
    try:                                           # the recorded gains: the transient's length
        gd, fd = controller_gains(config, config.controller.n_controlled)
        recorded_gain = controller_state(timeline, gd, fd).gain
    except (BagError, ParameterError, ValueError):
        recorded_gain = None
    span = _frame_span(options.bag, topics["measurement"])
    first, last, notes = _frame_window(options, timeline, recorded_gain, delay, span)
    frames, arrays = _aligned(options.bag, topics, first, last)
    meas, cmd, res = arrays["measurement"], arrays["commands"], arrays.get("residual")
    if meas.shape != cmd.shape:
        raise BagError(f"bag {options.bag}: modal_measurement has {meas.shape[1]} modes, modal_command {cmd.shape[1]}")
    use_residual = res is not None and options.aliasing_ratio is None
    estimate = estimate_disturbance(meas, cmd, frame_rate_hz=rate, delay_frames=delay, nperseg=options.nperseg,
                                    true_residual_nm=res if use_residual else None, aliasing_ratio=options.aliasing_ratio)
    optimized = optimize_gains(estimate.disturbance, loop, max_gain_fraction=options.max_gain_fraction,
                               min_forgetting=options.min_forgetting)
    n = meas.shape[1]
    g0 = f0 = predicted = None
    source = "unknown"
    try:
        gd, fd = controller_gains(config, n)
        state = controller_state(timeline, gd, fd)
        if state.gain.size < n:
            raise BagError(f"the recorded controller has {state.gain.size} gains for {n} measured modes")
        g0, f0, source = state.gain[:n], state.forgetting_factor[:n], state.source
        if state.last_change_frame is not None and state.last_change_frame > frames[0]:
            source += (f"; warning: the gains changed at frame {state.last_change_frame}, within the frames used: "
                       f"the recorded-gains prediction and measurement mix two settings (use --first-frame "
                       f"{state.last_change_frame})")
        predicted = predicted_residual(estimate.disturbance, g0, f0, loop)
    except (BagError, ParameterError) as err:
        source = f"not available ({err})"
    measured = None if res is None else np.mean(res[:, :n] ** 2, axis=0)
    return BagOptimization(options.bag, frames, rate, delay, estimate, optimized, g0, f0, source, predicted, measured,
                           config_source, notes)


def _frame_span(path: str, topic: str) -> tuple[int, int]:
    """(first, last) frame recorded on ``topic``."""
    from soul_ao.bag.reader import read_arrays

    s = read_arrays(path, topic)
    if not len(s):
        raise BagError(f"bag {path}: no message on {topic}")
    return int(s.frames[0]), int(s.frames[-1])


def write_profile(path: Path, result: BagOptimization) -> None:
    """The profile as YAML the controller's ``profile`` parameter takes: per-mode gain and forgetting factor."""
    import yaml

    opt = result.optimized
    header = [f"# soul-ao optimize {result.path}: frames {int(result.frames[0])}..{int(result.frames[-1])}, "
              f"{result.frame_rate_hz:g} Hz, delay {result.delay_frames} frames",
              f"# predicted residual {float(opt.residual_nm2.sum()):.6g} nm^2 over {opt.gain.size} modes"]
    if result.predicted_recorded_nm2 is not None:
        header.append(f"# (recorded gains: predicted {float(result.predicted_recorded_nm2.sum()):.6g} nm^2)")
    body = yaml.safe_dump({"gain": [float(x) for x in opt.gain],
                           "forgetting_factor": [float(x) for x in opt.forgetting_factor]},
                          default_flow_style=None, width=100)
    try:
        path.write_text("\n".join(header) + "\n" + body)
    except OSError as err:
        raise ParameterError(f"cannot write the profile {path}: {err.strerror or err}") from err


def paper_fits() -> dict[str, str]:
    """The paper's coefficients (Sec. 7.2) of each form, keyed by the form's first coefficient name."""
    from soul_ao.physics.controller import FIT_CASES

    return {"a1": "a1 = 4.7e-4 (40x40, 0.6\"), 6.0e-4 (1.4\")",
            "a2": f"a2 = {FIT_CASES['20x20']['a2']:.1e}, b2 = {FIT_CASES['20x20']['b2']:.1e} (20x20, R = 14.5)",
            "a4": f"a4 = {FIT_CASES['10x10']['a4']:.1e} (10x10, R = 16.5)"}


def format_report(r: BagOptimization) -> str:
    """What ``soul-ao optimize`` prints of a bag: disturbance, predicted residuals per mode group, fits."""
    from soul_ao.bag.analysis import mode_groups
    from soul_ao.physics.optimizer import fit_forgetting_curves

    lines: list[str] = []
    out = lines.append
    est, opt, d = r.estimate, r.optimized, r.estimate.disturbance
    n = d.n_modes
    out(f"bag {r.path}: frames {int(r.frames[0])}..{int(r.frames[-1])} ({r.frames.size}), {r.frame_rate_hz:g} Hz, "
        f"delay {r.delay_frames} frames, {n} modes, PSD bins of {d.df_hz:.3g} Hz")
    out(f"configuration: {r.config_source}")
    for note in r.notes:
        out(note)
    out(f"noise: white plateau of the PSD above 0.75 Nyquist; aliasing: {est.aliasing_source}")
    out(f"recorded gains: {r.recorded_source}")
    turb, noise, alias = (d.variance(p) for p in (d.turbulence_psd, d.noise_psd, d.aliasing_psd))
    out("\nvariances in nm^2 per mode group (predicted = the integral of |RTF|^2 turbulence + |NTF|^2 (noise + "
        "aliasing)):")
    head = f"  {'modes':>9}  {'turbulence':>11}  {'noise':>9}  {'aliasing':>9}  {'recorded: pred':>14}  " \
           f"{'measured':>9}  {'optimised: pred':>15}  {'change':>7}  {'g':>11}  {'f':>15}"
    out(head)
    groups = mode_groups(n) + [slice(0, n)]
    for i, g in enumerate(groups):
        label = "all" if i == len(groups) - 1 else f"{g.start + 1}-{g.stop}"
        pred0 = None if r.predicted_recorded_nm2 is None else float(r.predicted_recorded_nm2[g].sum())
        meas = "" if r.measured_recorded_nm2 is None else f"{float(r.measured_recorded_nm2[g].sum()):9.4g}"
        pred1 = float(opt.residual_nm2[g].sum())
        change = "" if pred0 is None else f"{100 * (pred1 - pred0) / pred0:+6.1f}%"
        out(f"  {label:>9}  {turb[g].sum():11.4g}  {noise[g].sum():9.4g}  {alias[g].sum():9.4g}  "
            f"{'' if pred0 is None else f'{pred0:14.4g}':>14}  {meas:>9}  {pred1:15.4g}  {change:>7}  "
            f"{opt.gain[g].min():5.3f}-{opt.gain[g].max():5.3f}  "
            f"{opt.forgetting_factor[g].min():7.5f}-{opt.forgetting_factor[g].max():7.5f}")
    capped = int(np.sum(opt.at_gain_cap))
    if capped:
        out(f"  {capped} modes sit on the gain cap (--max-gain-fraction x the stability limit): they would take more")
    out("\nforgetting factor versus mode number x (1-based), least-squares fits of the paper's forms (Sec. 7.2):")
    paper = paper_fits()
    for fit in fit_forgetting_curves(opt.forgetting_factor):
        values = ", ".join(f"{k} = {v:.3g}" for k, v in zip(fit.names, fit.values))
        out(f"  {fit.form:<20}  {values:<28}  rms {fit.rms:.2g}   paper: {paper[fit.names[0]]}")
    return "\n".join(lines)
