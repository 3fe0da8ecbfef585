"""Read a possibly damaged MCAP file record by record: what is readable, and what was lost where.

:class:`FileScan` streams one file's records with bounded memory (one record at a time), as
:mod:`soul_ao.bag.repair` needs them (see its docstring for the rules): every complete, CRC-valid
chunk is read; a corrupt chunk or an unreadable record header becomes a :class:`LostBlock` (what it
held, from the message indexes that follow it), and the scan searches forward for the next
well-formed chunk or metadata record; the unfinished tail is a lost block ``at_end``.
:func:`message_frames` reads the frames a frame-convention message holds without decoding it, and
:func:`ends_with_footer` tells a finished file at a glance.
"""

from __future__ import annotations

import os
import re
import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, Iterator

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Header, Message, MessageIndex, Metadata, Schema

from soul_ao.errors import BagError

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
_SUMMARY_OPCODES = frozenset(int(op) for op in (
    Opcode.SCHEMA, Opcode.CHANNEL, Opcode.STATISTICS, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX,
    Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET, Opcode.FOOTER))
_MAX_UNCOMPRESSED = 1 << 31  # a chunk claiming more than 2 GiB uncompressed is corrupt
_SCAN_BLOCK = 4 << 20
_RESYNC_OPCODES = re.compile(rb"[\x02\x06\x0c\x0f]")


