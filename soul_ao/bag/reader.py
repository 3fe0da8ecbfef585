"""Read rosbag2 MCAP bags with rosbags: topics and counts, and frame-indexed array series.

Every failure (missing path, corrupt or unindexed file, missing topic) raises :class:`BagError` with a
message naming the bag or topic; a topic's frames are sorted by frame index and gaps and duplicates
are reported, not hidden.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import yaml

from soul_ao.bag.cdr import decode_frames
from soul_ao.errors import BagError


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag: name, type, message count, RIHS01 hash."""

    name: str
    type_name: str
    message_count: int
    type_hash: str


@dataclass(frozen=True)
class BagInfo:
    """What a bag holds: topics, message count, start time and duration (ns of log time)."""

    path: Path
    topics: dict[str, TopicInfo]
    message_count: int
    start_time_ns: int
    duration_ns: int
    ros_distro: str | None


@dataclass
class FrameSeries:
    """One topic's frame-convention arrays sorted by frame index.

    Attributes:
        topic: the topic.
        frames: frame indices (int64, sorted, unique).
        data: float32 array (n_frames, ...) in the message's layout shape.
        log_time_ns: receive time of each kept message (int64 ns).
        labels: the layout's dim labels after the frame dim (e.g. ``('modes',)``).
        missing_frames: frames absent between the first and last frame, in steps of ``every``.
        duplicate_frames: frames received more than once (the first copy is kept).
        every: frames between two published frames (a decimated image: ``telemetry.image_every_frames``),
            the greatest common divisor of the distances between the frames recorded.
    """

    topic: str
    frames: np.ndarray
    data: np.ndarray
    log_time_ns: np.ndarray
    labels: tuple[str, ...]
    missing_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    duplicate_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    every: int = 1

    def __len__(self) -> int:
        return int(self.frames.size)

    @property
    def has_gaps(self) -> bool:
        """True when frames are missing or duplicated."""
        return bool(self.missing_frames.size or self.duplicate_frames.size)


def _damage(path: Path) -> str | None:
    """What is wrong with the MCAP files of bag ``path`` (ending in the repair hint when repair can help), or None."""
    from soul_ao.bag.repair import check_bag, repair_hint

    try:
        report = check_bag(path)
    except BagError as err:  # not MCAP at all: repair cannot help
        return str(err)
    if not report.damaged:
        return None
    return f"it is damaged: {report.damage_summary()}; {repair_hint(path)}"


def _check_metadata_yaml(path: Path) -> None:
    """Raise a BagError naming the problem when ``path/metadata.yaml`` is missing or not rosbag2 metadata."""
    from soul_ao.bag.repair import repair_hint

    meta = path / "metadata.yaml"
    if not meta.exists():
        if not any(path.glob("*.mcap")):
            raise BagError(f"{path} is not a bag: it holds neither metadata.yaml nor a .mcap file")
        raise BagError(f"bag {path} has no metadata.yaml (was the recorder killed?); {repair_hint(path)} "
                       f"from its MCAP files")
    try:
        info = yaml.safe_load(meta.read_bytes().decode("utf-8"))
        problem = None if isinstance(info, dict) and isinstance(info.get("rosbag2_bagfile_information"), dict) \
            else "no rosbag2_bagfile_information mapping"
    except UnicodeDecodeError as err:
        problem = f"not UTF-8 text (byte 0x{err.object[err.start]:02x} at offset {err.start})"
    except yaml.YAMLError as err:
        problem = f"not valid YAML ({str(err).splitlines()[0]})"
    except OSError as err:
        problem = f"unreadable ({err.strerror or err})"
    if problem:
        raise BagError(f"bag {path}: {meta} is not rosbag2 metadata: {problem}; {repair_hint(path)} "
                       f"from its MCAP files")


def _rosbags_reader(path: Path):
    from rosbags.rosbag2 import Reader

    if not path.exists():
        raise BagError(f"bag {path} does not exist")
    if path.is_dir():
        _check_metadata_yaml(path)
    try:
        reader = Reader(path)
        reader.open()
    except Exception as err:  # rosbags raises ReaderError, but corrupt MCAP files raise others
        raise BagError(f"cannot open bag {path}: {_damage(path) or err}") from err
    return reader


