"""Repair a bag whose writer died (SIGKILL, power loss): rebuild each MCAP file and ``metadata.yaml``.

A killed :class:`~soul_ao.bag.writer.BagWriter` leaves MCAP files without summary or footer and no
``metadata.yaml``. :func:`repair_bag` reads each file as a stream, keeps every complete record (all
complete chunks, CRC-checked), stops at the first truncated or corrupt record, and rewrites the file
with full indexes and summary. The chunk being built when the writer died was never on disk: it is
the part lost, and the report gives the bytes dropped per file.
"""

from __future__ import annotations

import os
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from soul_ao.bag.writer import PROFILE, ROS_DISTRO, _dump_yaml, build_metadata, write_metadata_yaml
from soul_ao.errors import BagError


@dataclass
class FileRepair:
    """What repair found in one MCAP file."""

    path: str
    complete: bool  # had a footer: nothing to repair
    messages: int  # messages kept
    lost_bytes: int  # bytes after the last complete record (an unfinished chunk or record)
    stopped_because: str = ""  # why the stream read stopped early ('' when complete)


@dataclass
class RepairReport:
    """Result of :func:`repair_bag`.

    Attributes:
        path: the bag directory.
        files: per-file findings, in file order.
        messages_per_topic: messages recovered per topic (all files).
        metadata_path: the rewritten ``metadata.yaml``.
        backups: original damaged files kept beside the repaired ones.
    """

    path: Path
    files: list[FileRepair] = field(default_factory=list)
    messages_per_topic: dict[str, int] = field(default_factory=dict)
    metadata_path: Path | None = None
    backups: list[Path] = field(default_factory=list)

    @property
    def message_count(self) -> int:
        """Messages recovered in all files."""
        return sum(self.messages_per_topic.values())

    @property
    def lost_bytes(self) -> int:
        """Bytes dropped in all files (the unfinished tail of each damaged file)."""
        return sum(f.lost_bytes for f in self.files)

    def __str__(self) -> str:
        lines = [f"repaired bag {self.path}: {self.message_count} messages recovered"]
        for topic, n in sorted(self.messages_per_topic.items()):
            lines.append(f"  {topic}: {n}")
        for f in self.files:
            state = "complete" if f.complete else f"lost {f.lost_bytes} B at the end ({f.stopped_because})"
            lines.append(f"  file {f.path}: {f.messages} messages, {state}")
        return "\n".join(lines)


@dataclass
class _Scan:
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    compression: str = ""
    complete: bool = False
    good_offset: int = 0
    stopped_because: str = ""


def _scan(path: Path) -> _Scan:
    """Stream-read ``path`` keeping every complete, CRC-valid record."""
    scan = _Scan()
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True)
        it = reader.records
        while True:
            try:
                record = next(it)
            except StopIteration:
                break
            except Exception as err:  # truncated or corrupt record: stop here
                scan.stopped_because = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
                break
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as err:
                    scan.stopped_because = f"corrupt chunk: {type(err).__name__}: {err}"
                    break
                scan.compression = record.compression or scan.compression
            else:
                inner = [record]
            for rec in inner:
                if isinstance(rec, Header):
                    scan.header = rec
                elif isinstance(rec, Schema):
                    scan.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    scan.channels[rec.id] = rec
                elif isinstance(rec, Message):
                    scan.messages.append(rec)
                elif isinstance(rec, Metadata):
                    scan.metadata.append(rec)
                elif isinstance(rec, Footer):
                    scan.complete = True
            scan.good_offset = f.tell()
            if scan.complete:
                break
    if scan.header is None:
        raise BagError(f"{path} is not an MCAP file (no valid magic/header): {scan.stopped_because}")
    return scan


