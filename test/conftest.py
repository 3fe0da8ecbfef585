"""Shared fixtures: a calibration cache per test session, the default configuration, and the cleanup of
the Fast DDS shared-memory files that node processes killed by the tests leave in /dev/shm."""

from __future__ import annotations

import os
import signal
import time

import pytest

from shm_cleanup import ShmTracker
from skip_policy import (pytest_collectreport, pytest_runtest_logreport, pytest_sessionfinish,  # noqa: F401
                         pytest_terminal_summary)   # (hooks: a skip without an expected reason fails the run)
from soul_ao.config import load_config
from soul_ao.physics.calibration import CalibrationCache
from soul_ao.threads import limit_blas_threads

limit_blas_threads()      # as the loop processes run: one BLAS thread (bit-identical comparisons)
# The processes the tests start get SIGHUP's default action, as from a terminal: run under `nohup`,
# they would inherit SIGHUP ignored, and a node with SIGHUP ignored outlives its launcher on purpose
# (soul_ao.nodes.parent_watch), which the tests of a launcher's death would take for a failure.
# test_parent_watch.py starts its own nohup case.
signal.signal(signal.SIGHUP, signal.SIG_DFL)


@pytest.fixture(scope="session")
def cache(tmp_path_factory) -> CalibrationCache:
    """One calibration cache for the whole test session (first build is the slow part)."""
    return CalibrationCache(tmp_path_factory.mktemp("calibration-cache"))


@pytest.fixture(scope="session")
def default_config():
    return load_config()


@pytest.fixture(scope="session", autouse=True)
def fastdds_shm_tracker():
    """Watch the shm files that processes started by the tests hold; at the end remove what dead ones left.

    Only files seen held by a descendant of this pytest process are ever removed, and only once all
    their holders have died and no process holds their lock (see ``shm_cleanup``).
    """
    if not os.path.isdir("/dev/shm") or not os.path.isdir("/proc/self/fd"):
        yield None
        return
    tracker = ShmTracker().start()
    yield tracker
    tracker.stop()
    deadline = time.monotonic() + 5.0  # processes killed at the very end may still be exiting
    while True:
        tracker.clean()
        if not tracker.pending() or time.monotonic() > deadline:
            break
        time.sleep(0.2)


@pytest.fixture(autouse=True)
def _clean_fastdds_shm_after_test(fastdds_shm_tracker):
    """After each test, remove the shm files of the processes it started that have died (SIGKILL)."""
    yield
    if fastdds_shm_tracker is not None and fastdds_shm_tracker.pending():
        fastdds_shm_tracker.sample()
        fastdds_shm_tracker.clean()
