"""``soul-ao optimize BAG [-o profile.yaml]``: per-mode gain and forgetting factor from a recording (Sec. 7.2).

From the bag's ``<ns>/modal_measurement`` and ``<ns>/modal_command`` (required) and, when recorded, the
emulator's true residual ``<ns>/residual_modes``, with the run's configuration (loop rate and delay
above all) as its controller node recorded it (``config_file``, ``overrides``) unless ``--config`` or
``--set`` is given: the modal turbulence, noise and aliasing PSDs
(:mod:`soul_ao.bag.disturbance`), then per mode the ``(g, f)`` that minimises the predicted residual
within the stability limit (:mod:`soul_ao.physics.optimizer`). Prints, per mode group, the
disturbance, the predicted residual of the recorded gains (beside the measured one when the true
residual is recorded) and of the optimised ones; fits the paper's three forms of f versus mode number
and prints the coefficients beside the paper's; writes the profile as a YAML file that the running
controller takes with ``soul-ao param set controller profile FILE``. The command is the front of
:mod:`soul_ao.bag.optimization`, which does all of this.
"""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path

from soul_ao.bag.optimization import OptimizeOptions, format_report, optimize_bag, write_profile
from soul_ao.commands.common import add_config_arguments
from soul_ao.errors import BagError
from soul_ao.physics.optimizer import DEFAULT_MAX_GAIN_FRACTION, DEFAULT_MIN_FORGETTING

HELP = "optimise per-mode gain and forgetting factor from a recorded bag; write a controller profile YAML"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", metavar="BAG", help="bag directory (modal_measurement and modal_command recorded)")
    parser.add_argument("-o", "--output", metavar="PROFILE",
                        help="profile YAML to write (default: <bag name>_optimized.yaml here)")
    add_config_arguments(parser)
    parser.add_argument("--namespace", default="/soul", help="topic namespace (default /soul)")
    parser.add_argument("--frame-rate", type=float, help="loop frame rate [Hz] (default: configuration)")
    parser.add_argument("--delay", type=int, help="loop delay [frames] (default: configuration)")
    parser.add_argument("--first-frame", type=int, help="use frames >= this one (default: after the start-up "
                                                        "transient, the slowest mode's settling)")
    parser.add_argument("--last-frame", type=int, help="use frames <= this one (default: the last frame the loop "
                                                       "was closed)")
    parser.add_argument("--nperseg", type=int, default=OptimizeOptions.nperseg,
                        help="Welch segment length [frames] (default 1024, shortened for short runs)")
    parser.add_argument("--aliasing-ratio", type=float,
                        help="aliasing PSD as this fraction of the turbulence PSD, per mode (instead of the "
                             "recorded true residual; default: from residual_modes if recorded, else 0)")
    parser.add_argument("--max-gain-fraction", type=float, default=DEFAULT_MAX_GAIN_FRACTION,
                        help=f"largest gain, as a fraction of the stability limit (default {DEFAULT_MAX_GAIN_FRACTION})")
    parser.add_argument("--min-forgetting", type=float, default=DEFAULT_MIN_FORGETTING,
                        help=f"smallest forgetting factor searched (default {DEFAULT_MIN_FORGETTING})")


def options_from_args(args: argparse.Namespace) -> OptimizeOptions:
    """The optimiser's options from the command's parsed arguments."""
    return OptimizeOptions(**{f.name: getattr(args, f.name) for f in fields(OptimizeOptions)})


def parse(argv: list[str]) -> OptimizeOptions:
    """The optimiser's options from a command line ``argv`` (without the verb), the command's defaults
    filled in: for callers in process (the ``optimize`` scenario's list of options)."""
    parser = argparse.ArgumentParser(prog="soul-ao optimize")
    add_arguments(parser)
    return options_from_args(parser.parse_args(argv))


def main(args: argparse.Namespace) -> int:
    from soul_ao.commands.analyze import check_rate

    if not Path(args.bag).exists():
        raise BagError(f"bag {args.bag}: no such file or directory")
    result = optimize_bag(options_from_args(args))
    check_rate(args.bag, result.frame_rate_hz)
    print(format_report(result))
    out = Path(args.output) if args.output else Path(f"{Path(args.bag).resolve().name}_optimized.yaml")
    write_profile(out, result)
    print(f"\nprofile written to {out}: apply it with soul-ao param set controller profile {out}")
    return 0
