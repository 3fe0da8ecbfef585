"""Every MCAP file the project writes passes pymcap-cli doctor with 0 errors (issue 8, item 12)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bag_validate import assert_doctor_clean, doctor
from soul_ao.bag.cdr import encode_frame
from soul_ao.bag.writer import BagWriter

T0 = 1_700_000_000_000_000_000


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_written_bags_pass_doctor(tmp_path: Path, compression: str) -> None:
    bag = tmp_path / "run"
    with BagWriter(bag, compression=compression, chunk_size=32_768, max_bag_size_bytes=400_000) as w:
        w.add_topic("/soul/modal_measurement")
        w.add_topic("/loop_events", "std_msgs/msg/String")
        rng = np.random.default_rng(0)
        for k in range(400):
            w.write("/soul/modal_measurement", encode_frame(k, rng.normal(size=672), ["modes"]), T0 + k * 1000)
    assert assert_doctor_clean(bag) >= 2  # split into several files, each checked


def test_empty_bag_passes_doctor(tmp_path: Path) -> None:
    bag = tmp_path / "empty"
    with BagWriter(bag) as w:
        w.add_topic("/soul/strehl")
    summary, errors = doctor(bag / "empty_0.mcap")
    assert summary["errors"] == 0 and not errors, errors
    with BagWriter(tmp_path / "bare"):  # not even a topic
        pass
    summary, errors = doctor(tmp_path / "bare" / "bare_0.mcap")
    assert summary["errors"] == 0 and not errors, errors
