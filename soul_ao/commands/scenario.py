"""``soul-ao scenario NAME [--short] [-o DIR]``: run one of the paper's experiments, write its report.

``NAME`` is a file ``config/scenarios/NAME.yaml`` (see :mod:`soul_ao.scenarios`) run by the module
``soul_ao.scenarios.NAME``. ``--short`` applies the file's ``short:`` block (the CI version: fewer
frames or cases). The scenario writes its bags (``DIR/bags/``), PNGs and ``DIR/report.md``; the
report is printed too. Without NAME, or with an unknown one, the available scenarios are listed
(exit 0 without NAME, 2 for an unknown one).
"""

from __future__ import annotations

import argparse
import sys
from datetime import datetime
from pathlib import Path

HELP = "run one of the paper's experiments (config/scenarios/NAME.yaml): bags, PNGs and a report"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", nargs="?", help="scenario name (without NAME: list them)")
    parser.add_argument("--short", action="store_true", help="the short version (the file's short: block; CI)")
    parser.add_argument("-o", "--output", metavar="DIR",
                        help="output folder, new or empty (default scenarios/NAME_<YYYYmmdd_HHMMSS>)")


def main(args: argparse.Namespace) -> int:
    from soul_ao.errors import ConfigError
    from soul_ao.scenarios.spec import available, load_spec, runner
    from soul_ao.threads import limit_blas_threads

    names = available()
    width = max((len(name) for name in names), default=0)
    listing = "\n".join(f"  {name:<{width}}  {description}" for name, description in names.items())
    if args.name is None:
        print(f"scenarios (config/scenarios/*.yaml):\n{listing}")
        return 0
    if args.name not in names:
        print(f"soul-ao scenario: error: no scenario {args.name!r}; available:\n{listing}", file=sys.stderr)
        return 2
    spec = load_spec(args.name, short=args.short)
    run = runner(args.name)
    out = Path(args.output or Path("scenarios") / f"{args.name}_{datetime.now().strftime('%Y%m%d_%H%M%S')}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"output folder {out} exists and is not empty: give a new one (-o DIR)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"cannot create output folder {out}: {err.strerror or err}") from err
    limit_blas_threads()
    print(f"scenario {args.name}{' (short)' if args.short else ''}: {spec['description']}; output in {out}",
          file=sys.stderr)
    report = run(spec, out)
    (out / "report.md").write_text(report, encoding="utf-8")
    print(report)
    return 0
