"""A pytest plugin: a skip the machine cannot explain fails the run.

A skip is a test that did not run, and it can hide a failure: were rclpy to fail to import, every
ROS graph test would skip and the run would pass. On a machine that installed ``requirements-dev.txt``
only what that install cannot bring may be missing: a program of the operating system, root, a
device. :data:`EXPECTED_SKIPS` lists those reasons, each with why it may happen; any other skip
turns the run's exit status to 1 (when it was 0, or 5: nothing ran) and is listed under "unexpected skips" at the end.
``SOUL_AO_EXPECTED_SKIPS`` (a regular expression) adds reasons on a machine that lacks more (say so
where its results are quoted). The README's test command runs pytest with ``-rs``, so that every
skip's reason is printed as well.
"""

from __future__ import annotations

import os
import re
from typing import Any

#: reason (regular expression, re.search) -> why a machine set up as the README says may lack it
EXPECTED_SKIPS = {
    r"Foxglove's JS client is not installed": "Node.js and `npm ci` are not part of the pip install",
    r"no `ip` command|network namespaces cannot be made here": "two network namespaces need iproute2 and root",
    r"launch_ros is not on PyPI": "launch and launch_ros are built from their sources (docs/launch.md), not pip-installed",
    r"no /dev/full": "the disk-full test needs the /dev/full device",
    r"no /dev/shm": "Fast DDS shared memory needs /dev/shm",
    r"not a git checkout": "a source tree without .git has no ignore rules to check",
    r"SCHED_FIFO is not permitted|may not use SCHED_FIFO": "real-time scheduling needs root, CAP_SYS_NICE or an rtprio limit",
    r"needs root and setpriv|unprivileged user (cannot import soul_ao|has an rtprio limit)":
        "the refusal test runs a child as an unprivileged user: root, setpriv and a venv it can read",
}

_skipped: list[tuple[str, str]] = []
_unexpected: list[tuple[str, str]] = []


def skip_reason(report: Any) -> str:
    """The reason of a skipped test or module, as ``-rs`` prints it."""
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2]).removeprefix("Skipped: ")
    return str(longrepr)


def expected(reason: str) -> bool:
    extra = os.environ.get("SOUL_AO_EXPECTED_SKIPS", "")
    return any(re.search(p, reason) for p in EXPECTED_SKIPS) or bool(extra and re.search(extra, reason))


def pytest_runtest_logreport(report: Any) -> None:
    if report.skipped and not hasattr(report, "wasxfail"):
        _skipped.append((report.nodeid, skip_reason(report)))


def pytest_collectreport(report: Any) -> None:
    if report.skipped:                                # a module-level skip (importorskip, pytestmark)
        _skipped.append((report.nodeid, skip_reason(report)))


def pytest_sessionfinish(session: Any, exitstatus: int) -> None:
    _unexpected[:] = [(test, reason) for test, reason in _skipped if not expected(reason)]
    if _unexpected and session.exitstatus in (0, 5):      # passed, or nothing ran (every module skipped)
        session.exitstatus = 1


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: Any) -> None:
    if not _unexpected:
        return
    terminalreporter.section("unexpected skips (the run fails: see test/skip_policy.py)", red=True)
    for test, reason in _unexpected:
        terminalreporter.line(f"{test}: {reason}")
