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
    with pytest.raises(BagError, match=r"bag .*bad: it is damaged: bad_0\.mcap: .*run `soul-ao bag repair .*bad`"):
        read_arrays(bag, "/soul/modal_measurement")
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed")
    with pytest.raises(BagError, match="metadata.yaml is not rosbag2 metadata: not valid YAML"):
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


# -- what a CLI user is told about a damaged bag (issue 8, item 15) --


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    from soul_ao.cli import main

    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def _frame_bag(path: Path) -> Path:
    with BagWriter(path, chunk_size=16_384) as w:
        w.add_topic("/soul/modal_measurement")
        rng = np.random.default_rng(1)
        for k in range(300):
            w.write("/soul/modal_measurement", encode_frame(k, rng.normal(size=672), ["modes"]), 10**18 + k * 1000)
    return path


def test_cli_messages_name_the_file_and_suggest_repair(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    no_meta = _frame_bag(tmp_path / "no_meta")
    (no_meta / "metadata.yaml").unlink()
    code, _, err = _cli(capsys, "bag", "info", str(no_meta))
    assert code == 2 and "Traceback" not in err
    assert f"bag {no_meta} has no metadata.yaml" in err and f"run `soul-ao bag repair {no_meta}`" in err
    assert "repair_bag(" not in err  # no Python call offered to a CLI user

    cut = _frame_bag(tmp_path / "cut")
    f = cut / "cut_0.mcap"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    code, out, err = _cli(capsys, "bag", "info", str(cut))
    assert code == 2 and "File end magic" not in out + err
    assert "cut_0.mcap" in out and "file ends inside a record" in out
    assert f"run `soul-ao bag repair {cut}`" in err
    with pytest.raises(BagError, match=r"cut_0\.mcap: file ends inside a record.*soul-ao bag repair"):
        read_arrays(cut, "/soul/modal_measurement")

    garbage = _frame_bag(tmp_path / "garbage")
    (garbage / "metadata.yaml").write_bytes(b"\xff\xfe\x00 not yaml")
    code, _, err = _cli(capsys, "bag", "info", str(garbage))
    assert code == 2 and "codec can't decode" not in err
    assert f"{garbage / 'metadata.yaml'} is not rosbag2 metadata: not UTF-8 text" in err
    assert f"run `soul-ao bag repair {garbage}`" in err

    code, _, err = _cli(capsys, "bag", "info", str(tmp_path / "absent"))
    assert code == 2 and f"bag directory {tmp_path / 'absent'} does not exist" in err


def test_bag_info_exits_nonzero_on_a_checksum_mismatch(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mcap.reader import make_reader

    bag = _frame_bag(tmp_path / "crc")
    f = bag / "crc_0.mcap"
    with open(f, "rb") as fh:
        ci = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[5]
    with open(f, "r+b") as fh:
        fh.seek(ci.chunk_start_offset + ci.chunk_length // 2)
        fh.write(b"\x00" * 100)
    code, out, err = _cli(capsys, "bag", "info", str(bag))
    assert code == 2
    assert "crc_0.mcap" in out and "checksum (CRC32) mismatch" in out and "frames " in out
    assert f"bag {bag} is damaged; run `soul-ao bag repair {bag}`" in err
    code, out, _ = _cli(capsys, "bag", "repair", str(bag))
    assert code == 0 and "lost" in out
    code, out, err = _cli(capsys, "bag", "info", str(bag))
    assert code == 0 and "damaged" not in out + err and "missing 6" in out
