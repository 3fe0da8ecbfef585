"""Independent validation of MCAP files for the bag tests: ``pymcap-cli doctor`` (jsonl output)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path


def _doctor_command() -> list[str]:
    exe = Path(sys.executable).with_name("pymcap-cli")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("pymcap-cli")
    if found is None:
        raise RuntimeError("pymcap-cli is not installed (pip install -r requirements-dev.txt)")
    return [found]


def doctor(path: str | os.PathLike[str]) -> tuple[dict, list[dict]]:
    """Run ``pymcap-cli doctor`` on one MCAP file; return (summary, error findings)."""
    out = subprocess.run([*_doctor_command(), "doctor", "--format", "jsonl", str(path)],
                         capture_output=True, text=True, timeout=300)
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    summaries = [r for r in rows if r.get("type") == "summary"]
    assert summaries, f"doctor printed no summary for {path}: rc {out.returncode}\n{out.stdout}\n{out.stderr}"
    errors = [r for r in rows if r.get("type") == "finding" and r.get("severity") == "error"]
    return summaries[-1], errors


def assert_doctor_clean(bag: str | os.PathLike[str]) -> int:
    """Every ``*.mcap`` of bag directory ``bag`` passes doctor with 0 errors; return the files checked."""
    files = sorted(Path(bag).glob("*.mcap"))
    assert files, f"no .mcap file in {bag}"
    for f in files:
        summary, errors = doctor(f)
        assert summary["errors"] == 0 and not errors, f"doctor: {f}: {errors}"
        assert summary["complete"], f"doctor: {f} is not complete: {summary}"
    return len(files)
