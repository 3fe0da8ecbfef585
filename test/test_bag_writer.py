"""BagWriter: bags as ros2 bag record -s mcap writes them, read back by rosbags and by mcap + mcap_ros2."""

from __future__ import annotations

import errno
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from soul_ao.bag import schemas, writer as writer_mod
from soul_ao.bag.cdr import decode_frame, encode_float32_multiarray, encode_frame
from soul_ao.bag.reader import open_bag, read_arrays
from soul_ao.bag.writer import BagWriter, qos_profile
from soul_ao.errors import BagError

FACTS_HASH = "RIHS01_0599f6f85b4bfca379873a0b4375a0aca022156bd2d7021275d116ed1fa8bfe0"
T0 = 1_700_000_000_000_000_000
RATE_NS = 588_000  # 1.7 kHz frame period


def _frames(n: int, width: int, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 50, (n, width)).astype(np.float32)


def _write_bag(path: Path, data: dict[str, np.ndarray], **kw) -> None:
    with BagWriter(path, **kw) as w:
        for topic in data:
            w.add_topic(topic, qos_profiles=[qos_profile(depth=1000)])
        n = len(next(iter(data.values())))
        for k in range(n):
            for j, (topic, arr) in enumerate(data.items()):
                t = T0 + k * RATE_NS + j
                w.write(topic, encode_frame(k, arr[k], ["modes"]), t, t - 1000)


def test_type_hash_from_msg_defs_matches_facts_and_rosbags() -> None:
    assert schemas.type_hash(schemas.FLOAT32_MULTI_ARRAY) == FACTS_HASH
    store = get_typestore(Stores.ROS2_KILTED)
    for t in (schemas.PARAMETER_EVENT, schemas.LOG, "std_msgs/msg/MultiArrayLayout", "builtin_interfaces/msg/Time"):
        assert schemas.type_hash(t) == store.hash_rihs01(t), t
        assert schemas.computed_type_hash(t, schemas.MSG_DEFS_DIR) == store.hash_rihs01(t), t


def test_schema_text_has_dependency_blocks() -> None:
    text = schemas.message_definition(schemas.FLOAT32_MULTI_ARRAY)
    sep = "\n" + "=" * 80 + "\n"
    blocks = text.split(sep)
    assert len(blocks) == 3
    assert "float32[]" in blocks[0] and "MultiArrayLayout" in blocks[0]
    assert blocks[1].startswith("MSG: std_msgs/MultiArrayLayout\n")
    assert blocks[2].startswith("MSG: std_msgs/MultiArrayDimension\n")
    pe = schemas.message_definition(schemas.PARAMETER_EVENT)
    for dep in ("builtin_interfaces/Time", "rcl_interfaces/Parameter", "rcl_interfaces/ParameterValue"):
        assert pe.count(f"MSG: {dep}\n") == 1, dep


def test_cdr_matches_rosbags_serializer_byte_for_byte() -> None:
    store = get_typestore(Stores.ROS2_KILTED)
    F = store.types["std_msgs/msg/Float32MultiArray"]
    L = store.types["std_msgs/msg/MultiArrayLayout"]
    D = store.types["std_msgs/msg/MultiArrayDimension"]
    arr = np.arange(12, dtype=np.float32).reshape(3, 4)
    ours = encode_frame(7, arr, ["rows", "columns"])
    msg = F(layout=L(dim=[D("frame=7", 1, 12), D("rows", 3, 12), D("columns", 4, 4)], data_offset=0), data=arr.ravel())
    assert ours == bytes(store.serialize_cdr(msg, "std_msgs/msg/Float32MultiArray"))
    empty = encode_float32_multiarray(np.array([1.5, 2.5]))
    assert empty == b"\x00\x01\x00\x00" + bytes(8) + b"\x02\x00\x00\x00" + np.array([1.5, 2.5], "<f4").tobytes()
    back = decode_frame(ours)
    assert back.frame == 7 and back.labels == ("rows", "columns") and np.array_equal(back.array, arr)


