"""Reader errors name the bag or topic; frame gaps and duplicates are reported."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from soul_ao.bag.cdr import encode_frame
from soul_ao.bag.reader import open_bag, read_arrays
from soul_ao.bag.writer import BagWriter
from soul_ao.errors import BagError


def _bag(path: Path, frames: list[int]) -> Path:
    with BagWriter(path) as w:
        w.add_topic("/soul/modal_measurement")
        w.add_topic("/soul/modal_command")
        for i, k in enumerate(frames):
            w.write("/soul/modal_measurement", encode_frame(k, np.full(4, k), ["modes"]), 10**18 + i)
    return path


def test_missing_bag(tmp_path: Path) -> None:
    with pytest.raises(BagError, match=f"{tmp_path / 'nope'} does not exist"):
        open_bag(tmp_path / "nope")


def test_corrupt_bag(tmp_path: Path) -> None:
    bag = _bag(tmp_path / "bad", [0, 1, 2])
    f = bag / "bad_0.mcap"
    f.write_bytes(f.read_bytes()[:-40])  # footer and magic gone
    with pytest.raises(BagError, match="cannot open bag .*bad"):
        read_arrays(bag, "/soul/modal_measurement")
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed")
    with pytest.raises(BagError, match="metadata.yaml|YAML"):
        open_bag(bag)


def test_missing_topic_lists_available(tmp_path: Path) -> None:
    bag = _bag(tmp_path / "b", [0, 1])
    with pytest.raises(BagError, match=r"no topic /soul/strehl; available topics: \['/soul/modal_command', '/soul/modal_measurement'\]"):
        read_arrays(bag, "/soul/strehl")


def test_gaps_and_duplicates_reported(tmp_path: Path) -> None:
    bag = _bag(tmp_path / "gaps", [3, 0, 1, 5, 5, 2, 8])
    s = read_arrays(bag, "/soul/modal_measurement")
    assert s.frames.tolist() == [0, 1, 2, 3, 5, 8]
    assert s.missing_frames.tolist() == [4, 6, 7]
    assert s.duplicate_frames.tolist() == [5]
    assert s.has_gaps and np.array_equal(s.data[:, 0], s.frames.astype(np.float32))
    empty = read_arrays(bag, "/soul/modal_command")
    assert len(empty) == 0
