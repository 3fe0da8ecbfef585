"""repair_bag: a writer killed mid-write loses at most its last chunk; a corrupt chunk is skipped and reported."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader, breakup_chunk
from rosbags.rosbag2 import Reader

from bag_validate import assert_doctor_clean
from soul_ao.bag.cdr import decode_frames, encode_frame
from soul_ao.bag.reader import read_arrays
from soul_ao.bag.repair import repair_bag
from soul_ao.bag.writer import BagWriter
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
    # what cannot be read is at most the chunk being written when it died (was `lost_bytes >= 0`: true of any report)
    assert report.files[0].complete is False and report.lost_bytes <= CHUNK + MSG_BYTES + 1024, str(report)

    with Reader(bag) as r:  # rosbags reads the repaired bag
        assert sum(c.msgcount for c in r.connections) == recovered
    assert_doctor_clean(bag)  # and pymcap-cli doctor finds no error in it
    series = read_arrays(bag, "/soul/actuator_forces")
    assert np.array_equal(series.frames, np.arange(recovered)) and series.missing_frames.size == 0
    assert np.array_equal(series.data[:, 0], np.arange(recovered, dtype=np.float32))


def test_repair_of_complete_bag_changes_nothing(tmp_path: Path) -> None:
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


# -- a corrupt chunk in the middle, an unreadable record header, the recorder's report (issue 8: 11-13) --

TOPICS = {"/soul/modal_measurement": 672, "/soul/strehl": 1}
N_FRAMES = 1500
REPORT = {"soul_ao.recorder.report": "- topic: /soul/strehl\n  messages: 1500\n"}


def _make_bag(bag: Path, compression: str = "none") -> dict[str, int]:
    """Two frame topics and a String topic, interleaved; returns messages written per topic."""
    rng = np.random.default_rng(3)
    with BagWriter(bag, chunk_size=65_536, compression=compression, custom_data=REPORT) as w:
        for topic in TOPICS:
            w.add_topic(topic)
        w.add_topic("/loop_events", "std_msgs/msg/String")
        for k in range(N_FRAMES):
            t = 10**18 + k * 1_000_000
            for j, (topic, n) in enumerate(TOPICS.items()):
                w.write(topic, encode_frame(k, rng.normal(size=n).astype(np.float32), ["v"]), t + j)
            if k % 100 == 0:
                w.write("/loop_events", b"\x00\x01\x00\x00" + struct.pack("<I", 4) + b"abc\x00", t + 5)
        return w.message_counts


def _chunk_contents(mcap_file: Path, index: int) -> tuple[int, int, dict[str, list[int | None]]]:
    """(offset, length, {topic: frames}) of chunk ``index`` of an intact file, read with mcap's reader."""
    with open(mcap_file, "rb") as f:
        summary = make_reader(f).get_summary()
        ci = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[index]
        f.seek(ci.chunk_start_offset)
        chunk = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True).records))
    held: dict[str, list[int | None]] = {}
    for rec in breakup_chunk(chunk):
        if hasattr(rec, "channel_id") and hasattr(rec, "data"):
            topic = summary.channels[rec.channel_id].topic
            frame = decode_frames(rec.data).frame if topic in TOPICS else None
            held.setdefault(topic, []).append(frame)
    return ci.chunk_start_offset, ci.chunk_length, held


