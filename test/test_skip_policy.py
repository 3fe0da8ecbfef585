"""The skip policy of conftest: with SOUL_AO_ALLOWED_SKIPS set, a skip it does not name fails the run."""

from __future__ import annotations

import os
import subprocess
import sys


PROBE = '''
import pytest
def test_expected():
    pytest.skip("colcon not installed here")
def test_hidden():
    pytest.skip("something hidden")
'''


def run(tmp_path, allowed: str | None) -> subprocess.CompletedProcess:
    """pytest on a probe in ``tmp_path`` with this suite's conftest loaded as a plugin."""
    (tmp_path / "test_probe.py").write_text(PROBE)
    here = os.path.dirname(os.path.abspath(__file__))
    env = {k: v for k, v in os.environ.items() if k != "SOUL_AO_ALLOWED_SKIPS"}
    env["PYTHONPATH"] = os.pathsep.join([here, env.get("PYTHONPATH", "")])
    if allowed is not None:
        env["SOUL_AO_ALLOWED_SKIPS"] = allowed
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "conftest",
                           "--rootdir", str(tmp_path), "-c", os.devnull, str(tmp_path)], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)


def test_a_skip_not_allowed_fails_the_run_and_is_named(tmp_path):
    done = run(tmp_path, "colcon not installed")
    assert done.returncode == 1, done.stdout + done.stderr
    assert "1 skip(s) not allowed by SOUL_AO_ALLOWED_SKIPS: the run fails" in done.stdout
    assert "test_probe.py::test_hidden: Skipped: something hidden" in done.stdout
    assert "test_expected" not in done.stdout.split("the run fails")[1].split("short test summary")[0]


def test_skips_allowed_or_no_policy_pass(tmp_path):
    assert run(tmp_path, "colcon not installed,hidden").returncode == 0
    assert run(tmp_path, None).returncode == 0
