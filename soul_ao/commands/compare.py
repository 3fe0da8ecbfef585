"""``soul-ao compare A B``: two recorded runs side by side (e.g. pure against leaky integrator).

Prints a table (SR, force RMS, force power difference and residual variance difference of B against
A, in percent, and the residual/POL variance per mode group) and with ``--plots DIR`` writes PNGs
like the paper's Figs. 5 to 7: modal turbulence (POL) and residual RMS against mode number for both
runs, and the force histograms with the power difference in percent.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from soul_ao.commands.analyze import _group_label, add_bag_analysis_arguments, summarize

HELP = "compare two bags: table of SR, residual and force power difference, PNGs like the paper's Figs. 5-7"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag_a", help="reference bag (A)")
    parser.add_argument("bag_b", help="bag compared with A (B)")
    parser.add_argument("--labels", nargs=2, default=("A", "B"), metavar=("LABEL_A", "LABEL_B"),
                        help="names of the two runs in the table and plots")
    add_bag_analysis_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from soul_ao.bag import plots
    from soul_ao.bag.analysis import compare
    from soul_ao.errors import BagError

    la, lb = args.labels
    a, _ = summarize(args.bag_a, args)
    b, _ = summarize(args.bag_b, args)
    c = compare(a, b)
    print(f"{la}: {args.bag_a} ({a.frames.size} frames)\n{lb}: {args.bag_b} ({b.frames.size} frames)\n")
    print(c.table(la, lb))
    if a.force_power is not None and b.force_power is not None:
        print(f"force power: {la} {a.force_power:.6g} N^2, {lb} {b.force_power:.6g} N^2, "
              f"difference {c.force_power_diff_percent:+.1f} % ({lb} vs {la})")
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
        written = [plots.plot_modal_rms({la: a, lb: b}, out / "modal_rms.png")]
        if a.forces is not None and b.forces is not None:
            written.append(plots.plot_force_histogram(a, b, out / "force_histogram.png", label_a=la, label_b=lb))
        print("\nplots: " + ", ".join(str(p) for p in written))
    return 0
