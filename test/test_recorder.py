"""The recorder node with real processes: lossless at 1 kHz, rosbag2 layout, SIGKILL + repair, write errors."""

from __future__ import annotations

import resource
import signal
from pathlib import Path

import numpy as np
import pytest
import yaml

from bag_validate import assert_doctor_clean
from graph_support import domain
from test_recorder_support import (
    FAKE_TOPICS,
    expected_array,
    fake_loop_cmd,
    processes,
    recorder_cmd,
    ros_env,
    start,
    start_recorder,
    stop_recorder,
    wait_line,
)

N_FRAMES = 3000  # 3 s at 1 kHz
RATE_HZ = 1000.0
FLOAT_TYPE = "std_msgs/msg/Float32MultiArray"


@pytest.fixture(scope="module")
def live_bag(tmp_path_factory) -> tuple[Path, str]:
    """A bag recorded from the fake loop at 1 kHz for 3 s (3 topics, 672 / 6400 / 500 floats); recorder stdout."""
    bag = tmp_path_factory.mktemp("live") / "soul_live"
    env = ros_env(domain())
    with processes() as procs:
        rec = start_recorder(procs, env, "-o", str(bag))
        pub = start(fake_loop_cmd(N_FRAMES, RATE_HZ), env)
        procs.append(pub)
        out, err = pub.communicate(timeout=60)
        assert pub.returncode == 0, err
        assert f"published {N_FRAMES}" in out
        rec_out = stop_recorder(rec, 20)
    return bag, rec_out


def test_recorder_reports_published_equals_recorded_at_1khz(live_bag) -> None:
    bag, out = live_bag
    for name in FAKE_TOPICS:
        row = next(line for line in out.splitlines() if line.startswith(f"/soul/{name} "))
        recorded, frames, published, missing, repeated = row.split()[1:6]
        assert (int(recorded), int(frames), int(published), int(missing), int(repeated)) == \
            (N_FRAMES, N_FRAMES, N_FRAMES, 0, 0), row
    report = yaml.safe_load(yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
                            ["custom_data"]["soul_ao.recorder.report"])
    assert {r["topic"]: r.get("published") for r in report}["/soul/mirror_opd"] == N_FRAMES


def test_metadata_has_rosbag2_fields(live_bag) -> None:
    bag, _ = live_bag
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert_doctor_clean(bag)                     # an independent validator: 0 errors in every file
    assert info["relative_file_paths"] == [f"{bag.name}_0.mcap"]
    assert {"duration", "starting_time", "message_count", "files", "custom_data", "ros_distro",
            "compression_format", "compression_mode"} <= set(info)
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert {"/rosout", "/parameter_events", *(f"/soul/{n}" for n in FAKE_TOPICS)} <= set(topics)
    t = topics["/soul/actuator_forces"]
    assert t["message_count"] == N_FRAMES
    md = t["topic_metadata"]
    assert md["type"] == FLOAT_TYPE and md["serialization_format"] == "cdr"
    # the publisher's offered QoS: reliable, transient-local, keep-last 16 (rmw reports history as 'unknown')
    qos = md["offered_qos_profiles"][0]
    assert (qos["reliability"], qos["durability"]) == ("reliable", "transient_local")
    assert md["type_description_hash"] == "RIHS01_0599f6f85b4bfca379873a0b4375a0aca022156bd2d7021275d116ed1fa8bfe0"
    assert topics["/rosout"]["topic_metadata"]["type"] == "rcl_interfaces/msg/Log"


def test_bag_reads_back_with_rosbags_same_counts_and_values(live_bag) -> None:
    from rosbags.highlevel import AnyReader

    bag, _ = live_bag
    counts: dict[str, int] = {}
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic.startswith("/soul/")]
        for conn, ts, raw in reader.messages(connections=conns):
            name = conn.topic.rsplit("/", 1)[1]
            msg = reader.deserialize(raw, conn.msgtype)
            frame = int(msg.layout.dim[0].label.split("=")[1])
            assert np.array_equal(np.asarray(msg.data).reshape(FAKE_TOPICS[name][0]), expected_array(name, frame))
            counts[name] = counts.get(name, 0) + 1
        logs = [c for c in reader.connections if c.topic == "/rosout"]
        assert logs and logs[0].msgtype == "rcl_interfaces/msg/Log"
    assert counts == {name: N_FRAMES for name in FAKE_TOPICS}


