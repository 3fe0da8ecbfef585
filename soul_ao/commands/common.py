"""Helpers shared by the verbs: configuration arguments, a progress bar."""

from __future__ import annotations

import argparse
import sys
import time

from soul_ao.config import SoulConfig, load_config


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="YAML file of keys to change over the built-in default (config/soul.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one key, e.g. --set atmosphere.seeing_arcsec=1.0 (repeatable)")


def config_from_args(args: argparse.Namespace) -> SoulConfig:
    return load_config(args.config, args.overrides)


class ProgressBar:
    """A one-line progress bar on stderr, redrawn at most 10 times a second."""

    def __init__(self, stream=sys.stderr, width: int = 40) -> None:
        self.stream, self.width, self.start, self.last = stream, width, time.perf_counter(), 0.0

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if done < total and now - self.last < 0.1:
            return
        self.last = now
        filled = int(self.width * done / total)
        rate = done / max(now - self.start, 1e-9)
        self.stream.write(f"\r[{'#' * filled}{'.' * (self.width - filled)}] {done}/{total} frames, {rate:.0f}/s")
        if done == total:
            self.stream.write("\n")
        self.stream.flush()
