"""Repair a damaged bag (writer killed, power loss, a corrupt block): rebuild its MCAP files and ``metadata.yaml``.

A killed :class:`~soul_ao.bag.writer.BagWriter` leaves MCAP files without summary or footer and no
``metadata.yaml``; a disk fault can corrupt a chunk in the middle of a file. :func:`repair_bag` reads
each file as a stream of records, record by record, with bounded memory (one record at a time,
:mod:`soul_ao.bag.mcap_scan`):

- every complete, CRC-valid chunk is kept;
- a chunk whose length is known but whose content is corrupt (CRC mismatch, undecodable) is skipped,
  and what it held is reported from the message indexes that follow it (topics, message counts, log
  time span) and from the frames missing between its neighbours (frame range per topic);
- a record whose header is unreadable (garbage opcode, impossible length) is skipped by searching
  forward for the next well-formed chunk or metadata record; what lies between is reported lost;
- the unfinished tail (the chunk being built when the writer died never reached the disk) is lost.

A damaged file is rewritten through :class:`~soul_ao.bag.writer.McapOut` (full indexes and summary,
valid for ``pymcap-cli doctor``) with the bag-wide ``rosbag2`` metadata record; ``metadata.yaml`` is
rebuilt with the recovered counts. The recorder's report (``custom_data``) is kept: from the old
``metadata.yaml`` when it is readable, else from the last ``rosbag2`` record found in the files.
:func:`check_bag` runs the same scan without writing, to tell whether (and how) a bag is damaged.
"""

from __future__ import annotations

import os
import re
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.records import Channel, Message, Metadata, Schema

from soul_ao.bag.mcap_scan import FileScan, LostBlock, ends_with_footer, message_frames
from soul_ao.bag.run_info import CHECKPOINT_RECORD
from soul_ao.bag.writer import (
    DEFAULT_CHUNK_SIZE,
    PROFILE,
    ROS_DISTRO,
    ROSBAG2_RECORD,
    McapOut,
    build_metadata,
    open_unbuffered,
    rosbag2_record,
    write_metadata_yaml,
)
from soul_ao.errors import BagError


def repair_hint(bag: Path | str) -> str:
    """The advice every message about a damaged bag ends with."""
    return f"run `soul-ao bag repair {bag}` to rebuild it"


@dataclass
class FileRepair:
    """What repair found in one MCAP file."""

    path: str
    complete: bool  # readable from magic to footer with no damage: left as it is
    messages: int  # messages kept
    lost_bytes: int  # bytes that could not be read (all lost blocks)
    stopped_because: str = ""  # why the file was damaged ('' when complete)
    lost: list[LostBlock] = field(default_factory=list)
    orphan_messages: int = 0  # messages dropped because their channel record was lost


@dataclass
class RepairReport:
    """Result of :func:`repair_bag` (or of :func:`check_bag`, which writes nothing).

    Attributes:
        path: the bag directory.
        files: per-file findings, in file order.
        messages_per_topic: messages recovered per topic (all files).
        metadata_path: the rewritten ``metadata.yaml`` (None for :func:`check_bag`).
        backups: original damaged files kept beside the repaired ones.
        custom_data: the ``custom_data`` kept (the recorder's report), or None.
    """

    path: Path
    files: list[FileRepair] = field(default_factory=list)
    messages_per_topic: dict[str, int] = field(default_factory=dict)
    metadata_path: Path | None = None
    backups: list[Path] = field(default_factory=list)
    custom_data: dict[str, str] | None = None

    @property
    def message_count(self) -> int:
        """Messages recovered in all files."""
        return sum(self.messages_per_topic.values())

    @property
    def lost_bytes(self) -> int:
        """Bytes dropped in all files."""
        return sum(f.lost_bytes for f in self.files)

    @property
    def damaged(self) -> bool:
        """True when some file was not complete."""
        return any(not f.complete for f in self.files)

    @property
    def lost(self) -> list[tuple[str, LostBlock]]:
        """(file, block) for every lost block, in file order."""
        return [(f.path, b) for f in self.files for b in f.lost]

    def damage_summary(self) -> str:
        """One line: which files are damaged, how, and how much was lost."""
        parts = []
        for f in self.files:
            if not f.complete:
                blocks = f"{len(f.lost)} unreadable block{'s' if len(f.lost) != 1 else ''}, {f.lost_bytes:,} B"
                parts.append(f"{f.path}: {f.stopped_because} ({blocks})")
        return "; ".join(parts)

    def describe_damage(self) -> list[str]:
        """One line per damaged file and per lost block."""
        lines = []
        for f in self.files:
            if f.complete:
                continue
            lines.append(f"file {f.path}: {f.messages} messages readable, {f.lost_bytes:,} B unreadable")
            lines.extend(f"  {b}" for b in f.lost)
            if f.orphan_messages:
                lines.append(f"  {f.orphan_messages} messages dropped: their channel record was in a lost block")
        return lines

    def __str__(self) -> str:
        verb = "repaired bag" if self.metadata_path is not None else "bag"
        lines = [f"{verb} {self.path}: {self.message_count} messages recovered"]
        for topic, n in sorted(self.messages_per_topic.items()):
            lines.append(f"  {topic}: {n}")
        for f in self.files:
            state = "complete" if f.complete else f"damaged, {f.lost_bytes:,} B lost"
            lines.append(f"  file {f.path}: {f.messages} messages, {state}")
            for b in f.lost:
                lines.append(f"    {b}")
            if f.orphan_messages:
                lines.append(f"    {f.orphan_messages} messages dropped: their channel record was in a lost block")
        if self.custom_data:
            lines.append(f"  custom_data kept: {', '.join(sorted(self.custom_data))}")
        return "\n".join(lines)