@dataclass(eq=False)
class LostBlock:
    """A part of an MCAP file that repair could not read, and what it held.

    Attributes:
        offset: byte offset of the block in the damaged file.
        length: its length in bytes.
        reason: why it was unreadable.
        messages_per_topic: messages it held per topic, from the message indexes that follow a
            chunk (empty when they are lost too, or for an unreadable record header).
        start_ns, end_ns: log time span it held (None when unknown).
        frames: per frame-convention topic, the frames missing between its neighbours as
            ``(first, last)`` ranges (filled once the whole bag is read).
        at_end: the unfinished tail of the file (nothing readable follows it).
    """

    offset: int
    length: int
    reason: str
    messages_per_topic: dict[str, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    frames: dict[str, list[tuple[int, int]]] = field(default_factory=dict)
    at_end: bool = False
    _channel_counts: dict[int, int] = field(default_factory=dict, repr=False)
    _before: dict[str, int] = field(default_factory=dict, repr=False)
    _after: dict[str, int] = field(default_factory=dict, repr=False)
    _noted: bool = field(default=False, repr=False)

    @property
    def message_count(self) -> int | None:
        """Messages lost in this block, or None when the block's indexes were lost too."""
        return sum(self.messages_per_topic.values()) if self.messages_per_topic else None

    def __str__(self) -> str:
        where = "at the end" if self.at_end else f"at byte {self.offset:,}"
        text = f"lost {self.length:,} B {where} ({self.reason})"
        topics = sorted(set(self.messages_per_topic) | set(self.frames))
        parts = []
        for topic in topics:
            bits = []
            if topic in self.messages_per_topic:
                bits.append(f"{self.messages_per_topic[topic]} messages")
            if self.frames.get(topic):
                bits.append("frames " + ", ".join(f"{a}..{b}" if a != b else f"{a}" for a, b in self.frames[topic]))
            parts.append(f"{topic}: {', '.join(bits)}")
        if self.start_ns is not None and self.end_ns is not None:
            parts.append(f"log time {self.start_ns}..{self.end_ns} ns")
        if parts:
            text += ": " + "; ".join(parts)
        elif self.at_end and "no message lost" not in self.reason:
            text += ": what the writer had not yet written"
            if self._before:
                last = ", ".join(f"{t} {k}" for t, k in sorted(self._before.items()))
                text += f" (last frames kept: {last})"
        return text


def message_frames(data: bytes) -> tuple[int, int] | None:
    """(first frame, frame count) of a frame-convention CDR message, else None.

    ``layout.dim[0]`` has label ``frame=<k>`` and size n: the message holds frames k .. k + n - 1
    (see :mod:`soul_ao.frame_messages`). Only the label and size are read, not the data.
    """
    if len(data) < 16 or data[:4] != b"\x00\x01\x00\x00" or _U32.unpack_from(data, 4)[0] == 0:
        return None
    n = _U32.unpack_from(data, 8)[0]
    label = data[12:12 + n - 1] if 0 < n <= 64 else b""
    if not label.startswith(b"frame="):
        return None
    try:
        first = int(label[6:])
    except ValueError:
        return None
    pos = 12 + n
    pos += (-(pos - 4)) % 4  # CDR alignment is relative to the payload, after the 4-byte header
    if pos + 4 > len(data):
        return None
    count = _U32.unpack_from(data, pos)[0]
    return (first, count) if first >= 0 and 0 < count <= 1 << 20 else None


class FileScan:
    """Stream the records of one MCAP file, skipping what is unreadable (see the module docstring).

    Iterating yields ``Schema``, ``Channel``, ``Message`` and ``Metadata`` records of the data
    section in file order, and a :class:`LostBlock` where a part could not be read.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.header: Header | None = None
        self.compression = ""
        self.footer = False
        self.records_seen = 0  # schemas, channels, messages and metadata read from the data section
        self.lost: list[LostBlock] = []
        self._f: Any = None
        self._size = 0

    # -- reading helpers -------------------------------------------------------------------------
    def _read_at(self, offset: int, n: int) -> bytes:
        self._f.seek(offset)
        return self._f.read(n)

    def _candidate(self, offset: int) -> bool:
        """True when a well-formed chunk, metadata, data-end or footer record starts at ``offset``."""
        head = self._read_at(offset, 9 + 32)
        if len(head) < 9:
            return False
        opcode, length = _RECORD_HEAD.unpack_from(head)
        if length > self._size - offset - 9:
            return False
        if opcode == Opcode.CHUNK:
            if length < 40 or len(head) < 41:
                return False
            clen = _U32.unpack_from(head, 9 + 28)[0]  # after start, end, uncompressed size, crc
            if clen > 8:
                return False
            more = self._read_at(offset + 41, clen + 8)
            if len(more) < clen + 8 or more[:clen] not in (b"", b"zstd", b"lz4"):
                return False
            return _U64.unpack_from(more, clen)[0] == length - 40 - clen
        if opcode == Opcode.METADATA:
            if length < 8:
                return False
            name_len = _U32.unpack_from(head, 9)[0]
            if name_len > min(1024, length - 8):
                return False
            rest = self._read_at(offset + 13 + name_len, 4)
            return len(rest) == 4 and _U32.unpack_from(rest)[0] == length - 8 - name_len
        if opcode == Opcode.DATA_END:  # a weak pattern: the summary (or footer) must follow
            after = self._read_at(offset + 13, 9)
            if length != 4 or len(after) < 9:
                return False
            nxt, nxt_len = _RECORD_HEAD.unpack(after)
            return nxt in _SUMMARY_OPCODES and nxt_len <= self._size - offset - 22
        if opcode == Opcode.FOOTER:
            return length == 20 and self._read_at(offset + 29, 8) == MAGIC
        return False

    def _resync(self, start: int) -> int | None:
        """Offset of the next well-formed record at or after ``start``, or None."""
        pos = start
        while pos < self._size:
            block = self._read_at(pos, _SCAN_BLOCK)
            for match in _RESYNC_OPCODES.finditer(block):
                if self._candidate(pos + match.start()):
                    return pos + match.start()
            pos += len(block)
        return None

    def _lose(self, offset: int, length: int, reason: str, *, at_end: bool = False) -> LostBlock:
        block = LostBlock(offset=offset, length=length, reason=reason, at_end=at_end)
        self.lost.append(block)
        return block

    # -- the scan --------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Any]:
        with open(self.path, "rb") as f:
            self._f = f
            self._size = os.fstat(f.fileno()).st_size
            if f.read(8) != MAGIC:
                raise BagError(f"{self.path} is not an MCAP file (no MCAP magic at its start)")
            # the summary's schemas and channels first: they stand in for those of a lost chunk
            yield from self._summary_definitions()
            pos = 8
            in_data = True
            last_chunk_lost: LostBlock | None = None
            while True:
                head = self._read_at(pos, 9)
                if len(head) < 9:
                    if not in_data:
                        self._lose(pos, self._size - pos, "file ends inside its summary section, before the footer "
                                   "(no message lost)", at_end=True)
                    elif pos < self._size or not self.footer:
                        why = "file ends inside a record header" if head else "file ends without footer"
                        self._lose(pos, self._size - pos, why, at_end=True)
                    break
                opcode, length = _RECORD_HEAD.unpack(head)
                if opcode not in _KNOWN_OPCODES or length > self._size - pos - 9:
                    nxt = self._resync(pos + 1)
                    if nxt is None and not in_data:
                        self._lose(pos, self._size - pos, "file ends inside its summary section, before the footer "
                                   "(no message lost)", at_end=True)
                        break
                    if nxt is None:
                        why = ("file ends inside a record (unfinished write)" if opcode in _KNOWN_OPCODES
                               else f"unreadable record header (opcode 0x{opcode:02x}) and nothing readable after it")
                        self._lose(pos, self._size - pos, why, at_end=True)
                        break
                    yield self._lose(pos, nxt - pos, f"unreadable record header (opcode 0x{opcode:02x}, length {length})")
                    last_chunk_lost = None
                    pos = nxt
                    continue
                body = self._read_at(pos + 9, length)
                record_end = pos + 9 + length
                if opcode == Opcode.CHUNK:
                    last_chunk_lost = None
                    try:
                        records = self._chunk_records(body)
                    except Exception as err:  # corrupt content of a chunk whose length is known
                        last_chunk_lost = self._lose(pos, 9 + length, f"corrupt chunk: {_describe(err)}")
                        try:
                            start, end = struct.unpack_from("<QQ", body)
                            if start <= end:
                                last_chunk_lost.start_ns, last_chunk_lost.end_ns = start, end
                        except struct.error:
                            pass
                        yield last_chunk_lost
                    else:
                        self.records_seen += len(records)
                        yield from records
                elif opcode == Opcode.MESSAGE_INDEX:
                    if last_chunk_lost is not None:
                        try:
                            index = MessageIndex.read(ReadDataStream(BytesIO(body)))
                        except Exception:
                            pass  # the lost chunk's count for this channel stays unknown
                        else:
                            counts = last_chunk_lost._channel_counts
                            counts[index.channel_id] = counts.get(index.channel_id, 0) + len(index.records)
                elif in_data and opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA, Opcode.HEADER):
                    try:
                        record = _parse(opcode, body)
                    except Exception as err:
                        yield self._lose(pos, 9 + length, f"corrupt {Opcode(opcode).name.lower()} record: {_describe(err)}")
                    else:
                        if isinstance(record, Header):
                            self.header = record
                        else:
                            self.records_seen += 1
                            yield record
                elif opcode == Opcode.DATA_END:
                    in_data = False
                elif opcode == Opcode.FOOTER:
                    if self._read_at(record_end, 8) == MAGIC and record_end + 8 == self._size:
                        self.footer = True
                    else:
                        self._lose(record_end, self._size - record_end, "no MCAP magic after the footer", at_end=True)
                    break
                else:
                    last_chunk_lost = None
                pos = record_end
        self._f = None
        if self.header is None and not self.records_seen:
            raise BagError(f"{self.path} is not an MCAP file (no readable MCAP header record)")

    def _summary_definitions(self) -> list[Any]:
        """Schema and Channel records of the summary section, when the file ends with a valid footer."""
        footer_at = self._size - 37
        if footer_at < 8:
            return []
        tail = self._read_at(footer_at, 37)
        if tail[-8:] != MAGIC or tail[0] != Opcode.FOOTER or _U64.unpack_from(tail, 1)[0] != 20:
            return []
        pos = _U64.unpack_from(tail, 9)[0]  # summary_start
        found: list[Any] = []
        while 8 <= pos and pos + 9 <= footer_at:
            opcode, length = _RECORD_HEAD.unpack(self._read_at(pos, 9))
            if pos + 9 + length > footer_at:
                break
            if opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                try:
                    found.append(_parse(opcode, self._read_at(pos + 9, length)))
                except Exception:
                    pass
            pos += 9 + length
        return found

    def _chunk_records(self, body: bytes) -> list[Any]:
        chunk = Chunk.read(ReadDataStream(BytesIO(body)))
        if chunk.compression not in ("", "zstd", "lz4"):
            raise ValueError(f"unknown chunk compression {chunk.compression!r}")
        if chunk.uncompressed_size > _MAX_UNCOMPRESSED:
            raise ValueError(f"chunk claims {chunk.uncompressed_size} B uncompressed")
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.data)
        else:
            data = chunk.data
        if len(data) != chunk.uncompressed_size:
            raise ValueError(f"chunk holds {len(data)} B, its header says {chunk.uncompressed_size}")
        if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
            raise ValueError("chunk checksum (CRC32) mismatch")
        if chunk.compression:
            self.compression = chunk.compression
        records = []
        view = memoryview(data)
        pos = 0
        while pos < len(data):
            opcode, length = _RECORD_HEAD.unpack_from(view, pos)
            if pos + 9 + length > len(data):
                raise ValueError("a record runs past the end of its chunk")
            if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
                records.append(_parse(opcode, bytes(view[pos + 9:pos + 9 + length])))
            pos += 9 + length
        return records


def _parse(opcode: int, body: bytes) -> Any:
    if opcode == Opcode.MESSAGE:
        channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body)
        return Message(channel_id=channel_id, sequence=sequence, log_time=log_time, publish_time=publish_time,
                       data=body[_MESSAGE_HEAD.size:])
    stream = ReadDataStream(BytesIO(body))
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.METADATA:
        return Metadata.read(stream)
    return Header.read(stream)


def _describe(err: BaseException) -> str:
    if type(err) is ValueError and str(err):  # raised here, the message says it all
        return str(err)
    return f"{type(err).__name__}: {err}" if str(err) else type(err).__name__


def ends_with_footer(path: Path) -> bool:
    """True when ``path`` ends with a footer record and the MCAP magic (the writer finished it)."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size < 8 + 29 + 8:
                return False
            f.seek(size - 37)
            tail = f.read(37)
    except OSError:
        return False
    return tail[-8:] == MAGIC and tail[0] == Opcode.FOOTER and _U64.unpack_from(tail, 1)[0] == 20
