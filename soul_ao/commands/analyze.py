"""``soul-ao analyze [BAG ...]``: the AO figures of recorded runs (rosbags only, no ROS needed).

Several bags are analysed one after the other; with none, the newest bag under ``bags/``.

Prints, from the frame-aligned topics of ``<ns>`` (default ``/soul``): the residual variance per mode
group (SOUL's 30/70/100/300), the residual PSD summary (median and peak frequency), the POL
turbulence per group (residual + delayed modal command), the measured rejection |RTF|^2 beside the
theory for the (g, f) in use (from ``loop_events`` / ``/parameter_events`` if recorded, else from the
configuration given with ``--config``/``--set``/``--profile``), the SR over time and its long-exposure
value, the ASM force histogram and power, the parameters (starting values, then the changes made during
the run with the frame each took effect at) and the frame gaps. ``--plots DIR`` writes PNGs (modal
RMS, PSD, RTF, SR, forces, long-exposure PSF when the OPD maps are recorded), each titled with the
run (bag, profile, band, rate, seeing, magnitude); with several bags, in ``DIR/<bag name>/``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from soul_ao.commands.common import add_config_arguments, config_from_args

HELP = "analyse a recorded bag: modal residuals, PSD, POL turbulence, RTF vs theory, SR, forces, parameters"

RTF_REPORT_HZ = (1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 400.0)


def add_bag_analysis_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by ``analyze`` and ``compare``."""
    add_config_arguments(parser)
    parser.add_argument("--namespace", default="/soul", help="topic namespace (default /soul)")
    parser.add_argument("--residual-topic", default="modal_measurement",
                        help="residual modes topic under the namespace: modal_measurement (B s, SOUL's estimate, "
                             "default) or residual_modes (the emulator's true residual)")
    parser.add_argument("--frame-rate", type=float, help="loop frame rate [Hz] (default: configuration)")
    parser.add_argument("--delay", type=int, help="loop delay [frames] (default: configuration)")
    parser.add_argument("--wavelength", type=float, default=None,
                        help="science wavelength for Marechal SR [nm] (default: configuration's band)")
    parser.add_argument("--first-frame", type=int, help="analyse frames >= this one")
    parser.add_argument("--last-frame", type=int, help="analyse frames <= this one")
    parser.add_argument("--nperseg", type=int, default=256, help="Welch segment length [frames]")
    parser.add_argument("--plots", metavar="DIR", help="write PNG plots into DIR")
    parser.add_argument("--log-counts", action="store_true", help="force histograms on a log count axis")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bags", nargs="*", metavar="BAG",
                        help="bag directories (default: the newest under bags/)")
    add_bag_analysis_arguments(parser)
    parser.add_argument("--profile", help="gain profile for the theory when none is recorded "
                                          "(default: configuration's controller.profile)")


def bag_config(path: str, args: argparse.Namespace):
    """The :class:`~soul_ao.bag.run_info.AnalysisConfig` of the bag: the run's recorded configuration with
    ``--config``/``--set`` over it; for a bag that records none, the configuration given (as before)."""
    from soul_ao.bag.run_info import analysis_config

    return analysis_config(path, args.config, args.overrides, fallback=config_from_args(args),
                           fallback_note="the configuration given to this command (--config/--set, else the built-in "
                                         "one): the bag does not record the run's (recorded by an older soul_ao)")


def summarize(path: str, args: argparse.Namespace):
    """(summary, analysis configuration) of the bag at ``path`` with the options of ``args``."""
    from soul_ao.bag.analysis import TopicNames, summarize_bag
    from soul_ao.physics.science import SCIENCE_BANDS_NM

    ac = bag_config(path, args)
    config = ac.config
    ns = args.namespace.rstrip("/")
    topics = TopicNames(
        residual_modes=f"{ns}/{args.residual_topic}",
        modal_commands=f"{ns}/modal_command",
        actuator_forces=f"{ns}/actuator_forces",
        actuator_positions=f"{ns}/actuator_positions",
        strehl=f"{ns}/strehl",
    )
    rate = args.frame_rate or config.loop.frame_rate_hz
    delay = config.loop.delay_frames if args.delay is None else args.delay
    wavelength = args.wavelength or SCIENCE_BANDS_NM.get(config.science.band, 1650.0)
    summary = summarize_bag(path, frame_rate_hz=rate, delay_frames=delay, topics=topics, wavelength_nm=wavelength,
                            nperseg=args.nperseg, first_frame=args.first_frame, last_frame=args.last_frame,
                            longest_run=True)
    return summary, ac


