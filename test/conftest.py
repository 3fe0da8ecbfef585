"""Shared fixtures: a calibration cache per test session, the default configuration, and the cleanup of
the Fast DDS shared-memory files that node processes killed by the tests leave in /dev/shm."""

from __future__ import annotations

import os
import time

import pytest

from shm_cleanup import ShmTracker
from soul_ao.config import load_config
from soul_ao.physics.calibration import CalibrationCache
from soul_ao.threads import limit_blas_threads

limit_blas_threads()      # as the loop processes run: one BLAS thread (bit-identical comparisons)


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


#: Where every skip must be expected (CI with everything installed): the skip reasons allowed, as
#: comma-separated substrings (e.g. ``SOUL_AO_ALLOWED_SKIPS="no npm,colcon not installed"``; empty:
#: no skip allowed). Any other skip fails the run, so a skip cannot hide a failure there. Unset: skips
#: are only reported (``-rs``).
ALLOWED_SKIPS_ENV = "SOUL_AO_ALLOWED_SKIPS"


def unexpected_skips(reports, allowed: str | None) -> list[str]:
    """The skip reports (``nodeid: reason``) that no substring of ``allowed`` names (None: none are unexpected)."""
    if allowed is None:
        return []
    names = [a.strip() for a in allowed.split(",") if a.strip()]
    out = []
    for report in reports:
        reason = str(report.longrepr[2]) if isinstance(report.longrepr, tuple) else str(report.longrepr)
        if not any(name in reason for name in names):
            out.append(f"{report.nodeid}: {reason}")
    return out


@pytest.hookimpl(tryfirst=True)
def pytest_sessionfinish(session, exitstatus):
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter is not None else []
    session.config._soul_ao_unexpected_skips = unexpected_skips(skipped, os.environ.get(ALLOWED_SKIPS_ENV))
    if session.config._soul_ao_unexpected_skips and exitstatus == 0:
        session.exitstatus = 1


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    unexpected = getattr(config, "_soul_ao_unexpected_skips", [])
    if unexpected:
        terminalreporter.write_line(f"{len(unexpected)} skip(s) not allowed by {ALLOWED_SKIPS_ENV}: the run fails",
                                    red=True)
        for line in unexpected:
            terminalreporter.write_line(f"  {line}")
