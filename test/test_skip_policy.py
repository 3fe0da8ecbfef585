"""test/skip_policy.py: a skip for a reason the machine cannot explain fails the run; an expected one does not."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def run_pytest(tmp_path: Path, body: str, **env: str) -> subprocess.CompletedProcess:
    (tmp_path / "test_probe.py").write_text("import pytest\n\n\n" + body)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "skip_policy", "-p", "no:cacheprovider",
                           str(tmp_path / "test_probe.py")], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(HERE), **env})


def test_an_unexplained_skip_fails_the_run_and_is_named(tmp_path):
    done = run_pytest(tmp_path, "def test_a():\n    pytest.importorskip('no_such_module_anywhere')\n\n\n"
                                "def test_b():\n    assert True\n")
    assert done.returncode == 1, done.stdout
    assert "unexpected skips" in done.stdout and "test_probe.py::test_a: could not import 'no_such_module_anywhere'" \
        in done.stdout, done.stdout


def test_a_module_skipped_at_import_fails_the_run_too(tmp_path):
    done = run_pytest(tmp_path, "pytest.importorskip('no_such_module_anywhere')\n\n\ndef test_a():\n    pass\n")
    assert done.returncode == 1 and "unexpected skips" in done.stdout, done.stdout


def test_an_expected_skip_and_an_allowed_one_pass(tmp_path):
    expected = "def test_a():\n    pytest.skip('no /dev/full')\n"
    assert run_pytest(tmp_path, expected).returncode == 0
    other = "def test_a():\n    pytest.skip('no GPU here')\n"
    assert run_pytest(tmp_path, other).returncode == 1
    assert run_pytest(tmp_path, other, SOUL_AO_EXPECTED_SKIPS="no GPU").returncode == 0


def test_a_failure_stays_a_failure(tmp_path):
    assert run_pytest(tmp_path, "def test_a():\n    assert False\n").returncode == 1