def _group_label(g: slice) -> str:
    return f"{g.start + 1}-{g.stop}"


def print_analysis(path: str, args: argparse.Namespace) -> int:
    from soul_ao.bag.analysis import median_frequency_hz, rejection_crossover_hz, theoretical_group_rtf2
    from soul_ao.bag.events import controller_state, read_parameter_timeline
    from soul_ao.system import controller_gains

    s, ac = summarize(path, args)
    config = ac.config
    n_modes = s.residual_variance_nm2.size
    timeline = read_parameter_timeline(path)
    info, where = run_info(path, s, ac, timeline, args)
    print(f"bag {path}: frames {s.frames[0]}..{s.frames[-1]} ({s.frames.size} used), frame rate {s.frame_rate_hz:g} Hz, "
          f"delay {s.delay_frames} frames, {n_modes} modes")
    print(f"run: {info.describe()} ({where})")
    if s.uncontrolled_modes:
        print(f"note: {args.residual_topic} has {n_modes + s.uncontrolled_modes} modes, modal_command {n_modes}: the "
              f"figures are of the {n_modes} modes the controller commands; modes {n_modes + 1}-"
              f"{n_modes + s.uncontrolled_modes} (not controlled) hold {s.uncontrolled_variance_nm2:.4g} nm^2 "
              f"({np.sqrt(s.uncontrolled_variance_nm2):.4g} nm rms) more residual")
    check_rate(path, s.frame_rate_hz)
    # -- residual and POL per group
    print("\nmodal residual (variance in nm^2, rms in nm) per mode group:")
    print(f"  {'modes':>9}  {'res var':>12}  {'res rms':>9}  {'POL var':>12}  {'POL rms':>9}  {'med f Hz':>8}  {'peak f Hz':>9}")
    f = s.psd_f_hz
    for g in s.groups:
        var = float(s.residual_variance_nm2[g].sum())
        pol = "" if s.pol_rms_nm is None else f"{float((s.pol_rms_nm[g] ** 2).sum()):12.4g}"
        pol_rms = "" if s.pol_rms_nm is None else f"{np.sqrt(float((s.pol_rms_nm[g] ** 2).sum())):9.4g}"
        psd = s.residual_psd[:, g].sum(axis=1)
        print(f"  {_group_label(g):>9}  {var:12.4g}  {np.sqrt(var):9.4g}  {pol:>12}  {pol_rms:>9}  "
              f"{median_frequency_hz(f, psd):8.1f}  {f[int(np.argmax(psd[1:])) + 1]:9.1f}")
    total = float(s.residual_variance_nm2.sum())
    print(f"  {'all':>9}  {total:12.4g}  {np.sqrt(total):9.4g}")
    # -- parameters and RTF theory
    theory = None
    if s.rtf2 is not None:
        g0, f0 = controller_gains(config, n_modes, args.__dict__.get("profile"))
        try:
            state = controller_state(timeline, g0, f0)
            theory = theoretical_group_rtf2(f, state.gain, state.forgetting_factor, s.pol_psd, s.groups,
                                            s.frame_rate_hz, s.delay_frames)
        except Exception as err:  # noqa: BLE001 - reported, the rest of the analysis stands
            print(f"\nRTF theory unavailable: {err}")
            state = None
        if state is not None:
            where = "" if state.last_change_frame is None else f", last change at frame {state.last_change_frame}"
            print(f"\nrejection |RTF|^2 in dB, measured (theory for g, f from {state.source}{where}; "
                  f"g {state.gain.min():.3g}..{state.gain.max():.3g}, f {state.forgetting_factor.min():.6g}.."
                  f"{state.forgetting_factor.max():.6g}):")
        df = float(f[1] - f[0])
        freqs = [x for x in RTF_REPORT_HZ if df <= x < s.frame_rate_hz / 2]
        print("  " + f"{'modes':>9}" + "".join(f"{x:>13g}" for x in freqs) + f"{'0 dB at Hz':>16}")
        for i, g in enumerate(s.groups):
            row = []
            for x in freqs:
                j = max(1, int(np.argmin(np.abs(f - x))))
                with np.errstate(divide="ignore"):
                    meas = 10 * np.log10(s.rtf2[j, i])
                with np.errstate(divide="ignore"):
                    th = "" if theory is None else f"({10 * np.log10(theory[j, i]):+.1f})"
                row.append(f"{meas:+6.1f}{th:>7}")
            cross = rejection_crossover_hz(f, s.rtf2[:, i])
            cross_th = "" if theory is None else f" ({rejection_crossover_hz(f, theory[:, i]):.1f})"
            print("  " + f"{_group_label(g):>9}" + "".join(f"{c:>13}" for c in row) + f"{cross:9.1f}{cross_th:>8}")
    # -- SR
    if s.strehl is not None:
        bins = np.array_split(s.strehl, min(10, s.strehl.size))
        print(f"\nSR ({s.strehl_source}) over time, {len(bins)} equal parts: " + " ".join(f"{b.mean():.4f}" for b in bins))
        print(f"mean per-frame SR (Marechal, exp(-(2 pi rms / wavelength)^2) of each frame's residual, "
              f"{strehl_words(s, config)}, averaged over frames): {s.long_exposure_strehl:.4f}")
    psf = run_psf(path, s, config, args, info)
    if psf is not None:
        print(f"long-exposure SR (peak of the mean PSF of the recorded residual OPD maps, {psf.n_frames} frames, "
              f"{psf.wavelength_nm:g} nm): {psf.strehl:.4f}")
    # -- forces
    if s.forces is not None:
        counts, edges = np.histogram(s.forces.ravel(), bins=10)
        p = np.percentile(s.forces, [1, 50, 99])
        print(f"\nASM forces: power {s.force_power:.6g} N^2 (mean over frames of the sum over the {s.forces.shape[1]} "
              f"actuators of force^2: proportional to the voice coils' electric power), rms "
              f"{np.sqrt(np.mean(s.forces ** 2)):.4g} N, percentiles 1/50/99 %: {p[0]:.4g} / {p[1]:.4g} / {p[2]:.4g} N, "
              f"force limit {config.asm.force_limit_n:g} N")
        peak = counts.max()
        for c, lo, hi in zip(counts, edges[:-1], edges[1:]):
            print(f"  {lo:+10.4g} .. {hi:+10.4g} N  {c:9d}  {'#' * int(round(40 * c / peak))}")
    # -- parameters: starting values, then the changes made during the run
    print_parameters(timeline)
    # -- gaps
    print("\nframe gaps:")
    for topic, missing in sorted(s.gaps.items()):
        if missing.size:
            print(f"  {topic}: {missing.size} missing frame(s), first {missing[:10].tolist()}")
        else:
            print(f"  {topic}: none")
    if args.plots:
        out = Path(args.plots)
        if len(getattr(args, "bags", None) or []) > 1:
            out = out / Path(path).name
        write_plots(s, theory, out, info, config, path=path, log_counts=args.log_counts, args=args, psf=psf)
    return 0


