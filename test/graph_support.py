"""What the ROS graph tests share: a ROS domain of its own for each graph of a run, and a calibration
cache of their own that the node processes find."""

from __future__ import annotations

import contextlib
import itertools
import os
import subprocess
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pytest

from soul_ao.config import load_config
from soul_ao.loop import LockstepLoop
from soul_ao.nodes.ros_env import unique_domain_id
from soul_ao.system import SoulSystem

#: This test run's own namespace. ROS domains are few (101 here, chosen from the pid), so a graph of
#: a concurrent run (another pytest process) can land in the same one; in the same namespace too, the
#: lock-step nodes take each other's frames. Seen: a `soul-ao up` test whose WFS, controller and ASM
#: took another run's frames ("max_frames=300 reached after frame 18437": stopped at once) and whose
#: turbulence source then waited for its loop forever.
NAMESPACE = f"/t{os.getpid()}"

#: Offsets of the domains handed out in this process: one counter for every module, so two graphs
#: of one test run never share a domain (up to 101 of them); other runs differ by their pid.
_domain_offsets = itertools.count(200)


def domain() -> int:
    """A ROS_DOMAIN_ID (1..101) that no earlier call of this test run has returned."""
    return unique_domain_id(next(_domain_offsets))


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


def calibration_fixture(name: str, overrides: Sequence[str]):
    """A module-scoped ``cache_env`` fixture: :func:`calibration_cache` of ``overrides`` in a
    temporary folder named ``name``."""

    @pytest.fixture(scope="module")
    def cache_env(tmp_path_factory):
        with calibration_cache(tmp_path_factory.mktemp(name), overrides) as env:
            yield env

    return cache_env


def lockstep_reference(overrides: Sequence[str], n_frames: int) -> dict[str, np.ndarray]:
    """What the lock-step graph's nodes must publish for ``n_frames`` frames of ``overrides``: the
    in-process loop's arrays per topic (``actuator_positions`` with the ASM's initial frames first)."""
    loop = LockstepLoop(SoulSystem.build(load_config(None, list(overrides))))
    results = [loop.step() for _ in range(n_frames)]
    return {
        "turbulence_modes": np.stack([r.turbulence.modes_nm for r in results]),
        "slopes": np.stack([r.wfs.slopes for r in results]),
        "modal_command": np.stack([r.controller.modal_command_nm for r in results]),
        "actuator_commands": np.stack([r.controller.commands_nm for r in results]),
        "actuator_positions": np.stack([m.positions_nm for m in loop.asm.initial()]
                                       + [r.applied.positions_nm for r in results]),
        "residual_modes": np.stack([r.wfs.residual_modes_nm for r in results]),
        "strehl": np.stack([[np.float32(r.wfs.strehl), np.float32(r.wfs.residual_rms_nm)] for r in results]),
    }


@contextlib.contextmanager
def busy_processes(n: int) -> Iterator[None]:
    """``n`` CPU-bound processes (normal priority) beside a run (what a shared machine does to it), killed after."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait(10)


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (``/proc/<pid>/stat``)."""
    with open(f"/proc/{pid}/stat") as handle:
        fields = handle.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
