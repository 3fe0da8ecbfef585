"""A rosbag2-compatible MCAP bag writer, laid out as ``ros2 bag record -s mcap`` lays it out.

Bag ``B/`` holds ``B_0.mcap`` (``B_1.mcap``... when split by size or duration) and ``metadata.yaml``
(version 9). Each MCAP file has profile ``ros2``, ``ros2msg`` schemas built from the installed ``.msg``
files (``msg_defs/`` without ROS, see :mod:`soul_ao.bag.schemas`),
``cdr`` channels with ``offered_qos_profiles`` and ``topic_type_hash`` metadata, and at close a
metadata record ``rosbag2`` holding the serialized bag metadata, as rosbag2's MCAP plugin writes it.
Messages are written as the raw CDR bytes given (never re-encoded); log time is the receive time and
publish time the source time, both in ns. Files are written unbuffered, one system call per chunk, so a
killed writer leaves every completed chunk on disk (see :mod:`soul_ao.bag.repair`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml
from mcap.writer import CompressionType, IndexType, Writer

from soul_ao.bag import schemas
from soul_ao.errors import BagError

METADATA_VERSION = 9
STORAGE_ID = "mcap"
PROFILE = "ros2"
MESSAGE_ENCODING = "cdr"
ROS_DISTRO = "kilted"
DEFAULT_CHUNK_SIZE = 768 * 1024  # bytes, the C++ mcap writer's default
INFINITE_DURATION = {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE
# No attachment index: bags hold no attachments, and with it on the mcap writer adds a summary offset
# to an empty attachment-index group, which validators (pymcap-cli doctor) count as an error.
INDEX_TYPES = IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA


class McapOut:
    """One MCAP file being written: the mcap :class:`~mcap.writer.Writer` as the project sets it up.

    Every MCAP file of the project (recorded or repaired) goes through this, so each passes
    ``pymcap-cli doctor`` with 0 errors: no attachment index (see :data:`INDEX_TYPES`), and a file
    that ends with no message is rewritten unchunked at :meth:`finish` (the mcap writer keeps schemas
    and channels in its open chunk, drops that chunk when it holds no message, yet lists them in the
    summary, with an empty chunk-index group).

    Args:
        stream: a write stream with ``write``/``tell`` (and ``truncate`` for the empty case).
        profile, library: the MCAP header fields.
    """

    def __init__(self, stream: Any, *, chunk_size: int = DEFAULT_CHUNK_SIZE, compression: str = "none",
                 profile: str = PROFILE, library: str = "soul_ao.bag") -> None:
        self.stream = stream
        self._chunk_size = chunk_size
        self._compression = CompressionType.ZSTD if compression == "zstd" else CompressionType.NONE
        self._profile = profile
        self._library = library
        self._schemas: list[tuple[str, str, bytes]] = []
        self._channels: list[tuple[str, str, int, dict[str, str]]] = []
        self.message_count = 0
        self.writer = self._start(chunked=True)

    def _start(self, *, chunked: bool) -> Writer:
        writer = Writer(
            self.stream,
            chunk_size=self._chunk_size,
            compression=self._compression,
            index_types=INDEX_TYPES if chunked else IndexType.METADATA,
            use_chunking=chunked,
            # an empty group would still get a summary offset (doctor: SUMMARY_OFFSET_WITHOUT_GROUP)
            repeat_schemas=chunked or bool(self._schemas),
            repeat_channels=chunked or bool(self._channels),
        )
        writer.start(profile=self._profile, library=self._library)
        return writer

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        self._schemas.append((name, encoding, data))
        return self.writer.register_schema(name=name, encoding=encoding, data=data)

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        self._channels.append((topic, message_encoding, schema_id, dict(metadata)))
        return self.writer.register_channel(
            topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata=metadata
        )

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        self.writer.add_message(
            channel_id=channel_id, log_time=log_time, data=data, publish_time=publish_time, sequence=sequence
        )
        self.message_count += 1

    def finish(self, metadata: Sequence[tuple[str, dict[str, str]]] = ()) -> None:
        """Write the metadata records, the summary and the footer (the stream stays open)."""
        if self.message_count == 0:
            # Nothing but the header is on disk (the open chunk was never written): start over
            # without chunks, so schemas and channels sit in the data section as the summary says.
            self.stream.truncate()
            self.writer = self._start(chunked=False)
            for name, encoding, data in self._schemas:
                self.writer.register_schema(name=name, encoding=encoding, data=data)
            for topic, encoding, schema_id, md in self._channels:
                self.writer.register_channel(topic=topic, message_encoding=encoding, schema_id=schema_id, metadata=md)
        for name, record in metadata:
            self.writer.add_metadata(name, record)
        self.writer.finish()


def qos_profile(
    *,
    history: str = "keep_last",
    depth: int = 10,
    reliability: str = "reliable",
    durability: str = "volatile",
    liveliness: str = "automatic",
    avoid_ros_namespace_conventions: bool = False,
) -> dict[str, Any]:
    """One offered QoS profile in rosbag2's version-9 form (enums as strings, infinite durations)."""
    return {
        "history": history,
        "depth": int(depth),
        "reliability": reliability,
        "durability": durability,
        "deadline": dict(INFINITE_DURATION),
        "lifespan": dict(INFINITE_DURATION),
        "liveliness": liveliness,
        "liveliness_lease_duration": dict(INFINITE_DURATION),
        "avoid_ros_namespace_conventions": bool(avoid_ros_namespace_conventions),
    }


