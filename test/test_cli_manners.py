"""What a new user trips on at the command line: output piped into ``head``, the scenario list, where
run output goes (not into git)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from soul_ao.bag.cdr import encode_frame
from soul_ao.bag.writer import BagWriter
from soul_ao.cli import EXIT_PIPE_CLOSED, main as cli

REPO = Path(__file__).resolve().parents[1]


def test_output_into_a_closed_pipe_ends_quietly_without_a_traceback(tmp_path):
    """``soul-ao bag info BAG | head``: head leaves, the next write fails with EPIPE; it once ended in a
    BrokenPipeError traceback (twice: the interpreter's last flush failed too)."""
    bag = tmp_path / "bag"
    with BagWriter(bag) as w:
        for i in range(40):
            w.add_topic(f"/soul/topic_{i:02d}")
            w.write(f"/soul/topic_{i:02d}", encode_frame(0, np.zeros(3), ["values"]), 10**18 + i)
    reader_gone = subprocess.Popen([sys.executable, "-m", "soul_ao.cli", "bag", "info", str(bag)],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    reader_gone.stdout.close()                       # as `head` does once it has its lines
    _, err = reader_gone.communicate(timeout=180)
    assert b"Traceback" not in err and b"BrokenPipeError" not in err, err.decode()
    assert reader_gone.returncode == EXIT_PIPE_CLOSED
    done = subprocess.run([sys.executable, "-m", "soul_ao.cli", "bag", "info", str(bag)], capture_output=True,
                          text=True, timeout=180)
    assert done.returncode == 0 and "/soul/topic_39" in done.stdout      # read to the end, it is all there


def test_the_scenario_list_is_one_aligned_column_of_descriptions(capsys):
    from soul_ao.scenarios.spec import available

    assert cli(["scenario"]) == 0
    lines = capsys.readouterr().out.splitlines()[1:]
    names = available()
    assert [line.split()[0] for line in lines] == list(names)
    starts = {line.index(description) for line, description in zip(lines, names.values())}
    assert len(starts) == 1, lines              # night_disturbed pushed its description out of line


def test_run_output_is_ignored_by_git():
    """What ``soul-ao scenario`` and ``up --record`` write under the working directory stays out of git."""
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout: nothing to ignore")
    for path in ("scenarios/night_20261221_101010/report.md", "bags/soul_20261221_101010/metadata.yaml"):
        got = subprocess.run(["git", "check-ignore", "-q", path], cwd=REPO)
        assert got.returncode == 0, f"{path} is not ignored by .gitignore"
    assert subprocess.run(["git", "check-ignore", "-q", "config/scenarios/night.yaml"], cwd=REPO).returncode == 1