def print_parameters(timeline) -> None:
    """The starting values (per node, one line each) and the changes made during the run."""
    from soul_ao.bag.events import ROS_INTERNAL_PARAMETERS, split_timeline

    starting, changes = split_timeline(timeline)
    print(f"\nparameters at the start (as declared; ROS-internal {', '.join(ROS_INTERNAL_PARAMETERS)} left out):")
    if not starting:
        print("  none recorded (the recorder started after the nodes declared them)")
    by_node: dict[str, list] = {}
    for c in starting:
        by_node.setdefault(c.node, []).append(c)
    for node, values in by_node.items():
        text = ", ".join(f"{c.name} = {'(not set)' if c.value is None else c.value_summary()}" for c in values)
        print(f"  {node}: {text}")
    print(f"\nparameter changes during the run: {len(changes)}")
    t0 = timeline[0].time_ns if timeline else 0
    for c in changes[:50]:
        fr = "" if c.frame is None else f"frame {c.frame}"
        how = ("set, took effect at " + fr) if c.set_time_ns is not None and c.frame is not None else \
            ("took effect at " + fr + " (the set itself was not recorded)") if c.frame is not None else \
            "set (no loop_events entry: not a frame-synchronous parameter, or not applied)"
        print(f"  {(c.time_ns - t0) / 1e9:9.3f} s  {fr:>12}  {c.node}  {c.name} = {c.value_summary()}  [{how}]")
    if len(changes) > 50:
        print(f"  ... {len(changes) - 50} more")