def open_bag(path: str | os.PathLike[str]) -> BagInfo:
    """Return the topics, counts and time span of the bag at ``path``.

    Raises:
        BagError: the bag is missing or unreadable.
    """
    path = Path(path)
    reader = _rosbags_reader(path)
    try:
        topics: dict[str, TopicInfo] = {}
        for conn in reader.connections:
            prev = topics.get(conn.topic)
            count = conn.msgcount + (prev.message_count if prev else 0)
            topics[conn.topic] = TopicInfo(conn.topic, conn.msgtype, count, conn.digest)
        return BagInfo(
            path=path,
            topics=topics,
            message_count=reader.message_count,
            start_time_ns=reader.start_time if reader.message_count else 0,
            duration_ns=reader.duration - 1 if reader.message_count else 0,  # rosbags adds 1 ns
            ros_distro=getattr(reader, "ros_distro", None),
        )
    finally:
        reader.close()


def iter_raw(path: str | os.PathLike[str], topics: list[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
    """Yield (topic, log_time_ns, raw CDR) for the messages of ``topics`` (all if None), in log time order.

    Raises:
        BagError: the bag is unreadable or a requested topic is missing.
    """
    path = Path(path)
    reader = _rosbags_reader(path)
    try:
        names = {c.topic for c in reader.connections}
        wanted = list(names) if topics is None else topics
        for topic in wanted:
            if topic not in names:
                raise BagError(f"bag {path} has no topic {topic}; available topics: {sorted(names)}")
        conns = [c for c in reader.connections if c.topic in wanted]
        try:
            for conn, timestamp, raw in reader.messages(connections=conns):
                yield conn.topic, timestamp, raw
        except BagError:
            raise
        except Exception as err:
            raise BagError(f"cannot read messages of bag {path}: {_damage(path) or err}") from err
    finally:
        reader.close()


def read_arrays(path: str | os.PathLike[str], topic: str) -> FrameSeries:
    """Read a Float32MultiArray topic with soul_ao's frame convention into a :class:`FrameSeries`.

    Per-frame messages and telemetry batches (several consecutive frames in one message) read alike:
    a batch is expanded into its frames, each with the batch's log time.

    Raises:
        BagError: the bag or topic is missing, a message breaks the convention, or shapes differ.
    """
    frames: list[int] = []
    times: list[int] = []
    arrays: list[np.ndarray] = []
    labels: tuple[str, ...] = ()
    shape: tuple[int, ...] | None = None
    for _, log_time, raw in iter_raw(path, [topic]):
        try:
            msg = decode_frames(raw)
        except BagError as err:
            raise BagError(f"bag {path}, topic {topic}: {err}") from err
        frame_shape = msg.array.shape[1:]
        if shape is None:
            shape, labels = frame_shape, msg.labels
        elif frame_shape != shape:
            raise BagError(
                f"bag {path}, topic {topic}: frame {msg.frame} has shape {frame_shape}, earlier frames {shape}"
            )
        n_frames = msg.array.shape[0]
        frames.extend(range(msg.frame, msg.frame + n_frames))
        times.extend([log_time] * n_frames)
        arrays.extend(msg.array)
    if not frames:
        return FrameSeries(topic, np.zeros(0, np.int64), np.zeros((0,), np.float32), np.zeros(0, np.int64), ())
    frame_arr = np.asarray(frames, dtype=np.int64)
    order = np.argsort(frame_arr, kind="stable")
    sorted_frames = frame_arr[order]
    keep = np.ones(sorted_frames.size, bool)
    keep[1:] = sorted_frames[1:] != sorted_frames[:-1]
    duplicates = np.unique(sorted_frames[~keep])
    idx = order[keep]
    uniq = frame_arr[idx]
    every = int(np.gcd.reduce(np.diff(uniq))) if uniq.size > 1 else 1    # a decimated topic: every N-th frame
    full = np.arange(uniq[0], uniq[-1] + 1, every, dtype=np.int64)
    missing = np.setdiff1d(full, uniq, assume_unique=True)
    data = np.stack([arrays[i] for i in idx]).astype(np.float32, copy=False)
    return FrameSeries(
        topic=topic,
        frames=uniq,
        data=data,
        log_time_ns=np.asarray(times, dtype=np.int64)[idx],
        labels=labels,
        missing_frames=missing,
        duplicate_frames=duplicates,
        every=every,
    )