def test_round_trip_rosbags_and_mcap_ros2(tmp_path: Path) -> None:
    res, cmd = _frames(200, 672, 1), _frames(200, 500, 2)
    bag = tmp_path / "run"
    _write_bag(bag, {"/soul/modal_measurement": res, "/soul/modal_command": cmd})

    # rosbags: counts, hash and values through its own deserializer
    store = get_typestore(Stores.ROS2_KILTED)
    with Reader(bag) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        assert counts == {"/soul/modal_measurement": 200, "/soul/modal_command": 200}
        assert {c.digest for c in r.connections} == {FACTS_HASH}
        got = {}
        for conn, t, raw in r.messages():
            msg = store.deserialize_cdr(raw, conn.msgtype)
            got[(conn.topic, int(msg.layout.dim[0].label[6:]))] = (msg.data, t)
    assert np.array_equal(got[("/soul/modal_measurement", 123)][0], res[123])
    assert got[("/soul/modal_command", 5)][1] == T0 + 5 * RATE_NS + 1

    # mcap library with the ROS 2 decoder: profile, encodings, channel metadata, values
    with open(bag / "run_0.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {s.name for s in summary.schemas.values()} == {"std_msgs/msg/Float32MultiArray"}
        for ch in summary.channels.values():
            assert ch.message_encoding == "cdr"
            assert ch.metadata["topic_type_hash"] == FACTS_HASH
            assert yaml.safe_load(ch.metadata["offered_qos_profiles"])[0]["depth"] == 1000
        md = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
        assert len(md) == 1 and "serialized_metadata" in md[0].metadata
        n = 0
        for _, ch, m, dec in reader.iter_decoded_messages(topics=["/soul/modal_command"]):
            k = int(dec.layout.dim[0].label[6:])
            assert np.array_equal(np.asarray(dec.data, np.float32), cmd[k])
            assert m.publish_time == m.log_time - 1000
            n += 1
        assert n == 200

    series = read_arrays(bag, "/soul/modal_measurement")
    assert series.data.shape == (200, 672) and np.array_equal(series.data, res)
    assert series.labels == ("modes",) and series.missing_frames.size == 0


def test_metadata_yaml_fields(tmp_path: Path) -> None:
    bag = tmp_path / "meta"
    _write_bag(bag, {"/soul/modal_measurement": _frames(50, 10)}, custom_data={"setting": "leaky"})
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["message_count"] == 50
    assert info["starting_time"]["nanoseconds_since_epoch"] == T0
    assert info["duration"]["nanoseconds"] == 49 * RATE_NS
    (topic,) = info["topics_with_message_count"]
    tm = topic["topic_metadata"]
    assert topic["message_count"] == 50
    assert tm["serialization_format"] == "cdr" and tm["type"] == "std_msgs/msg/Float32MultiArray"
    assert tm["type_description_hash"] == FACTS_HASH
    assert isinstance(tm["offered_qos_profiles"], list) and tm["offered_qos_profiles"][0]["reliability"] == "reliable"
    assert info["relative_file_paths"] == ["meta_0.mcap"]
    assert info["files"][0]["message_count"] == 50 and info["files"][0]["path"] == "meta_0.mcap"
    assert info["custom_data"] == {"setting": "leaky"} and info["ros_distro"] == "kilted"
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    assert open_bag(bag).topics["/soul/modal_measurement"].message_count == 50


def test_split_by_size_and_duration(tmp_path: Path) -> None:
    data = _frames(400, 672)  # ~2.7 kB per message, ~1.1 MB in all
    bag = tmp_path / "split"
    _write_bag(bag, {"/soul/modal_measurement": data}, max_bag_size_bytes=200_000, chunk_size=32_768)
    files = sorted(p.name for p in bag.glob("*.mcap"))
    assert len(files) >= 5 and "split_0.mcap" in files and "split_1.mcap" in files
    for p in bag.glob("*.mcap"):
        assert p.stat().st_size < 200_000 + 40_000  # one chunk plus summary past the limit at most
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert sum(f["message_count"] for f in info["files"]) == 400
    series = read_arrays(bag, "/soul/modal_measurement")
    assert np.array_equal(series.frames, np.arange(400)) and np.array_equal(series.data, data)

    bag2 = tmp_path / "dur"
    _write_bag(bag2, {"/soul/modal_measurement": data[:100]}, max_bag_duration_s=0.01)  # 17 frames per file
    n_files = len(list(bag2.glob("*.mcap")))
    assert n_files == int(np.ceil(100 / np.ceil(0.01e9 / RATE_NS)))
    assert len(read_arrays(bag2, "/soul/modal_measurement")) == 100


def test_zstd_round_trip(tmp_path: Path) -> None:
    smooth = np.repeat(_frames(300, 20), 32, axis=1)  # compressible
    raw_bag, z_bag = tmp_path / "raw", tmp_path / "z"
    _write_bag(raw_bag, {"/soul/actuator_forces": smooth})
    _write_bag(z_bag, {"/soul/actuator_forces": smooth}, compression="zstd")
    with open(z_bag / "z_0.mcap", "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
        assert chunks and {c.compression for c in chunks} == {"zstd"}
    assert (z_bag / "z_0.mcap").stat().st_size < 0.5 * (raw_bag / "raw_0.mcap").stat().st_size
    assert np.array_equal(read_arrays(z_bag, "/soul/actuator_forces").data, smooth)


def test_refuses_overwrite_and_unwritable_path(tmp_path: Path) -> None:
    (tmp_path / "exists").mkdir()
    with pytest.raises(BagError, match="already exists"):
        BagWriter(tmp_path / "exists")
    blocker = tmp_path / "afile"
    blocker.write_text("not a directory")
    with pytest.raises(BagError, match=str(blocker / "bag")):
        BagWriter(blocker / "bag")
    with BagWriter(tmp_path / "ok") as w:
        with pytest.raises(BagError, match="not declared"):
            w.write("/soul/nothing", b"", 0)


def test_disk_full_raises_at_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Storage file on /dev/full: every write fails with ENOSPC; the writer must raise, naming the file."""
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    import os

    def full(path: Path):
        return writer_mod._UnbufferedFile(os.open("/dev/full", os.O_WRONLY), str(path))

    monkeypatch.setattr(writer_mod, "_open_storage_file", full)
    with pytest.raises(BagError, match=r"full_0\.mcap.*(No space|space)") as exc:
        BagWriter(tmp_path / "full")
    assert isinstance(exc.value.__cause__, OSError) and exc.value.__cause__.errno == errno.ENOSPC


def test_write_failure_mid_run_raises_on_that_write(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A disk that fills after 50 kB: the write that flushes the failing chunk raises BagError."""
    import os

    class FillingFile(writer_mod._UnbufferedFile):
        def write(self, data):  # type: ignore[override]
            if self.tell() + len(data) > 50_000:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return super().write(data)

    def opener(path: Path):
        return FillingFile(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL), str(path))

    monkeypatch.setattr(writer_mod, "_open_storage_file", opener)
    data = _frames(100, 672)
    w = BagWriter(tmp_path / "filling", chunk_size=8192)
    w.add_topic("/soul/modal_measurement")
    written = 0
    with pytest.raises(BagError, match=r"filling_0\.mcap.*/soul/modal_measurement lost"):
        for k in range(100):
            w.write("/soul/modal_measurement", encode_frame(k, data[k], ["modes"]), T0 + k)
            written += 1
    assert 10 < written < 25  # 50 kB / 2.7 kB per message


# -- schema text: the installed definitions verbatim (issue 8, item 17) --

ROS_TYPES = ["std_msgs/msg/Float32MultiArray", "std_msgs/msg/MultiArrayLayout", "std_msgs/msg/MultiArrayDimension",
             "std_msgs/msg/String", "builtin_interfaces/msg/Time", "rcl_interfaces/msg/Log",
             "rcl_interfaces/msg/Parameter", "rcl_interfaces/msg/ParameterValue", "rcl_interfaces/msg/ParameterEvent"]
TYPES_OF_ARRAY = ROS_TYPES[:3]


def _installed(type_name: str) -> Path:
    pytest.importorskip(type_name.split("/")[0], reason="ROS wheels not installed")
    share = schemas.installed_share_dir(type_name.split("/")[0])
    assert share is not None, f"{type_name}: package importable but its share folder not found"
    return share / "msg" / f"{type_name.split('/')[-1]}.msg"


def test_schema_embeds_the_installed_std_msgs_text_verbatim(tmp_path: Path) -> None:
    installed = {t: _installed(t).read_text(encoding="utf-8") for t in TYPES_OF_ARRAY}
    bag = tmp_path / "verbatim"
    _write_bag(bag, {"/soul/modal_measurement": _frames(3, 4)})
    with open(bag / "verbatim_0.mcap", "rb") as f:  # read back with mcap's own reader
        (schema,) = make_reader(f).get_summary().schemas.values()
    text = schema.data.decode("utf-8")
    blocks = text.split("\n" + "=" * 80 + "\n")
    assert blocks[0] == installed["std_msgs/msg/Float32MultiArray"]
    assert blocks[1] == "MSG: std_msgs/MultiArrayLayout\n" + installed["std_msgs/msg/MultiArrayLayout"]
    assert blocks[2] == "MSG: std_msgs/MultiArrayDimension\n" + installed["std_msgs/msg/MultiArrayDimension"]
    assert "soul_ao" not in text and "deprecated as of Foxy" in text  # upstream comments kept


@pytest.mark.parametrize("type_name", ROS_TYPES)
def test_msg_defs_fallback_is_the_installed_text_and_hash(type_name: str) -> None:
    """msg_defs/ (used without ROS) holds the installed files verbatim, and hashes as rosidl generated."""
    installed = _installed(type_name)
    assert schemas.definition_path(type_name) == installed
    fallback = schemas.definition_path(type_name, schemas.MSG_DEFS_DIR)
    assert fallback.read_bytes() == installed.read_bytes(), f"msg_defs/{type_name} differs from {installed}"
    generated = schemas.installed_type_hash(type_name)
    assert generated and generated.startswith("RIHS01_")
    assert schemas.computed_type_hash(type_name, schemas.MSG_DEFS_DIR) == generated
    assert schemas.type_hash(type_name) == generated


def test_without_ros_the_msg_defs_are_used(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(schemas, "installed_share_dir", lambda package: None)
    monkeypatch.setattr(schemas, "installed_type_hash", lambda type_name: None)
    path = schemas.definition_path(schemas.FLOAT32_MULTI_ARRAY)
    assert path == schemas.MSG_DEFS_DIR / "std_msgs" / "msg" / "Float32MultiArray.msg"
    assert schemas.type_hash(schemas.FLOAT32_MULTI_ARRAY) == FACTS_HASH
    assert schemas.message_definition(schemas.FLOAT32_MULTI_ARRAY).startswith(path.read_text(encoding="utf-8"))
