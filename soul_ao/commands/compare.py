"""``soul-ao compare A B``: two recorded runs side by side (e.g. pure against leaky integrator).

Both runs are analysed over the frames they have in common (same seed: the same turbulence frame
for frame; runs of different lengths would mix turbulence with control), with a note saying so; runs
without a common frame are refused. Prints a table (SR, residual variance, force RMS and force power
of A and B, and B against A in percent) and the residual/POL variance per mode group; with
``--plots DIR`` writes PNGs like the paper's Figs. 5 to 7: ``fig5_6_modal.png`` (modal turbulence and
residual RMS against mode number for both runs), ``fig5_6_psf.png`` (long-exposure PSFs of both runs
at the science wavelength, when the OPD maps are recorded) and ``fig7_force_histogram.png``
(density histograms of the ASM forces, the power difference in percent, the force limit).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from soul_ao.commands.analyze import _group_label, add_bag_analysis_arguments, run_info, run_psf, summarize

HELP = "compare two bags over their common frames: SR, residual, force power difference; PNGs like the paper's Figs. 5-7"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag_a", help="reference bag (A)")
    parser.add_argument("bag_b", help="bag compared with A (B)")
    parser.add_argument("--labels", nargs=2, default=("A", "B"), metavar=("LABEL_A", "LABEL_B"),
                        help="names of the two runs in the table and plots")
    add_bag_analysis_arguments(parser)


def _restricted(args: argparse.Namespace, first: int, last: int) -> argparse.Namespace:
    out = argparse.Namespace(**vars(args))
    out.first_frame, out.last_frame = first, last
    return out


def main(args: argparse.Namespace) -> int:
    from soul_ao.bag import plots
    from soul_ao.bag.analysis import common_frame_range, compare
    from soul_ao.bag.events import read_parameter_timeline
    from soul_ao.errors import BagError

    la, lb = args.labels
    a, ac_a = summarize(args.bag_a, args)
    b, ac_b = summarize(args.bag_b, args)
    common = common_frame_range(a, b)
    if common is None:
        raise BagError(f"{args.bag_a} (frames {a.frames[0]}..{a.frames[-1]}) and {args.bag_b} (frames "
                       f"{b.frames[0]}..{b.frames[-1]}) have no frame in common: nothing to compare frame for frame")
    if (a.frames[0], a.frames[-1]) != common or (b.frames[0], b.frames[-1]) != common:
        print(f"note: {la} has frames {a.frames[0]}..{a.frames[-1]}, {lb} {b.frames[0]}..{b.frames[-1]}: both are "
              f"compared over their common frames {common[0]}..{common[1]} ({common[1] - common[0] + 1}), so that "
              "the same turbulence is corrected in both (with one seed)")
        sub = _restricted(args, *common)
        if (a.frames[0], a.frames[-1]) != common:
            a, ac_a = summarize(args.bag_a, sub)
        if (b.frames[0], b.frames[-1]) != common:
            b, ac_b = summarize(args.bag_b, sub)
    c = compare(a, b)
    info_a, where_a = run_info(args.bag_a, a, ac_a, read_parameter_timeline(args.bag_a), args)
    info_b, where_b = run_info(args.bag_b, b, ac_b, read_parameter_timeline(args.bag_b), args)
    print(f"{la}: {args.bag_a} ({a.frames.size} frames, {a.frames[0]}..{a.frames[-1]}): {info_a.describe()}\n"
          f"    ({where_a})")
    print(f"{lb}: {args.bag_b} ({b.frames.size} frames, {b.frames[0]}..{b.frames[-1]}): {info_b.describe()}\n"
          f"    ({where_b})\n")
    print(c.table(la, lb))
    if a.force_power is not None and b.force_power is not None:
        print(f"force power: {la} {a.force_power:.6g} N^2, {lb} {b.force_power:.6g} N^2, "
              f"difference {c.force_power_diff_percent:+.1f} % ({lb} vs {la}); power = mean over frames of the sum "
              "over actuators of force^2 (proportional to the voice coils' electric power)")
    print("\nper mode group (variance in nm^2):")
    print(f"  {'modes':>9}  {'res ' + la:>12}  {'res ' + lb:>12}  {'diff %':>8}  {'POL ' + la:>12}  {'POL ' + lb:>12}")
    for g in a.groups:
        ra, rb = float(a.residual_variance_nm2[g].sum()), float(b.residual_variance_nm2[g].sum())
        pa = "" if a.pol_rms_nm is None else f"{float((a.pol_rms_nm[g] ** 2).sum()):12.4g}"
        pb = "" if b.pol_rms_nm is None or g.stop > b.pol_rms_nm.size else f"{float((b.pol_rms_nm[g] ** 2).sum()):12.4g}"
        rbs = f"{rb:12.4g}" if g.stop <= b.residual_variance_nm2.size else ""
        diff = f"{(rb - ra) / ra * 100:+8.1f}" if ra > 0 and rbs else ""
        print(f"  {_group_label(g):>9}  {ra:12.4g}  {rbs:>12}  {diff:>8}  {pa:>12}  {pb:>12}")
    if args.plots:
        out = Path(args.plots)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise BagError(f"cannot create plot directory {out}: {err.strerror or err}") from err
        infos = {la: info_a, lb: info_b}
        written = [plots.plot_modal_rms({la: a, lb: b}, out / "fig5_6_modal.png", infos=infos)]
        psf_a, psf_b = run_psf(args.bag_a, a, ac_a.config, args, info_a), run_psf(args.bag_b, b, ac_b.config, args, info_b)
        if psf_a is not None and psf_b is not None:
            written.append(plots.plot_psfs({la: psf_a, lb: psf_b}, out / "fig5_6_psf.png", infos=[info_a, info_b]))
        if a.forces is not None and b.forces is not None:
            written.append(plots.plot_force_histogram(a, b, out / "fig7_force_histogram.png", label_a=la, label_b=lb,
                                                      log_counts=args.log_counts, force_limit_n=info_a.force_limit_n,
                                                      infos=[info_a, info_b]))
        print("\nplots: " + ", ".join(str(p) for p in written))
    return 0