def qos_yaml(profiles: Sequence[Mapping[str, Any]]) -> str:
    """Serialize a QoS list as the YAML string rosbag2 stores in MCAP channel metadata."""
    return yaml.safe_dump([dict(p) for p in profiles], sort_keys=False, default_flow_style=False)


def _dump_yaml(data: Any) -> str:
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False, width=1 << 16)


ROSBAG2_RECORD = "rosbag2"


def rosbag2_record(info: Mapping[str, Any], ros_distro: str) -> tuple[str, dict[str, str]]:
    """The MCAP metadata record ``rosbag2`` as rosbag2's MCAP plugin writes it: (name, key/values)."""
    return ROSBAG2_RECORD, {"serialized_metadata": _dump_yaml(dict(info)), "ROS_DISTRO": ros_distro}


@dataclass
class _TopicState:
    name: str
    type_name: str
    qos: list[dict[str, Any]]
    type_hash: str
    definition: str
    count: int = 0


@dataclass
class _FileState:
    path: Path
    stream: _UnbufferedFile
    writer: McapOut
    channel_ids: dict[str, int] = field(default_factory=dict)
    schema_ids: dict[str, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    count: int = 0


@dataclass
class _FileRecord:
    path: str
    start_ns: int
    end_ns: int
    count: int


class _UnbufferedFile:
    """A write-only file with no user-space buffer: each ``write`` reaches the kernel at once.

    The mcap writer hands over whole records (a chunk and its indexes), so a killed process leaves
    complete chunks on disk, and a full disk raises on the very write that fails. Not a RawIOBase
    on purpose: the mcap writer would wrap one in a BufferedWriter.
    """

    def __init__(self, fd: int, name: str) -> None:
        self._fd = fd
        self.name = name
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data).cast("B")
        done = 0
        while done < len(view):
            done += os.write(self._fd, view[done:])
        self._pos += done
        return done

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def truncate(self) -> None:
        """Empty the file and write from its start again."""
        os.ftruncate(self._fd, 0)
        os.lseek(self._fd, 0, os.SEEK_SET)
        self._pos = 0

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)


def _open_storage_file(path: Path) -> _UnbufferedFile:
    """Create a new storage file (a test may replace this to simulate a full disk)."""
    return open_unbuffered(path)


def open_unbuffered(path: Path, *, exclusive: bool = True) -> _UnbufferedFile:
    """Create ``path`` (it must not exist when ``exclusive``) as an :class:`_UnbufferedFile`."""
    flags = os.O_WRONLY | os.O_CREAT | (os.O_EXCL if exclusive else os.O_TRUNC)
    return _UnbufferedFile(os.open(path, flags, 0o644), str(path))


