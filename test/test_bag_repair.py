"""A writer killed with SIGKILL mid-write loses at most its last chunk; repair_bag makes the bag readable."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from soul_ao.bag.reader import read_arrays
from soul_ao.bag.repair import repair_bag
from soul_ao.errors import BagError

REPO = Path(__file__).resolve().parents[1]
N_FLOATS = 672
CHUNK = 16_384
MSG_BYTES = 4 + 4 + 4 + 12 + 4 + 4 + 4 + 4 * N_FLOATS + 8  # CDR of one frame, about 2.7 kB

CHILD = textwrap.dedent(
    """
    import sys, numpy as np
    from soul_ao.bag.writer import BagWriter
    from soul_ao.bag.cdr import encode_frame
    w = BagWriter(sys.argv[1], chunk_size={chunk}, compression=sys.argv[2])
    w.add_topic('/soul/actuator_forces')
    k = 0
    while True:
        w.write('/soul/actuator_forces', encode_frame(k, np.full({n}, k, np.float32), ['actuators']), 10**18 + k)
        k += 1
        print(k, flush=True)
    """
).format(chunk=CHUNK, n=N_FLOATS)


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_sigkill_then_repair(tmp_path: Path, compression: str) -> None:
    bag = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(bag), compression], stdout=subprocess.PIPE, text=True, env=env, cwd=REPO
    )
    assert proc.stdout is not None
    printed = 0
    for line in proc.stdout:
        printed = int(line)
        if printed >= 600:
            break
    proc.send_signal(signal.SIGKILL)
    rest = proc.stdout.read().split()
    proc.wait(timeout=10)
    if rest:
        printed = int(rest[-1])
    assert proc.returncode == -signal.SIGKILL
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(BagError, match="repair"):
        read_arrays(bag, "/soul/actuator_forces")

    report = repair_bag(bag)
    per_chunk = CHUNK // MSG_BYTES + 1
    recovered = report.messages_per_topic["/soul/actuator_forces"]
    # At most the chunk in memory (plus one message written but not yet printed) is lost.
    assert printed - per_chunk <= recovered <= printed + 1, (printed, recovered, str(report))
    assert report.files[0].complete is False and report.lost_bytes >= 0

    with Reader(bag) as r:  # rosbags reads the repaired bag
        assert sum(c.msgcount for c in r.connections) == recovered
    series = read_arrays(bag, "/soul/actuator_forces")
    assert np.array_equal(series.frames, np.arange(recovered)) and series.missing_frames.size == 0
    assert np.array_equal(series.data[:, 0], np.arange(recovered, dtype=np.float32))


def test_repair_of_complete_bag_changes_nothing(tmp_path: Path) -> None:
    from soul_ao.bag.cdr import encode_frame
    from soul_ao.bag.writer import BagWriter

    bag = tmp_path / "fine"
    with BagWriter(bag) as w:
        w.add_topic("/soul/strehl")
        for k in range(30):
            w.write("/soul/strehl", encode_frame(k, np.array([0.5]), ["sr"]), 10**18 + k)
    before = (bag / "fine_0.mcap").read_bytes()
    report = repair_bag(bag)
    assert report.files[0].complete and report.message_count == 30
    assert (bag / "fine_0.mcap").read_bytes() == before and not report.backups


def test_repair_refuses_non_mcap(tmp_path: Path) -> None:
    bag = tmp_path / "junk"
    bag.mkdir()
    (bag / "junk_0.mcap").write_bytes(b"this is not mcap at all")
    with pytest.raises(BagError, match="not an MCAP file"):
        repair_bag(bag)
    with pytest.raises(BagError, match="does not exist"):
        repair_bag(tmp_path / "nothing")