def _bag_files(bag: Path) -> list[Path]:
    pattern = re.compile(re.escape(bag.name) + r"_(\d+)\.mcap$")
    found = [(int(m.group(1)), p) for p in bag.iterdir() if (m := pattern.match(p.name))]
    if not found:
        found = [(i, p) for i, p in enumerate(sorted(bag.glob("*.mcap")))]
    return [p for _, p in sorted(found)]


@dataclass
class _TopicState:
    type_name: str
    qos: list[Any]
    type_hash: str
    count: int = 0
    frames: array = field(default_factory=lambda: array("q"))
    last_frame: int | None = None


class _Output:
    """The rewrite of one damaged file: an :class:`McapOut` on ``<file>.repairing``, ids remapped."""

    def __init__(self, path: Path, profile: str, compression: str) -> None:
        self.path = path
        self.tmp = path.with_name(path.name + ".repairing")
        self.stream = open_unbuffered(self.tmp, exclusive=False)
        self.out = McapOut(self.stream, chunk_size=DEFAULT_CHUNK_SIZE, compression=compression,
                           profile=profile, library="soul_ao.bag.repair")
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}

    def close(self) -> None:
        self.stream.close()


class _Repair:
    """One pass over the bag's files: count, track frames, rewrite the damaged files (when writing)."""

    def __init__(self, bag: Path, *, write: bool, ros_distro: str = ROS_DISTRO) -> None:
        self.bag = bag
        self.write = write
        self.default_distro = ros_distro
        self.topics: dict[str, _TopicState] = {}
        self.rosbag2_records: list[dict[str, str]] = []
        #: the recorder's checkpoints (custom_data so far, soul_ao.bag.run_info), in file order
        self.checkpoints: list[dict[str, str]] = []
        self.outputs: list[_Output] = []
        self.file_rows: list[tuple[str, int, int, int]] = []
        self.report = RepairReport(path=bag)
        self._open_losses: list[LostBlock] = []

    def snapshot(self) -> tuple:
        """What :meth:`restore` needs to undo the next :meth:`run_file`."""
        topics = {name: (t.count, len(t.frames), t.last_frame) for name, t in self.topics.items()}
        return topics, len(self.rosbag2_records), len(self.file_rows), list(self._open_losses), len(self.checkpoints)

    def restore(self, saved: tuple) -> None:
        topics, n_records, n_rows, open_losses, n_checkpoints = saved
        for name in list(self.topics):
            if name not in topics:
                del self.topics[name]
                continue
            t = self.topics[name]
            t.count, n_frames, t.last_frame = topics[name]
            del t.frames[n_frames:]
        del self.rosbag2_records[n_records:]
        del self.checkpoints[n_checkpoints:]
        del self.file_rows[n_rows:]
        self._open_losses = open_losses

    def run_file(self, path: Path, *, rewrite: bool) -> FileRepair:
        scan = FileScan(path)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        output: _Output | None = None
        kept = orphans = 0
        start = end = None
        try:
            for record in scan:
                if isinstance(record, LostBlock):
                    self._lost(record)
                    continue
                if isinstance(record, Metadata):
                    if record.name == CHECKPOINT_RECORD:
                        self.checkpoints.append(dict(record.metadata))
                    if record.name == ROSBAG2_RECORD:
                        self.rosbag2_records.append(dict(record.metadata))
                    elif output is not None or rewrite:
                        output = output or self._output(path, scan)
                        output.out.writer.add_metadata(record.name, dict(record.metadata))
                    continue
                if rewrite and output is None:
                    output = self._output(path, scan)
                if isinstance(record, Schema):
                    schemas[record.id] = record
                    if output is not None and record.id not in output.schema_ids:
                        output.schema_ids[record.id] = output.out.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    self._topic(record, schemas)
                    if output is not None and record.id not in output.channel_ids:
                        output.channel_ids[record.id] = output.out.register_channel(
                            record.topic, record.message_encoding, output.schema_ids.get(record.schema_id, 0),
                            dict(record.metadata))
                elif isinstance(record, Message):
                    ch = channels.get(record.channel_id)
                    if ch is None:
                        orphans += 1
                        continue
                    self._message(ch.topic, record.data)
                    if output is not None:
                        output.out.add_message(output.channel_ids[record.channel_id], record.log_time, record.data,
                                               record.publish_time, record.sequence)
                    kept += 1
                    start = record.log_time if start is None else min(start, record.log_time)
                    end = record.log_time if end is None else max(end, record.log_time)
        except BaseException:
            if output is not None:
                output.close()
                output.tmp.unlink(missing_ok=True)
            raise
        for block in scan.lost:
            if block._channel_counts:
                for cid, n in block._channel_counts.items():
                    topic = channels[cid].topic if cid in channels else f"(channel {cid}, record lost)"
                    block.messages_per_topic[topic] = block.messages_per_topic.get(topic, 0) + n
        if scan.lost and scan.lost[-1].at_end:
            self._lost(scan.lost[-1])
        self.file_rows.append((path.name, start or 0, (end - start) if start is not None else 0, kept))
        complete = scan.footer and not scan.lost and orphans == 0
        if output is not None:
            if complete:  # nothing to repair after all
                output.close()
                output.tmp.unlink(missing_ok=True)
            else:
                self.outputs.append(output)
        reasons = [b.reason for b in scan.lost]
        if orphans:
            reasons.append(f"{orphans} messages whose channel record was lost")
        return FileRepair(
            path=path.name,
            complete=complete,
            messages=kept,
            lost_bytes=sum(b.length for b in scan.lost),
            stopped_because="" if complete else "; ".join(dict.fromkeys(reasons)) or "end of file before footer",
            lost=scan.lost,
            orphan_messages=orphans,
        )

    def _output(self, path: Path, scan: FileScan) -> _Output:
        profile = scan.header.profile if scan.header is not None else PROFILE
        return _Output(path, profile, scan.compression)

    def _topic(self, ch: Channel, schemas: dict[int, Schema]) -> None:
        if ch.topic in self.topics:
            return
        schema = schemas.get(ch.schema_id)
        qos_text = ch.metadata.get("offered_qos_profiles", "")
        try:
            qos = (yaml.safe_load(qos_text) or []) if qos_text else []
        except yaml.YAMLError:
            qos = []
        self.topics[ch.topic] = _TopicState(schema.name if schema else "", qos, ch.metadata.get("topic_type_hash", ""))

    def _message(self, topic: str, data: bytes) -> None:
        state = self.topics[topic]
        state.count += 1
        frames = message_frames(data)
        if frames is None:
            return
        frame, count = frames
        state.frames.extend(range(frame, frame + count))
        last = frame + count - 1
        state.last_frame = last if state.last_frame is None else max(state.last_frame, last)
        if self._open_losses:
            for block in self._open_losses:
                if topic in block._before:
                    block._after.setdefault(topic, frame)
            self._open_losses = [b for b in self._open_losses if len(b._after) < len(b._before)]

    def _lost(self, block: LostBlock) -> None:
        if block._noted:
            return
        block._noted = True
        block._before = {t: s.last_frame for t, s in self.topics.items() if s.last_frame is not None}
        if block._before and not block.at_end:
            self._open_losses.append(block)

    def finish(self) -> None:
        """Fill the lost frame ranges, build the bag metadata, finish the rewrites."""
        for f in self.report.files:
            for block in f.lost:
                self._frame_ranges(block)
        counts = {name: t.count for name, t in self.topics.items()}
        used = [r for r in self.file_rows if r[3]]
        start_ns = min((r[1] for r in used), default=0)
        end_ns = max((r[1] + r[2] for r in used), default=0)
        custom, distro = self._kept_custom_data()
        self.report.custom_data = custom
        self.report.messages_per_topic = {k: v for k, v in counts.items()}
        if not self.write:
            return
        info = build_metadata(
            topics=[(name, t.type_name, t.qos, t.type_hash, t.count) for name, t in self.topics.items()],
            files=self.file_rows,
            starting_time_ns=start_ns,
            duration_ns=end_ns - start_ns,
            ros_distro=distro,
            custom_data=custom,
        )
        for output in self.outputs:
            output.out.finish([rosbag2_record(info, distro)])
            output.close()
        self.report.metadata_path = write_metadata_yaml(self.bag, info)

    def _frame_ranges(self, block: LostBlock) -> None:
        for topic, before in block._before.items():
            if block.messages_per_topic and topic not in block.messages_per_topic:
                continue
            after = block._after.get(topic)
            if after is None:
                continue
            lo, hi = min(before, after), max(before, after)
            if hi - lo <= 1:
                continue
            window = np.arange(lo + 1, hi, dtype=np.int64)
            frames = np.frombuffer(self.topics[topic].frames, dtype=np.int64)
            missing = np.setdiff1d(window, frames[(frames > lo) & (frames < hi)], assume_unique=False)
            if missing.size:
                breaks = np.flatnonzero(np.diff(missing) != 1)
                firsts = np.concatenate(([missing[0]], missing[breaks + 1]))
                lasts = np.concatenate((missing[breaks], [missing[-1]]))
                block.frames[topic] = [(int(a), int(b)) for a, b in zip(firsts, lasts)]

    def _kept_custom_data(self) -> tuple[dict[str, str] | None, str]:
        """custom_data and ros_distro to keep: metadata.yaml's when readable, else the last rosbag2 record's,
        else the recorder's last checkpoint (:data:`soul_ao.bag.run_info.CHECKPOINT_RECORD`)."""
        sources: list[dict[str, Any]] = []
        try:
            old = yaml.safe_load((self.bag / "metadata.yaml").read_text(encoding="utf-8"))
            if isinstance(old, dict) and isinstance(old.get("rosbag2_bagfile_information"), dict):
                sources.append(old["rosbag2_bagfile_information"])
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            pass
        for record in reversed(self.rosbag2_records):
            try:
                info = yaml.safe_load(record.get("serialized_metadata", ""))
            except yaml.YAMLError:
                continue
            if isinstance(info, dict):
                info = info.get("rosbag2_bagfile_information", info)
                if not info.get("ros_distro") and record.get("ROS_DISTRO"):
                    info = dict(info, ros_distro=record["ROS_DISTRO"])
                sources.append(info)
        custom = next((s["custom_data"] for s in sources if isinstance(s.get("custom_data"), dict)), None)
        if custom is None and self.checkpoints:     # a killed recorder's: its last checkpoint
            custom = self.checkpoints[-1]
        distro = next((s["ros_distro"] for s in sources if isinstance(s.get("ros_distro"), str) and s["ros_distro"]),
                      self.default_distro)
        return ({str(k): str(v) for k, v in custom.items()} if custom else None), distro