def _recorded_start(timeline, node_suffix: str, name: str, kinds=(str,)):
    """The value a node had for ``name`` at the start (asked by the recorder, else its declaration on
    /parameter_events), else None."""
    from soul_ao.bag.events import START_SOURCES

    for source in START_SOURCES:
        for c in timeline:
            if c.source == source and c.name == name and c.node.rstrip("/").endswith(node_suffix) \
                    and isinstance(c.value, kinds) and not isinstance(c.value, bool):
                return c.value
    return None


def check_rate(path: str, frame_rate_hz: float) -> str | None:
    """Warn (and return the warning) when a real-time run's recorded rate is not the rate analysed."""
    from soul_ao.bag.events import recorded_pacing

    pacing, reached = recorded_pacing(path)
    if pacing != "realtime" or reached is None or abs(reached - frame_rate_hz) <= 0.1 * frame_rate_hz:
        return None
    text = (f"warning: the nodes of this real-time run ran at ~{reached:.0f} frames/s (recorded loop_diagnostics), "
            f"but the analysis uses {frame_rate_hz:g} Hz (configuration): frequencies, PSDs and the RTF theory "
            f"are off by x{frame_rate_hz / reached:.2f}; give the run's rate: --frame-rate {reached:.0f} "
            f"(or --set loop.frame_rate_hz=...), or, if the run could not hold its rate, see soul-ao up's warnings")
    print(text)
    return text


#: Option of analyze -> (what it sets, in words) for the note on what overrides the bag.
_COMMAND_OVERRIDES = (("frame_rate", "--frame-rate", "rate"), ("delay", "--delay", "delay"),
                      ("profile", "--profile", "profile"), ("wavelength", "--wavelength", "wavelength"))


def run_info(path: str, s, ac, timeline, args: argparse.Namespace):
    """(RunInfo of the run, where its values came from, in words).

    ``ac``: the :class:`~soul_ao.bag.run_info.AnalysisConfig` (:func:`bag_config`). A bag with a run
    record gives rate, delay, band, seeing, magnitude, profile and force limit (the nodes' starting
    parameters over its configuration), unless ``--config``/``--set`` or an option of the command
    overrides them; an older bag gives profile, magnitude and force limit where the recorder saw the
    nodes declare them, the rest from the configuration given to the command.
    """
    from soul_ao.bag.plots import RunInfo
    from soul_ao.physics.science import SCIENCE_BANDS_NM

    config = ac.config
    mine = ac.overridden

    def start(node: str, name: str, key: str, kinds=(str,)):
        return None if key in mine else _recorded_start(timeline, node, name, kinds)

    profile = start("controller", "profile", "controller.profile")
    magnitude = start("wfs_camera", "magnitude_r", "guide_star.magnitude_r", (int, float))
    limit = start("asm", "force_limit_n", "asm.force_limit_n", (int, float))
    seeing = start("turbulence_source", "seeing_arcsec", "atmosphere.seeing_arcsec", (int, float))
    given_profile = args.__dict__.get("profile")
    changed = sorted({c.name for c in timeline if c.source.startswith(("parameter_events:changed", "loop_events"))}
                     & {"profile", "magnitude_r"})
    band = config.science.band
    info = RunInfo(name=Path(path).name, profile=(given_profile or profile or config.controller.profile)
                   + (" (changed during the run)" if "profile" in changed else ""),
                   band=band, frame_rate_hz=s.frame_rate_hz,
                   seeing_arcsec=float(seeing if seeing is not None else config.atmosphere.seeing_arcsec),
                   magnitude_r=float(magnitude if magnitude is not None else config.guide_star.magnitude_r),
                   frames=(int(s.frames[0]), int(s.frames[-1])),
                   force_limit_n=float(limit if limit is not None else config.asm.force_limit_n),
                   wavelength_nm=args.wavelength or SCIENCE_BANDS_NM.get(band, 1650.0))
    options = [f"{flag} {getattr(args, key)}" for key, flag, _ in _COMMAND_OVERRIDES
               if getattr(args, key, None) is not None]
    if ac.run is not None:
        where = f"rate, delay, band, seeing, magnitude, profile, force limit from the bag (configuration: {ac.note})"
        if options:
            where += f"; {', '.join(options)} given: they override the bag's"
        return info, where
    from_bag = [n for n, v in (("profile", profile), ("magnitude", magnitude), ("force limit", limit)) if v is not None]
    from_config = [n for n, v in (("profile", profile), ("magnitude", magnitude), ("force limit", limit)) if v is None]
    where = (f"{', '.join(from_bag)} from the bag; " if from_bag else "") + \
        f"{', '.join(['rate', 'band', 'seeing', *from_config])} from the configuration given to analyze " \
        "(--config/--set/--frame-rate: the bag does not record them)"
    return info, where