def test_bag_reads_back_with_mcap_ros2_decoder(live_bag) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    bag, _ = live_bag
    frames: dict[str, list[int]] = {name: [] for name in FAKE_TOPICS}
    with open(bag / f"{bag.name}_0.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=[f"/soul/{n}" for n in FAKE_TOPICS]):
            name = channel.topic.rsplit("/", 1)[1]
            assert schema.name == FLOAT_TYPE and schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert "offered_qos_profiles" in channel.metadata and channel.metadata["topic_type_hash"].startswith("RIHS01_")
            frame = int(decoded.layout.dim[0].label.split("=")[1])
            assert message.publish_time <= message.log_time  # source time, then receive time
            if frame % 97 == 0:  # decoding every value of all messages is slow: check a sample exactly
                assert np.array_equal(np.asarray(decoded.data, np.float32).reshape(FAKE_TOPICS[name][0]),
                                      expected_array(name, frame))
            frames[name].append(frame)
    for name, got in frames.items():
        assert sorted(got) == list(range(N_FRAMES)), name


def test_sigkill_leaves_repairable_bag_losing_at_most_last_chunk(tmp_path: Path) -> None:
    from soul_ao.bag.reader import read_arrays
    from soul_ao.cli import main as cli

    bag = tmp_path / "killed"
    chunk = 256 * 1024
    env = ros_env(domain())
    with processes() as procs:
        rec = start_recorder(procs, env, "-o", str(bag), "--chunk-size", str(chunk), "--compression", "zstd",
                             "--max-bag-size", str(512 * 1024))
        pub = start(fake_loop_cmd(100_000, RATE_HZ), env)
        procs.append(pub)
        wait_line(pub, "frame 2500", 60)
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=10)
        line = wait_line(pub, "frame ", 5)  # frames published by the time the recorder died (+-100)
        published = int(line.split()[1])
    assert not (bag / "metadata.yaml").exists()
    assert cli(["bag", "repair", str(bag)]) == 0
    assert_doctor_clean(bag)
    files = sorted(p.name for p in bag.glob("*.mcap"))
    assert len(files) >= 2, files  # split by size (512 kB) while recording
    for name, (shape, _) in FAKE_TOPICS.items():
        s = read_arrays(bag, f"/soul/{name}")
        # what was recovered is exactly what was published, from frame 0 on, without a hole
        assert s.frames[0] == 0 and s.missing_frames.size == 0
        assert np.array_equal(s.data[-1], expected_array(name, int(s.frames[-1])))
        # lost: at most one chunk of this topic's 3-topic share (256 kB of ~31 kB frames: 8 frames)
        # plus the frames in flight when the recorder died (the publisher prints every 100 frames)
        assert published - len(s) <= 8 + 200, (name, published, len(s))


def test_unwritable_path_is_reported_at_once(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    env = ros_env(domain())
    with processes() as procs:
        rec = start(recorder_cmd("-o", str(blocker / "bag")), env)
        procs.append(rec)
        out, err = rec.communicate(timeout=30)
    assert rec.returncode == 2
    assert f"cannot create bag directory {blocker / 'bag'}" in err
    assert "recording" not in out + err           # at once: before it discovered or recorded anything


def test_full_disk_stops_recorder_with_message(tmp_path: Path) -> None:
    """A 2 MB file-size limit (RLIMIT_FSIZE: writes then fail with EFBIG, as on a full disk)."""
    bag = tmp_path / "full"
    env = ros_env(domain())

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (2 * 1024 * 1024, 2 * 1024 * 1024))

    with processes() as procs:
        rec = start_recorder(procs, env, "-o", str(bag), "--chunk-size", "131072", preexec_fn=limit)
        pub = start(fake_loop_cmd(5000, RATE_HZ), env)
        procs.append(pub)
        _, err = rec.communicate(timeout=60)
    assert rec.returncode == 2
    assert f"cannot write to {bag / 'full_0.mcap'}: File too large" in err


def test_recorder_serves_its_parameters_read_only(tmp_path: Path) -> None:
    """The take loop also answers the parameter services: get gives the option in use, set is refused."""
    from soul_ao.nodes.param_client import ParamClient

    bag = tmp_path / "params"
    domain_id = domain()
    with processes() as procs:
        rec = start_recorder(procs, ros_env(domain_id), "-o", str(bag), "--qos-depth", "1234")
        with ParamClient("/recorder", domain_id=domain_id) as client:
            assert client.get(["output", "qos_depth"]) == {"output": str(bag), "qos_depth": 1234}
            [(name, accepted, reason)] = client.set({"qos_depth": 5}, check=False)      # the node answers
        assert (name, accepted) == ("qos_depth", False) and "read-only" in reason.lower(), reason
        stop_recorder(rec, 30)