def _overwrite_middle(mcap_file: Path, offset: int, length: int, fill: bytes = b"\x00" * 4096) -> None:
    """Overwrite the middle of the record at ``offset`` (``length`` bytes) with ``fill``: its opcode
    and length stay readable."""
    with open(mcap_file, "r+b") as f:
        f.seek(offset + length // 2)
        f.write(fill)


def _rosbags_counts(bag: Path) -> dict[str, int]:
    with Reader(bag) as r:
        counts: dict[str, int] = {}
        for conn, _, _ in r.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
        return counts


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_corrupt_chunk_in_the_middle_is_skipped_and_reported(tmp_path: Path, compression: str) -> None:
    bag = tmp_path / "mid"
    written = _make_bag(bag, compression)
    f0 = bag / "mid_0.mcap"
    with open(f0, "rb") as f:
        n_chunks = len(make_reader(f).get_summary().chunk_indexes)
    assert n_chunks >= 10
    offset, length, held = _chunk_contents(f0, n_chunks // 2)
    with open(f0, "r+b") as f:  # 4 kB of garbage inside the chunk's records: its length stays readable
        f.seek(offset + min(length // 2, length - 4096 - 1))
        f.write(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    (bag / "metadata.yaml").unlink()

    report = repair_bag(bag)
    lost = {t: len(v) for t, v in held.items()}
    assert report.messages_per_topic == {t: written[t] - lost.get(t, 0) for t in written}, str(report)
    (fr,) = report.files
    assert not fr.complete and len(fr.lost) == 1 and report.backups
    block = fr.lost[0]
    assert block.offset == offset and block.length == length and "corrupt chunk" in block.reason
    assert block.messages_per_topic == lost
    for topic in TOPICS:  # the frame range of the lost chunk, per topic
        frames = [k for k in held[topic] if k is not None]
        assert block.frames[topic] == [(min(frames), max(frames))], (topic, block.frames)
        assert f"frames {min(frames)}..{max(frames)}" in str(report)
    # independent readers: rosbags reads every kept message, mcap's summary agrees, doctor is clean
    assert _rosbags_counts(bag) == report.messages_per_topic
    assert_doctor_clean(bag)
    series = read_arrays(bag, "/soul/strehl")
    assert series.missing_frames.tolist() == sorted(held["/soul/strehl"])


def test_unreadable_record_header_is_skipped_by_resync(tmp_path: Path) -> None:
    """Garbage over a chunk's opcode and length (and a killed writer's missing tail): later chunks are found."""
    bag = tmp_path / "hdr"
    written = _make_bag(bag)
    f0 = bag / "hdr_0.mcap"
    with open(f0, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    offset, length, held = _chunk_contents(f0, 4)
    _, _, last_held = _chunk_contents(f0, len(chunks) - 1)
    data = bytearray(f0.read_bytes()[: chunks[-1].chunk_start_offset + 100])  # cut inside the last chunk
    data[offset - 20 : offset + 1000] = b"\xff" * 1020  # the tail of the previous indexes, this chunk's head
    f0.write_bytes(bytes(data))
    (bag / "metadata.yaml").unlink()

    report = repair_bag(bag)
    (fr,) = report.files
    assert [b.at_end for b in fr.lost] == [False, True], str(report)
    assert "unreadable record header" in fr.lost[0].reason
    for topic in TOPICS:
        frames = [k for k in held[topic] if k is not None]
        # what the skipped region held: this chunk's frames (the resync lands on the next chunk)
        assert fr.lost[0].frames[topic] == [(min(frames), max(frames))], str(report)
        assert report.messages_per_topic[topic] == written[topic] - len(held[topic]) - len(last_held[topic])
    assert _rosbags_counts(bag) == report.messages_per_topic
    assert_doctor_clean(bag)


def test_repair_keeps_the_recorders_report(tmp_path: Path) -> None:
    """custom_data comes back from the rosbag2 metadata record when metadata.yaml is gone (item 13)."""
    bag = tmp_path / "rep"
    _make_bag(bag)
    (bag / "metadata.yaml").unlink()
    f0 = bag / "rep_0.mcap"
    _overwrite_middle(f0, *_chunk_contents(f0, 3)[:2])
    report = repair_bag(bag)
    assert report.custom_data == REPORT
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["custom_data"] == REPORT
    with open(f0, "rb") as f:  # the repaired file's own rosbag2 record holds it too (mcap's reader)
        (record,) = [m for m in make_reader(f).iter_metadata() if m.name == "rosbag2"]
    inner = yaml.safe_load(record.metadata["serialized_metadata"])["custom_data"]
    assert inner == REPORT
    with Reader(bag) as r:  # rosbags reads the rebuilt metadata.yaml
        assert r.message_count == report.message_count


PEAK_RSS = textwrap.dedent(
    """
    import resource, sys
    import numpy, yaml, mcap, rosbags.rosbag2  # noqa: F401  (what a repair imports anyway)
    from soul_ao.bag.repair import repair_bag
    if sys.argv[1] == 'repair':
        print(repair_bag(sys.argv[2]).message_count, file=sys.stderr)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # kB on Linux
    """
)


def test_repair_memory_stays_bounded(tmp_path: Path) -> None:
    """Repair streams (item 16): a 60 MB killed bag adds far less than 60 MB to the process's peak RSS."""
    bag = tmp_path / "big"
    rng = np.random.default_rng(5)
    msgs = [encode_frame(k, rng.normal(size=N_FLOATS).astype(np.float32), ["actuators"]) for k in range(64)]
    with BagWriter(bag) as w:
        w.add_topic("/soul/actuator_forces")
        for k in range(22_000):
            w.write("/soul/actuator_forces", msgs[k % 64], 10**18 + k * 1000)
    f0 = bag / "big_0.mcap"
    size = f0.stat().st_size
    assert size > 55e6
    os.truncate(f0, size - 200_000)  # as a killed writer leaves it: no summary, no footer
    (bag / "metadata.yaml").unlink()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    peak = {}
    for mode in ("import", "repair"):
        out = subprocess.run([sys.executable, "-c", PEAK_RSS, mode, str(bag)], capture_output=True, text=True,
                             env=env, timeout=300, check=True)
        peak[mode] = int(out.stdout.split()[-1]) * 1024
    grown = peak["repair"] - peak["import"]
    assert grown < 25e6, f"repair of a {size / 1e6:.0f} MB bag grew peak RSS by {grown / 1e6:.0f} MB"
    with Reader(bag) as r:
        assert 21_500 < r.message_count < 22_000


def test_channels_of_a_lost_first_chunk_come_from_the_summary(tmp_path: Path) -> None:
    """The first chunk holds the schema and channel records: when it is corrupt, the summary's copies serve."""
    bag = tmp_path / "first"
    written = _make_bag(bag)
    f0 = bag / "first_0.mcap"
    offset, length, held = _chunk_contents(f0, 0)
    _overwrite_middle(f0, offset, length)
    report = repair_bag(bag)
    assert report.messages_per_topic == {t: written[t] - len(held[t]) for t in written}, str(report)
    assert report.files[0].orphan_messages == 0
    assert _rosbags_counts(bag) == report.messages_per_topic
    assert_doctor_clean(bag)


def test_lost_frames_of_telemetry_batches(tmp_path: Path) -> None:
    """A batch message holds frames k..k+n-1: the lost frame range counts every frame of the lost batches."""
    from soul_ao.frame_messages import encode_cdr

    bag = tmp_path / "batch"
    rng = np.random.default_rng(2)
    with BagWriter(bag, chunk_size=32_768) as w:
        w.add_topic("/soul/modal_measurement")
        for b in range(400):  # batches of 10 frames of 64 modes
            data = encode_cdr(10 * b, rng.normal(size=(10, 64)).astype(np.float32), ["modes"], batch=True)
            w.write("/soul/modal_measurement", data, 10**18 + b * 10_000_000)
    f0 = bag / "batch_0.mcap"
    with open(f0, "rb") as f:
        n_chunks = len(make_reader(f).get_summary().chunk_indexes)
    offset, length, _ = _chunk_contents(f0, n_chunks // 2)
    with open(f0, "rb") as f:
        f.seek(offset)
        chunk = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True).records))
    lost_frames = sorted(k for rec in breakup_chunk(chunk) if hasattr(rec, "data") and hasattr(rec, "channel_id")
                         for k in range(decode_frames(rec.data).frame,
                                        decode_frames(rec.data).frame + decode_frames(rec.data).array.shape[0]))
    _overwrite_middle(f0, offset, length, b"\xaa" * 4096)
    report = repair_bag(bag)
    (block,) = report.files[0].lost
    assert block.frames["/soul/modal_measurement"] == [(lost_frames[0], lost_frames[-1])], str(report)
    assert len(lost_frames) == 10 * block.messages_per_topic["/soul/modal_measurement"]
    series = read_arrays(bag, "/soul/modal_measurement")
    assert series.missing_frames.tolist() == lost_frames
    assert_doctor_clean(bag)


def test_the_damaged_file_is_kept_byte_for_byte_and_a_second_repair_changes_nothing(tmp_path: Path) -> None:
    """``<file>.damaged`` holds the original bytes (the evidence of what went wrong); repairing the
    repaired bag again finds it complete, rewrites nothing and keeps that backup as it was."""
    bag = tmp_path / "twice"
    written = _make_bag(bag)
    f0 = bag / "twice_0.mcap"
    offset, length, held = _chunk_contents(f0, 5)
    _overwrite_middle(f0, offset, length)
    damaged_bytes = f0.read_bytes()
    first = repair_bag(bag)
    assert first.backups == [bag / "twice_0.mcap.damaged"]
    assert first.backups[0].read_bytes() == damaged_bytes
    assert first.messages_per_topic == {t: written[t] - len(held.get(t, [])) for t in written}, str(first)
    repaired_bytes, metadata = f0.read_bytes(), (bag / "metadata.yaml").read_text()

    second = repair_bag(bag)
    assert second.files[0].complete and not second.backups and not second.files[0].lost, str(second)
    assert second.messages_per_topic == first.messages_per_topic
    assert f0.read_bytes() == repaired_bytes and first.backups[0].read_bytes() == damaged_bytes
    assert yaml.safe_load((bag / "metadata.yaml").read_text()) == yaml.safe_load(metadata)
    assert _rosbags_counts(bag) == first.messages_per_topic
    assert_doctor_clean(bag)


def test_a_damaged_middle_file_of_a_split_bag_is_repaired_and_the_others_are_left_alone(tmp_path: Path) -> None:
    """Split by size into several files: a corrupt chunk in the middle one is skipped and reported
    with its frames; the files before and after are complete, untouched, and every frame they
    hold reads back."""
    bag = tmp_path / "split"
    rng = np.random.default_rng(4)
    with BagWriter(bag, chunk_size=32_768, max_bag_size_bytes=400_000) as w:
        w.add_topic("/soul/modal_measurement")
        for k in range(N_FRAMES):
            w.write("/soul/modal_measurement", encode_frame(k, rng.normal(size=N_FLOATS).astype(np.float32), ["v"]),
                    10**18 + k * 1_000_000)
    files = sorted(bag.glob("*.mcap"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    assert len(files) >= 3, files
    middle = files[len(files) // 2]
    with open(middle, "rb") as f:
        n_chunks = len(make_reader(f).get_summary().chunk_indexes)
    offset, length, held = _chunk_contents(middle, n_chunks // 2)
    lost = sorted(held["/soul/modal_measurement"])
    _overwrite_middle(middle, offset, length)
    others = {p: p.read_bytes() for p in files if p != middle}

    report = repair_bag(bag)
    assert report.backups == [middle.with_name(middle.name + ".damaged")]
    assert [fr.complete for fr in report.files] == [p != middle for p in files], str(report)
    assert all(p.read_bytes() == data for p, data in others.items())
    (block,) = [b for fr in report.files for b in fr.lost]
    assert block.frames["/soul/modal_measurement"] == [(lost[0], lost[-1])], str(report)
    assert report.messages_per_topic["/soul/modal_measurement"] == N_FRAMES - len(lost)
    series = read_arrays(bag, "/soul/modal_measurement")
    assert series.missing_frames.tolist() == lost
    assert series.frames[0] == 0 and series.frames[-1] == N_FRAMES - 1
    assert _rosbags_counts(bag)["/soul/modal_measurement"] == N_FRAMES - len(lost)
    assert_doctor_clean(bag)
