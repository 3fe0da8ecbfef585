"""``soul-ao analyze BAG``: the AO figures of one recorded run (rosbags only, no ROS needed).

Prints, from the frame-aligned topics of ``<ns>`` (default ``/soul``): the residual variance per mode
group (SOUL's 30/70/100/300), the residual PSD summary (median and peak frequency), the POL
turbulence per group (residual + delayed modal command), the measured rejection |RTF|^2 beside the
theory for the (g, f) in use (from ``loop_events`` / ``/parameter_events`` if recorded, else from the
configuration given with ``--config``/``--set``/``--profile``), the SR over time and its long-exposure
value, the ASM force histogram and power, the parameter-change timeline and the frame gaps.
``--plots DIR`` writes PNGs (modal RMS, PSD, RTF, SR, forces).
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="bag directory")
    add_bag_analysis_arguments(parser)
    parser.add_argument("--profile", help="gain profile for the theory when none is recorded "
                                          "(default: configuration's controller.profile)")


BAND_NM = {"H": 1650.0, "J": 1250.0, "FeII": 1644.0}


def summarize(path: str, args: argparse.Namespace):
    """(summary, config) of the bag at ``path`` with the options of ``args``."""
    from soul_ao.bag.analysis import TopicNames, summarize_bag

    config = config_from_args(args)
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
    wavelength = args.wavelength or BAND_NM.get(config.science.band, 1650.0)
    summary = summarize_bag(path, frame_rate_hz=rate, delay_frames=delay, topics=topics, wavelength_nm=wavelength,
                            nperseg=args.nperseg, first_frame=args.first_frame, last_frame=args.last_frame,
                            longest_run=True)
    return summary, config


def config_gains(config, profile: str | None, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-mode (g, f) of the configuration's controller (or ``profile``), as SoulSystem builds them."""
    from soul_ao.physics.controller import make_profile

    name = profile or config.controller.profile
    if name == "soul_groups":
        return make_profile(name, n)
    return make_profile(name, n, gain=config.controller.gain)


def _group_label(g: slice) -> str:
    return f"{g.start + 1}-{g.stop}"


def print_analysis(path: str, args: argparse.Namespace) -> int:
    from soul_ao.bag.analysis import median_frequency_hz, rejection_crossover_hz, theoretical_group_rtf2
    from soul_ao.bag.events import controller_state, read_parameter_timeline

    s, config = summarize(path, args)
    n_modes = s.residual_variance_nm2.size
    print(f"bag {path}: frames {s.frames[0]}..{s.frames[-1]} ({s.frames.size} used), frame rate {s.frame_rate_hz:g} Hz, "
          f"delay {s.delay_frames} frames, {n_modes} modes")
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
    timeline = read_parameter_timeline(path)
    theory = None
    if s.rtf2 is not None:
        g0, f0 = config_gains(config, args.__dict__.get("profile"), n_modes)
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
        print(f"long-exposure SR: {s.long_exposure_strehl:.4f}")
    # -- forces
    if s.forces is not None:
        counts, edges = np.histogram(s.forces.ravel(), bins=10)
        p = np.percentile(s.forces, [1, 50, 99])
        print(f"\nASM forces: power (mean sum of squares) {s.force_power:.6g} N^2, rms {np.sqrt(np.mean(s.forces ** 2)):.4g} N, "
              f"percentiles 1/50/99 %: {p[0]:.4g} / {p[1]:.4g} / {p[2]:.4g} N")
        peak = counts.max()
        for c, lo, hi in zip(counts, edges[:-1], edges[1:]):
            print(f"  {lo:+10.4g} .. {hi:+10.4g} N  {c:9d}  {'#' * int(round(40 * c / peak))}")
    # -- parameter timeline
    print(f"\nparameter changes: {len(timeline)}")
    t0 = timeline[0].time_ns if timeline else 0
    for c in timeline[:50]:
        fr = "" if c.frame is None else f"frame {c.frame}"
        print(f"  {(c.time_ns - t0) / 1e9:9.3f} s  {fr:>12}  {c.node}  {c.name} = {c.value_summary()}  [{c.source}]")
    if len(timeline) > 50:
        print(f"  ... {len(timeline) - 50} more")
    # -- gaps
    print("\nframe gaps:")
    for topic, missing in sorted(s.gaps.items()):
        if missing.size:
            print(f"  {topic}: {missing.size} missing frame(s), first {missing[:10].tolist()}")
        else:
            print(f"  {topic}: none")
    if args.plots:
        write_plots(s, theory, Path(args.plots))
    return 0


def write_plots(s, theory, out: Path) -> None:
    from soul_ao.bag import plots
    from soul_ao.errors import BagError

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise BagError(f"cannot create plot directory {out}: {err.strerror or err}") from err
    written = [plots.plot_modal_rms({"run": s}, out / "modal_rms.png"), plots.plot_psd(s, out / "residual_psd.png")]
    if s.rtf2 is not None:
        written.append(plots.plot_rtf(s, theory, out / "rtf.png"))
    if s.strehl is not None:
        written.append(plots.plot_strehl(s, out / "strehl.png"))
    if s.forces is not None:
        written.append(plots.plot_forces(s, out / "force_histogram.png"))
    print("\nplots: " + ", ".join(str(p) for p in written))


def main(args: argparse.Namespace) -> int:
    return print_analysis(args.bag, args)
