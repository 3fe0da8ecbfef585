"""What the ROS graph tests share: a calibration cache of their own that the node processes find."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

from soul_ao.config import load_config
from soul_ao.system import SoulSystem


@contextlib.contextmanager
def calibration_cache(directory: Path, overrides: Sequence[str]) -> Iterator[dict[str, str]]:
    """Point ``SOUL_AO_CACHE`` at ``directory`` (children inherit it), build the calibration of
    ``overrides`` there once so that the nodes start fast, and yield the environment to give them."""
    old = os.environ.get("SOUL_AO_CACHE")
    os.environ["SOUL_AO_CACHE"] = str(directory)
    try:
        SoulSystem.build(load_config(None, list(overrides)))
        yield {"SOUL_AO_CACHE": str(directory)}
    finally:
        if old is None:
            os.environ.pop("SOUL_AO_CACHE", None)
        else:
            os.environ["SOUL_AO_CACHE"] = old