def _rewrite(path: Path, scan: _Scan, bag_metadata: dict[str, Any] | None, ros_distro: str) -> None:
    tmp = path.with_name(path.name + ".repairing")
    compression = CompressionType.ZSTD if scan.compression == "zstd" else CompressionType.NONE
    with open(tmp, "wb") as out:
        writer = Writer(out, compression=compression)
        writer.start(profile=scan.header.profile if scan.header else PROFILE, library="soul_ao.bag.repair")
        schema_ids: dict[int, int] = {}
        for sid, schema in scan.schemas.items():
            schema_ids[sid] = writer.register_schema(schema.name, schema.encoding, schema.data)
        channel_ids: dict[int, int] = {}
        for cid, ch in scan.channels.items():
            channel_ids[cid] = writer.register_channel(
                ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0), dict(ch.metadata)
            )
        for msg in scan.messages:
            if msg.channel_id in channel_ids:
                writer.add_message(
                    channel_ids[msg.channel_id], msg.log_time, msg.data, msg.publish_time, msg.sequence
                )
        for md in scan.metadata:
            if md.name != "rosbag2":
                writer.add_metadata(md.name, dict(md.metadata))
        if bag_metadata is not None:
            writer.add_metadata("rosbag2", {"serialized_metadata": _dump_yaml(bag_metadata), "ROS_DISTRO": ros_distro})
        writer.finish()
    os.replace(tmp, path)


def _bag_files(bag: Path) -> list[Path]:
    pattern = re.compile(re.escape(bag.name) + r"_(\d+)\.mcap$")
    found = [(int(m.group(1)), p) for p in bag.iterdir() if (m := pattern.match(p.name))]
    if not found:
        found = [(i, p) for i, p in enumerate(sorted(bag.glob("*.mcap")))]
    return [p for _, p in sorted(found)]


def repair_bag(path: str | os.PathLike[str], *, keep_original: bool = True, ros_distro: str = ROS_DISTRO) -> RepairReport:
    """Rebuild the damaged MCAP files of the bag at ``path`` and its ``metadata.yaml``.

    Args:
        path: the bag directory.
        keep_original: keep each damaged file as ``<file>.damaged`` beside the repaired one.
        ros_distro: ``ros_distro`` to write when the bag does not record one.

    Raises:
        BagError: the directory is missing, holds no MCAP file, or a file is not MCAP at all.
    """
    bag = Path(path)
    if not bag.is_dir():
        raise BagError(f"bag directory {bag} does not exist")
    files = _bag_files(bag)
    if not files:
        raise BagError(f"bag {bag} holds no .mcap file")
    report = RepairReport(path=bag)
    scans = [(p, _scan(p)) for p in files]

    topics: dict[str, dict[str, Any]] = {}
    counts: dict[str, int] = defaultdict(int)
    file_rows: list[tuple[str, int, int, int]] = []
    for p, scan in scans:
        for ch in scan.channels.values():
            if ch.topic not in topics:
                schema = scan.schemas.get(ch.schema_id)
                qos_text = ch.metadata.get("offered_qos_profiles", "")
                topics[ch.topic] = {
                    "type": schema.name if schema else "",
                    "qos": yaml.safe_load(qos_text) or [] if qos_text else [],
                    "hash": ch.metadata.get("topic_type_hash", ""),
                }
        for msg in scan.messages:
            ch = scan.channels.get(msg.channel_id)
            if ch is not None:
                counts[ch.topic] += 1
        times = [m.log_time for m in scan.messages]
        start = min(times, default=0)
        file_rows.append((p.name, start, (max(times) - start) if times else 0, len(scan.messages)))
        size = p.stat().st_size
        report.files.append(
            FileRepair(
                path=p.name,
                complete=scan.complete,
                messages=len(scan.messages),
                lost_bytes=0 if scan.complete else size - scan.good_offset,
                stopped_because="" if scan.complete else (scan.stopped_because or "end of file before footer"),
            )
        )

    used = [r for r in file_rows if r[3]]
    start_ns = min((r[1] for r in used), default=0)
    end_ns = max((r[1] + r[2] for r in used), default=0)
    info = build_metadata(
        topics=[(name, t["type"], t["qos"], t["hash"], counts[name]) for name, t in topics.items()],
        files=file_rows,
        starting_time_ns=start_ns,
        duration_ns=end_ns - start_ns,
        ros_distro=ros_distro,
    )
    for p, scan in scans:
        if scan.complete:
            continue
        if keep_original:
            backup = p.with_name(p.name + ".damaged")
            os.replace(p, backup)
            report.backups.append(backup)
            p_src = backup
        else:
            p_src = p
        try:
            _rewrite(p, scan, info, ros_distro)
        except OSError as err:
            raise BagError(f"cannot rewrite {p} (original kept at {p_src}): {err.strerror or err}") from err
    report.messages_per_topic = dict(counts)
    report.metadata_path = write_metadata_yaml(bag, info)
    return report