class BagWriter:
    """Write a rosbag2 MCAP bag directory; use as a context manager.

    Args:
        path: bag directory to create (must not exist); files are named ``<dirname>_<i>.mcap``.
        max_bag_size_bytes: start a new file once the current one reaches this size (0: never).
        max_bag_duration_s: start a new file once a message is this much later than the file's
            first message, in s of log time (0: never).
        compression: chunk compression, ``'none'`` or ``'zstd'``.
        chunk_size: MCAP chunk size in bytes (a killed writer loses at most the last chunk).
        ros_distro: value of ``ros_distro`` in the metadata.
        custom_data: string key/values stored as ``custom_data``.
        msg_dir: folder of ``.msg`` definitions (default: the installed ones, else ``msg_defs/``).

    Raises:
        BagError: the path exists, or cannot be created or written.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        max_bag_size_bytes: int = 0,
        max_bag_duration_s: float = 0.0,
        compression: str = "none",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        ros_distro: str = ROS_DISTRO,
        custom_data: Mapping[str, str] | None = None,
        msg_dir: Path | None = None,
    ) -> None:
        self.path = Path(path)
        if compression not in ("none", "zstd"):
            raise BagError(f"compression must be 'none' or 'zstd', got {compression!r}")
        if max_bag_size_bytes < 0 or max_bag_duration_s < 0:
            raise BagError(
                f"split limits must be >= 0, got size {max_bag_size_bytes} B, duration {max_bag_duration_s} s"
            )
        if chunk_size <= 0:
            raise BagError(f"chunk_size must be > 0 bytes, got {chunk_size}")
        self.max_bag_size_bytes = int(max_bag_size_bytes)
        self.max_bag_duration_ns = int(round(max_bag_duration_s * 1e9))
        self.compression = compression
        self.chunk_size = int(chunk_size)
        self.ros_distro = ros_distro
        self.custom_data = dict(custom_data or {})
        #: MCAP metadata records (name -> key/values) written at the end of every file, after ``rosbag2``.
        self.metadata_records: dict[str, dict[str, str]] = {}
        self.msg_dir = msg_dir
        self._topics: dict[str, _TopicState] = {}
        self._files: list[_FileRecord] = []
        self._file: _FileState | None = None
        self._closed = False
        if self.path.exists():
            raise BagError(f"bag {self.path} already exists; refusing to overwrite it")
        try:
            self.path.mkdir(parents=True)
        except OSError as err:
            raise BagError(f"cannot create bag directory {self.path}: {err.strerror or err}") from err
        self._open_file()

    # -- context manager -------------------------------------------------------------------------
    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- public API --------------------------------------------------------------------------------
    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return {name: t.count for name, t in self._topics.items()}

    @property
    def current_file(self) -> Path | None:
        """The MCAP file being written."""
        return self._file.path if self._file else None

    def add_topic(
        self,
        name: str,
        type_name: str = schemas.FLOAT32_MULTI_ARRAY,
        *,
        qos_profiles: Sequence[Mapping[str, Any]] | str | None = None,
        type_hash: str | None = None,
        definition: str | None = None,
    ) -> None:
        """Declare a topic (idempotent for an identical declaration).

        Args:
            name: topic name, e.g. ``/soul/modal_measurement``.
            type_name: ``pkg/msg/Type``.
            qos_profiles: offered QoS list (dicts as :func:`qos_profile` makes, or a YAML string);
                default one reliable keep-last-10 profile.
            type_hash: RIHS01 hash; default the installed one, else computed (:func:`schemas.type_hash`).
            definition: ``ros2msg`` schema text; default built from the installed ``.msg`` files.

        Raises:
            BagError: the topic exists with another type, or its definition cannot be found.
        """
        self._check_open()
        if not name.startswith("/"):
            raise BagError(f"topic name must be absolute, got {name!r}")
        type_name = schemas.normalize_type(type_name)
        if name in self._topics:
            if self._topics[name].type_name != type_name:
                raise BagError(
                    f"topic {name} already declared with type {self._topics[name].type_name}, not {type_name}"
                )
            return
        if isinstance(qos_profiles, str):
            loaded = yaml.safe_load(qos_profiles) or []
            if not isinstance(loaded, list):
                raise BagError(f"topic {name}: offered QoS YAML must be a list, got {type(loaded).__name__}")
            qos = [dict(p) for p in loaded]
        elif qos_profiles is None:
            qos = [qos_profile()]
        else:
            qos = [dict(p) for p in qos_profiles]
        state = _TopicState(
            name=name,
            type_name=type_name,
            qos=qos,
            type_hash=type_hash or schemas.type_hash(type_name, self.msg_dir),
            definition=definition if definition is not None else schemas.message_definition(type_name, self.msg_dir),
        )
        self._topics[name] = state
        self._register(state)

    def write(self, topic: str, cdr: bytes, log_time_ns: int, publish_time_ns: int | None = None, sequence: int = 0) -> None:
        """Write one message's raw CDR bytes.

        Args:
            topic: a declared topic.
            cdr: serialized message, written as is.
            log_time_ns: receive time, ns since the epoch.
            publish_time_ns: source (publish) time in ns; default ``log_time_ns``.
            sequence: publisher sequence number (0 if unknown).

        Raises:
            BagError: unknown topic, closed writer, or the file cannot be written (disk full...).
        """
        self._check_open()
        state = self._topics.get(topic)
        if state is None:
            raise BagError(f"topic {topic} not declared; declared topics: {sorted(self._topics)}")
        log_time_ns = int(log_time_ns)
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        if self._should_split(log_time_ns):
            self._split()
        f = self._file
        assert f is not None
        try:
            f.writer.add_message(
                channel_id=f.channel_ids[topic],
                log_time=log_time_ns,
                data=cdr,
                publish_time=publish_time_ns,
                sequence=sequence,
            )
        except OSError as err:
            raise BagError(f"cannot write to {f.path}: {err.strerror or err}; message on {topic} lost") from err
        state.count += 1
        f.count += 1
        f.start_ns = log_time_ns if f.start_ns is None else min(f.start_ns, log_time_ns)
        f.end_ns = log_time_ns if f.end_ns is None else max(f.end_ns, log_time_ns)

    def write_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP metadata record into the current file now (a checkpoint a killed writer leaves).

        Raises:
            BagError: closed writer, or the file cannot be written.
        """
        self._check_open()
        f = self._file
        assert f is not None
        try:
            f.writer.writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
        except OSError as err:
            raise BagError(f"cannot write to {f.path}: {err.strerror or err}; metadata record {name} lost") from err

    def close(self) -> None:
        """Finish the current file (summary, footer) and write ``metadata.yaml``. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._finish_file()
        self._write_metadata_yaml()

    # -- internals ---------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"bag {self.path} is closed")

    def _file_name(self, index: int) -> str:
        return f"{self.path.name}_{index}.mcap"

    def _open_file(self) -> None:
        path = self.path / self._file_name(len(self._files))
        try:
            stream = _open_storage_file(path)
            writer = McapOut(stream, chunk_size=self.chunk_size, compression=self.compression)
        except OSError as err:
            raise BagError(f"cannot write bag file {path}: {err.strerror or err}") from err
        self._file = _FileState(path=path, stream=stream, writer=writer)
        for state in self._topics.values():
            self._register(state)

    def _register(self, state: _TopicState) -> None:
        f = self._file
        assert f is not None
        try:
            if state.type_name not in f.schema_ids:
                f.schema_ids[state.type_name] = f.writer.register_schema(
                    name=state.type_name, encoding=schemas.SCHEMA_ENCODING, data=state.definition.encode("utf-8")
                )
            f.channel_ids[state.name] = f.writer.register_channel(
                topic=state.name,
                message_encoding=MESSAGE_ENCODING,
                schema_id=f.schema_ids[state.type_name],
                metadata={"offered_qos_profiles": qos_yaml(state.qos), "topic_type_hash": state.type_hash},
            )
        except OSError as err:
            raise BagError(f"cannot write to {f.path}: {err.strerror or err}") from err

    def _should_split(self, log_time_ns: int) -> bool:
        f = self._file
        if f is None or f.count == 0:
            return False
        if self.max_bag_size_bytes and f.stream.tell() >= self.max_bag_size_bytes:
            return True
        if self.max_bag_duration_ns and f.start_ns is not None and log_time_ns - f.start_ns >= self.max_bag_duration_ns:
            return True
        return False

    def _split(self) -> None:
        self._finish_file()
        self._open_file()

    def _finish_file(self) -> None:
        f = self._file
        if f is None:
            return
        self._file = None
        record = _FileRecord(
            path=f.path.name,
            start_ns=f.start_ns if f.start_ns is not None else 0,
            end_ns=f.end_ns if f.end_ns is not None else 0,
            count=f.count,
        )
        self._files.append(record)
        try:
            f.writer.finish([rosbag2_record(self.metadata(), self.ros_distro), *self.metadata_records.items()])
        except OSError as err:
            raise BagError(f"cannot finish bag file {f.path}: {err.strerror or err}") from err
        finally:
            f.stream.close()

    def metadata(self) -> dict[str, Any]:
        """The bag's metadata (the ``rosbag2_bagfile_information`` mapping) for the files so far."""
        files = list(self._files)
        if self._file is not None and self._file.count:
            f = self._file
            files.append(_FileRecord(f.path.name, f.start_ns or 0, f.end_ns or 0, f.count))
        used = [r for r in files if r.count]
        start = min((r.start_ns for r in used), default=0)
        end = max((r.end_ns for r in used), default=0)
        return build_metadata(
            topics=[
                (t.name, t.type_name, t.qos, t.type_hash, t.count) for t in self._topics.values()
            ],
            files=[(r.path, r.start_ns, r.end_ns - r.start_ns, r.count) for r in files],
            starting_time_ns=start,
            duration_ns=end - start,
            ros_distro=self.ros_distro,
            custom_data=self.custom_data,
        )

    def _write_metadata_yaml(self) -> None:
        write_metadata_yaml(self.path, self.metadata())