def _run(path: str | os.PathLike[str], *, write: bool, keep_original: bool = True,
         ros_distro: str = ROS_DISTRO) -> RepairReport:
    bag = Path(path)
    if not bag.is_dir():
        if bag.is_file() and bag.suffix == ".mcap":
            raise BagError(f"{bag} is a file: give the bag directory that holds it ({bag.parent})")
        raise BagError(f"bag directory {bag} does not exist")
    files = _bag_files(bag)
    if not files:
        raise BagError(f"bag {bag} holds no .mcap file")
    job = _Repair(bag, write=write, ros_distro=ros_distro)
    try:
        for p in files:
            rewrite = write and not ends_with_footer(p)
            saved = job.snapshot()
            result = job.run_file(p, rewrite=rewrite)
            if write and not rewrite and not result.complete:
                # it had a footer but is damaged inside: read it again, rewriting it this time
                job.restore(saved)
                result = job.run_file(p, rewrite=True)
            job.report.files.append(result)
        job.finish()
    except BaseException:
        for output in job.outputs:
            output.close()
            output.tmp.unlink(missing_ok=True)
        raise
    for output in job.outputs:
        p = output.path
        try:
            if keep_original:
                backup = p.with_name(p.name + ".damaged")
                os.replace(p, backup)
                job.report.backups.append(backup)
            os.replace(output.tmp, p)
        except OSError as err:
            raise BagError(f"cannot replace {p} by its repaired copy {output.tmp}: {err.strerror or err}") from err
    return job.report


def repair_bag(path: str | os.PathLike[str], *, keep_original: bool = True,
               ros_distro: str = ROS_DISTRO) -> RepairReport:
    """Rebuild the damaged MCAP files of the bag at ``path`` and its ``metadata.yaml``.

    Memory stays bounded (one record read at a time, one chunk per rewritten file being built),
    whatever the bag's size.

    Args:
        path: the bag directory.
        keep_original: keep each damaged file as ``<file>.damaged`` beside the repaired one.
        ros_distro: ``ros_distro`` to write when neither metadata.yaml nor a rosbag2 record gives one.

    Raises:
        BagError: the directory is missing, holds no MCAP file, or a file is not MCAP at all.
    """
    return _run(path, write=True, keep_original=keep_original, ros_distro=ros_distro)


def check_bag(path: str | os.PathLike[str]) -> RepairReport:
    """Read every MCAP file of the bag (CRC-checking every chunk) and report damage; write nothing.

    Raises:
        BagError: the directory is missing, holds no MCAP file, or a file is not MCAP at all.
    """
    return _run(path, write=False)
