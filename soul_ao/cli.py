"""``soul-ao``: the command line, one verb per module of :mod:`soul_ao.commands` over the library.

Each verb's ``main`` returns an exit code; errors of soul_ao are printed as one line naming the
problem (exit 2), never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Sequence

from soul_ao.errors import SoulAOError

#: verb -> module under soul_ao.commands, in the order ``--help`` lists them.
VERBS = {
    "sim": "sim",
    "calibrate": "calibrate",
    "up": "up",
    "param": "param",
    "record": "record",
    "play": "play",
    "bag": "bag",
    "analyze": "analyze",
    "compare": "compare",
    "scenario": "scenario",
    "optimize": "optimize",
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command-line parser; with ``only``, of that verb alone (its module the only one imported:
    ``soul-ao param`` then starts in ~0.1 s instead of importing every verb's dependencies)."""
    parser = argparse.ArgumentParser(prog="soul-ao", description="soul_ao: an emulator of SOUL, the LBT's AO system")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress (calibration, limits)")
    verbs = parser.add_subparsers(dest="verb", required=True)
    for verb, module_name in VERBS.items():
        if only is not None and verb != only:
            continue
        try:
            module = importlib.import_module(f"soul_ao.commands.{module_name}")
        except ModuleNotFoundError as err:
            if err.name != f"soul_ao.commands.{module_name}":
                raise
            continue                                   # a verb not built yet
        sub = verbs.add_parser(verb, help=module.HELP, description=module.HELP)
        module.add_arguments(sub)
        sub.set_defaults(func=module.main)
    return parser


def _verb_of(argv: Sequence[str]) -> str | None:
    """The verb of a command line when it is a known one (``-v`` may come before it), else None."""
    for arg in argv:
        if arg in ("-v", "--verbose"):
            continue
        return arg if arg in VERBS else None
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(_verb_of(argv)).parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except SoulAOError as err:
        print(f"soul-ao {args.verb}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"soul-ao {args.verb}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return _reader_gone()


#: Exit status of a program whose reader closed its output (``soul-ao bag info BAG | head``): 128 + SIGPIPE.
EXIT_PIPE_CLOSED = 141


def _reader_gone() -> int:
    """The reader of stdout left (``| head``): stop quietly, as a shell tool does. stdout now points at
    /dev/null, so that the interpreter's final flush of what is left has nowhere to fail."""
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return EXIT_PIPE_CLOSED


if __name__ == "__main__":
    sys.exit(main())