def build_metadata(
    *,
    topics: Sequence[tuple[str, str, list[dict[str, Any]], str, int]],
    files: Sequence[tuple[str, int, int, int]],
    starting_time_ns: int,
    duration_ns: int,
    ros_distro: str = ROS_DISTRO,
    custom_data: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Build the version-9 ``rosbag2_bagfile_information`` mapping (field order as rosbag2's).

    Args:
        topics: (name, type, offered QoS list, type hash, message count) per topic.
        files: (relative path, starting time ns, duration ns, message count) per file.
    """
    return {
        "version": METADATA_VERSION,
        "storage_identifier": STORAGE_ID,
        "duration": {"nanoseconds": int(duration_ns)},
        "starting_time": {"nanoseconds_since_epoch": int(starting_time_ns)},
        "message_count": int(sum(t[4] for t in topics)),
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": name,
                    "type": type_name,
                    "serialization_format": MESSAGE_ENCODING,
                    "offered_qos_profiles": qos,
                    "type_description_hash": type_hash,
                },
                "message_count": int(count),
            }
            for name, type_name, qos, type_hash, count in topics
        ],
        # rosbag2's own (file/message) compression is not used by the MCAP plugin: MCAP compresses
        # chunks internally, and ros2 bag record -s mcap leaves these two fields empty.
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [f[0] for f in files],
        "files": [
            {
                "path": path,
                "starting_time": {"nanoseconds_since_epoch": int(start)},
                "duration": {"nanoseconds": int(duration)},
                "message_count": int(count),
            }
            for path, start, duration, count in files
        ],
        "custom_data": dict(custom_data) if custom_data else None,
        "ros_distro": ros_distro,
    }


def write_metadata_yaml(bag_dir: Path, info: Mapping[str, Any]) -> Path:
    """Write ``metadata.yaml`` atomically (temporary file then rename).

    Raises:
        BagError: the file cannot be written.
    """
    target = Path(bag_dir) / "metadata.yaml"
    tmp = target.with_suffix(".yaml.tmp")
    try:
        tmp.write_text(_dump_yaml({"rosbag2_bagfile_information": dict(info)}), encoding="utf-8")
        os.replace(tmp, target)
    except OSError as err:
        raise BagError(f"cannot write {target}: {err.strerror or err}") from err
    return target