def strehl_words(s, config) -> str:
    """Where the per-frame SR comes from, in words."""
    if s.strehl_source == "topic":
        return f"the recorded strehl topic, at the run's band {config.science.band}"
    return f"from the residual modes at {s.strehl_source.split('@')[-1]}"


def write_plots(s, theory, out: Path, info=None, config=None, *, path: str | None = None, log_counts: bool = False,
                args: argparse.Namespace | None = None, psf=None) -> None:
    from soul_ao.bag import plots
    from soul_ao.errors import BagError

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise BagError(f"cannot create plot directory {out}: {err.strerror or err}") from err
    label = info.name if info is not None else "run"
    limit = info.force_limit_n if info is not None else None
    written = [plots.plot_modal_rms({label: s}, out / "modal_rms.png", infos={label: info} if info else None),
               plots.plot_psd(s, out / "residual_psd.png", info=info)]
    if s.rtf2 is not None:
        written.append(plots.plot_rtf(s, theory, out / "rtf.png", info=info))
    if s.strehl is not None:
        written.append(plots.plot_strehl(s, out / "strehl.png", info=info))
    if s.forces is not None:
        written.append(plots.plot_forces(s, out / "force_histogram.png", log_counts=log_counts, force_limit_n=limit,
                                         info=info))
    if psf is None and path is not None and config is not None and args is not None:
        psf = run_psf(path, s, config, args, info)
    if psf is not None:
        written.append(plots.plot_psfs({label: psf}, out / "psf.png", infos=[info]))
    print("\nplots: " + ", ".join(str(p) for p in written))


def run_psf(path: str, s, config, args: argparse.Namespace, info):
    """The long-exposure PSF at the science wavelength from the recorded OPD maps, or None without them."""
    from soul_ao.bag.analysis import long_exposure_psf, residual_opd_frames

    ns = args.namespace.rstrip("/")
    got = residual_opd_frames(path, s.frames, turbulence_topic=f"{ns}/turbulence_opd", mirror_topic=f"{ns}/mirror_opd")
    if got is None:
        return None
    _, maps = got
    mask = _pupil_mask(config, maps)
    return long_exposure_psf(maps, mask, info.wavelength_nm if info else 1650.0)


def _pupil_mask(config, maps: np.ndarray) -> np.ndarray:
    """The configuration's pupil if it has the maps' shape, else where the maps are not all zero."""
    try:
        from soul_ao.system import make_pupil
        mask = make_pupil(config).mask
        if mask.shape == maps.shape[1:]:
            return mask
    except Exception:  # noqa: BLE001 - fall back on the data
        pass
    return np.any(maps != 0, axis=0)


def newest_bag(root: Path = Path("bags")) -> Path:
    """The most recently modified bag directory (one holding metadata.yaml or an .mcap) under ``root``."""
    from soul_ao.errors import BagError

    if not root.is_dir():
        raise BagError(f"no bag given and no {root}/ folder here ({Path.cwd()}): name a bag, e.g. "
                       "soul-ao analyze bags/soul_20250101_120000")
    bags = [d for d in root.iterdir() if d.is_dir() and ((d / "metadata.yaml").exists() or any(d.glob("*.mcap")))]
    if not bags:
        raise BagError(f"no bag under {root}/: record one with soul-ao up --record")
    return max(bags, key=lambda d: (d.stat().st_mtime, d.name))


def main(args: argparse.Namespace) -> int:
    bags = list(args.bags) or [str(newest_bag())]
    if not args.bags:
        print(f"(no bag given: the newest under bags/, {bags[0]})")
    status = 0
    for i, bag in enumerate(bags):
        if i:
            print("\n" + "=" * 100 + "\n")
        status = max(status, print_analysis(bag, args))
    return status
