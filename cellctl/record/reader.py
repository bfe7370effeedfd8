"""Reading recordings that may be damaged or were never finished.

mcap's `make_reader` wants the footer and index, which a killed process never
writes, and its StreamReader stops at the first exception. This reader walks
the records itself (using mcap's record classes), checks every chunk's CRC and
the data-section CRC, skips a damaged chunk and goes on, stops cleanly where
the file is cut, and reports what it recovered and where the damage is.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections import Counter
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple, Protocol

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Footer,
    Header,
    Schema,
    Statistics,
    SummaryOffset,
)

from cellctl.record import schemas
from cellctl.record.chain import CHAINED_TOPICS, Digest, pack_header
from cellctl.record.metadata import RunMetadata
from cellctl.record.payloads import loads

MAGIC = b"\x89MCAP0\r\n"
_RECORD = struct.Struct("<BQ")
#: a message record: opcode, length, channel id, sequence, log time (publish time follows)
_MESSAGE_RECORD = struct.Struct("<BQHIQ")
_MESSAGE_HEAD = 2 + 4 + 8 + 8
_MESSAGE_OP = int(Opcode.MESSAGE)
_CHUNK = int(Opcode.CHUNK)
_DATA_END = int(Opcode.DATA_END)
_FOOTER = int(Opcode.FOOTER)
#: bytes read at a time: records are then sliced from memory
_BLOCK = 4 * 1024 * 1024
_DEFINITIONS = frozenset(int(op) for op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA,
                                            Opcode.HEADER, Opcode.FOOTER))
_NO_TIME = 2**64
_OPCODES = frozenset(int(op) for op in Opcode)
_MAX_PROBLEMS = 50
_FOOTER_RECORD = 9 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, crc


class RecordedMessage(NamedTuple):
    topic: str
    log_time: int  #: ns since the epoch
    sequence: int
    data: bytes

    def json(self) -> Any:
        """The message decoded as JSON, unchecked (a topic's Codec decodes it typed);
        ValueError when it is not JSON."""
        return loads(self.data)


class ChainFold(Protocol):
    """Where a reader refolds the hash chain as it walks (cellctl.audit.trail.FileTrail):
    every message on a chained topic goes into `digest` in file order, and each cycle
    summary to `seal` at its place among them."""

    @property
    def digest(self) -> Digest: ...

    def seal(self, data: bytes) -> None: ...


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@dataclass
class ReadReport:
    """What reading one file found."""

    path: Path
    size: int = 0
    bytes_read: int = 0  #: intact bytes from the start of the file
    messages: int = 0    #: messages delivered (all topics, before any topic filter)
    chunks: int = 0
    closed: bool = False  #: footer and closing magic present: the recorder finished it
    data_crc: str = "absent"  #: "ok", "bad" or "absent" (not closed, or written without one)
    problems: list[str] = field(default_factory=list)  #: damage, each naming its offset
    problem_count: int = 0
    end: str = ""  #: why reading stopped before the footer, if it did
    topics: Counter[str] = field(default_factory=Counter)  #: messages by topic
    first_ns: int | None = None  #: earliest and latest message log time
    last_ns: int | None = None

    @property
    def damaged(self) -> bool:
        """Bytes that were written are wrong (CRC, garbage): not merely cut short."""
        return self.problem_count > 0

    def problem(self, text: str) -> None:
        self.problem_count += 1
        if len(self.problems) < _MAX_PROBLEMS:
            self.problems.append(text)

    def describe(self) -> str:
        state = "closed" if self.closed else "NOT CLOSED" + (f" ({self.end})" if self.end else "")
        text = (f"{self.path}: {state}; read {self.bytes_read} of {self.size} bytes, "
                f"{self.messages} messages, {self.topics.get(schemas.CYCLE, 0)} cycle summaries")
        if self.damaged:
            count = f"{self.problem_count} problem{'s' if self.problem_count != 1 else ''}"
            text += f"; DAMAGED ({count}): " + "; ".join(self.problems[:5])
        return text


class RecordingReader:
    """Iterate the messages of one recording in file order, however it ends.

    `topics` limits the messages delivered (the others are skipped before any
    copy or decode). After iteration, `report`, `metadata` and `channels` say
    what the file held. `batches()` gives the same messages a chunk at a time
    (one list per chunk), for readers that go through millions of them. With
    `chain`, the walk also refolds the hash chain into it, whatever `topics` says,
    without building a message object for a message only the chain reads.
    """

    def __init__(self, path: str | Path, topics: Collection[str] | None = None,
                 chain: ChainFold | None = None) -> None:
        self.path = Path(path)
        self.topics = None if topics is None else frozenset(topics)
        self.chain = chain
        self.report = ReadReport(self.path)
        self.metadata: list[tuple[str, dict[str, str]]] = []
        self.channels: dict[int, ChannelInfo] = {}
        self.library = ""
        self._schemas: dict[int, Schema] = {}
        #: what the walk does with a channel's messages (a channel it skips has none)
        self._routes: dict[int, _Route] = {}
        self._unknown_channels: Counter[int] = Counter()

    def run_metadata(self) -> RunMetadata | None:
        """The file's `cellctl.run` record (the first one), or None when it has none."""
        for name, data in self.metadata:
            if name == schemas.RUN_METADATA:
                return RunMetadata.from_mcap(data)
        return None

    def __iter__(self) -> Iterator[RecordedMessage]:
        for batch in self.batches():
            yield from batch

    def batches(self) -> Iterator[list[RecordedMessage]]:
        """The messages, one list per chunk (or per message record outside a chunk)."""
        report = self.report
        try:
            stream = open(self.path, "rb")  # noqa: SIM115 - closed below
        except OSError as err:
            report.problem(f"cannot open: {err.strerror}")
            return
        with stream:
            report.size = stream.seek(0, io.SEEK_END)
            self._preload_channels(stream)
            stream.seek(0)
            yield from self._records(stream)
        for channel_id, count in sorted(self._unknown_channels.items()):
            report.problem(f"{count} messages on channel {channel_id}, whose definition was lost")

    def _preload_channels(self, stream: IO[bytes]) -> None:
        """Channel definitions from the summary of a closed file, so that a damaged first chunk
        (where they are written) does not orphan the messages of every later chunk. Only the
        schema and channel groups are read (through the summary offsets), not the indexes."""
        try:
            groups = _summary_groups(stream, self.report.size)
            for opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                group = groups.get(opcode)
                if group is None:
                    continue
                stream.seek(group.group_start)
                for op, body in _iter_records(stream.read(group.group_length)):
                    if op == Opcode.SCHEMA:
                        self._add_schema(Schema.read(_stream(body)))
                    elif op == Opcode.CHANNEL:
                        self._add_channel(Channel.read(_stream(body)))
        except _SUMMARY_ERRORS:
            return

    def _records(self, stream: IO[bytes]) -> Iterator[list[RecordedMessage]]:
        report = self.report
        if report.size == 0:
            report.problem("empty (0 bytes): nothing was ever written to it")
            return
        if stream.read(8) != MAGIC:
            report.problem("not an MCAP file (bad magic at offset 0)")
            return
        yield from self._walk(_Window(stream))
        if not report.closed:
            stream.seek(-8, io.SEEK_END)
            if report.size >= 16 and stream.read(8) == MAGIC:
                report.problem(f"records stop at offset {report.bytes_read} ({report.end}), yet "
                               "the file ends with the closing magic: it was damaged")

    def _walk(self, window: _Window) -> Iterator[list[RecordedMessage]]:
        """Records one by one, checking the data-section CRC (magic up to DataEnd) and the
        summary CRC (after DataEnd up to the footer's own CRC field)."""
        report, size = self.report, self.report.size
        offset = 8
        while True:
            if offset >= size:
                report.end = f"file ends at offset {offset} without a footer"
                return
            if size - offset < 9:
                report.end = f"record header cut short at offset {offset}"
                return
            buf, pos = window.get(offset, 9)
            if len(buf) - pos < 9:
                report.end = f"file shrank while being read, at offset {offset}"
                return
            opcode, length = _RECORD.unpack_from(buf, pos)
            if opcode not in _OPCODES:
                report.problem(f"garbage at offset {offset} (opcode {opcode:#04x}): "
                               f"the rest of the file ({size - offset} bytes) is unreadable")
                return
            if length > size - offset - 9:
                report.end = (f"{Opcode(opcode).name} record at offset {offset} is cut short "
                              f"({length} bytes announced, {size - offset - 9} in the file)")
                return
            if pos + 9 + length > len(buf):
                buf, pos = window.get(offset, 9 + length)  # the whole record, in memory
            body, stop = pos + 9, pos + 9 + length
            if len(buf) < stop:
                report.end = f"file shrank while being read, at offset {offset}"
                return
            if opcode in (_CHUNK, _MESSAGE_OP):
                batch: list[RecordedMessage] = []
                try:
                    if opcode == _CHUNK:
                        report.chunks += 1
                        self._messages(window.chunk_records(buf, body, stop), offset, batch)
                    else:
                        self._messages(buf[pos:stop], offset, batch)
                except (McapError, ValueError, struct.error) as err:
                    self._unreadable(opcode, offset, err)
                if batch:  # a chunk damaged half-way still gives the messages before the damage
                    yield batch
            elif opcode == _DATA_END and window.in_data:
                self._check_crc("data section", buf[body:min(body + 4, stop)],
                                window.crc(offset))
                window.restart_crc(offset + 9 + length)
            elif opcode in _DEFINITIONS:
                if opcode == _FOOTER:  # its CRC covers its own fields before the CRC
                    self._check_crc("summary", buf[body + 16:min(body + 20, stop)],
                                    window.crc(offset + 9 + min(16, length)))
                try:
                    self._take(opcode, buf[body:stop])
                except (McapError, ValueError, struct.error) as err:
                    self._unreadable(opcode, offset, err)
            offset = report.bytes_read = offset + 9 + length
            if opcode == _FOOTER:
                buf, pos = window.get(offset, 8)
                magic = buf[pos:pos + 8]
                if magic == MAGIC:
                    report.closed = True
                    report.bytes_read = offset + 8
                    if size > offset + 8:
                        report.problem(f"bytes follow the closing magic at offset {offset + 8}")
                elif len(magic) < 8:
                    report.end = f"file cut inside the closing magic at offset {offset}"
                else:
                    report.problem(f"closing magic wrong after the footer at offset {offset}")
                return

    def _unreadable(self, opcode: int, offset: int, err: Exception) -> None:
        self.report.problem(f"{Opcode(opcode).name} record at offset {offset} is unreadable: "
                            f"{err or type(err).__name__}")

    def _check_crc(self, what: str, field: bytes, computed: int) -> None:
        (expected,) = struct.unpack("<I", field) if len(field) == 4 else (0,)
        if expected == 0:
            return
        if what == "data section":
            self.report.data_crc = "ok" if expected == computed else "bad"
        if expected != computed:
            self.report.problem(f"{what} CRC mismatch (recorded {expected:#010x}, computed "
                                f"{computed:#010x}): bytes of the {what} changed after it "
                                "was written")

    def _take(self, opcode: int, body: bytes) -> None:
        """Take in a top-level record that defines something (the indexes are not needed)."""
        if opcode == Opcode.SCHEMA:
            self._add_schema(Schema.read(_stream(body)))
        elif opcode == Opcode.CHANNEL:
            self._add_channel(Channel.read(_stream(body)))
        elif opcode == Opcode.METADATA:
            self.metadata.append(_metadata_record(body))
        elif opcode == Opcode.HEADER:
            self.library = Header.read(_stream(body)).library
        elif opcode == Opcode.FOOTER:
            Footer.read(_stream(body))

    def _messages(self, data: bytes, offset: int, out: list[RecordedMessage]) -> None:
        """The messages in a run of records, appended to `out` (schema and channel records
        taken in on the way), the chained ones folded into `self.chain` on the way.

        The hot loop of every replay: one unpack gives a message's record header and its own;
        a message is sliced only when delivered or folded, and built (as a plain tuple: a
        NamedTuple's own constructor is a Python call) only when delivered.
        """
        routes, report, append = self._routes, self.report, out.append
        unpack, message, message_op, head = (_MESSAGE_RECORD.unpack_from, RecordedMessage,
                                             _MESSAGE_OP, _MESSAGE_HEAD)
        new = tuple.__new__
        if self.chain is not None:
            parts, seal, pack_head = self.chain.digest.parts, self.chain.seal, pack_header
        counts: dict[int, int] = {}
        first, last = _NO_TIME, -1
        pos, end = 0, len(data)
        full = end - _MESSAGE_RECORD.size  # up to here, a message header fits
        try:
            while pos < end:
                if pos <= full:
                    opcode, length, channel_id, sequence, log_time = unpack(data, pos)
                elif end - pos >= 9:
                    opcode, length = _RECORD.unpack_from(data, pos)
                else:
                    raise ValueError(f"chunk at offset {offset} ends inside a record header")
                start = pos + 9
                pos = start + length
                if pos > end:
                    raise ValueError(f"chunk at offset {offset}: a record runs past its end")
                if opcode == message_op:
                    if length < head:
                        raise ValueError(f"chunk at offset {offset}: message record too short")
                    counts[channel_id] = counts.get(channel_id, 0) + 1
                    if log_time < first:
                        first = log_time
                    if log_time > last:
                        last = log_time
                    route = routes.get(channel_id)
                    if route is None:
                        continue
                    topic, chained, seals = route
                    body = data[start + head:pos]
                    if chained is not None:
                        parts += (chained, pack_head(log_time, length - head), body)
                    elif seals:
                        seal(body)
                    if topic is not None:
                        append(new(message, (topic, log_time, sequence, body)))
                elif opcode == Opcode.SCHEMA:
                    self._add_schema(Schema.read(_stream(data[start:pos])))
                elif opcode == Opcode.CHANNEL:
                    self._add_channel(Channel.read(_stream(data[start:pos])))
        finally:
            for channel_id, n in counts.items():
                info = self.channels.get(channel_id)
                if info is None:
                    self._unknown_channels[channel_id] += n
                    continue
                report.messages += n
                report.topics[info.topic] += n
            if last >= 0:
                report.first_ns = first if report.first_ns is None else min(first, report.first_ns)
                report.last_ns = last if report.last_ns is None else max(last, report.last_ns)

    def _add_schema(self, schema: Schema) -> None:
        self._schemas[schema.id] = schema

    def _add_channel(self, channel: Channel) -> None:
        schema = self._schemas.get(channel.schema_id)
        self.channels[channel.id] = ChannelInfo(
            topic=channel.topic,
            message_encoding=channel.message_encoding,
            schema_name=schema.name if schema else "",
            schema_encoding=schema.encoding if schema else "",
            schema_data=schema.data if schema else b"",
        )
        topic = channel.topic if self.topics is None or channel.topic in self.topics else None
        chained = self.chain is not None and channel.topic in CHAINED_TOPICS
        seals = self.chain is not None and channel.topic == schemas.CYCLE
        self._routes.pop(channel.id, None)
        if topic is not None or chained or seals:
            self._routes[channel.id] = _Route(topic, channel.topic.encode() if chained else None,
                                              seals)


class _Route(NamedTuple):
    """What the walk does with one channel's messages."""

    topic: str | None  #: delivered under this topic (None: filtered out)
    chained: bytes | None  #: folded into the chain, under this topic as hashed
    seals: bool  #: a cycle summary: handed to the chain's `seal`


_CHUNK_HEAD = struct.Struct("<QQQII")  # start and end time, uncompressed size and crc, ...
_U64 = struct.Struct("<Q")


class _Window:
    """The file read through a large buffer, so that records are sliced from memory rather
    than read one by one; it keeps the running CRC of the records walked, too."""

    def __init__(self, stream: IO[bytes]) -> None:
        self.stream = stream  #: positioned after the magic, which the CRC takes in first
        self.buf = b""
        self.base = stream.tell()  #: file offset of buf[0]
        self.in_data = True  #: the CRC running is the data section's (else the summary's)
        self._crc = zlib.crc32(MAGIC)
        self._crc_to = self.base  #: file offset up to which the CRC has taken the bytes in
        self._zstd = zstandard.ZstdDecompressor()

    def get(self, offset: int, n: int) -> tuple[bytes, int]:
        """(buffer, index of `offset` in it) holding `n` bytes from `offset` (fewer at the end
        of the file). The records before `offset` have been walked: the CRC takes them in."""
        pos = offset - self.base
        if pos + n > len(self.buf):
            self.crc(offset)
            self.stream.seek(offset)
            self.buf, self.base, pos = self.stream.read(max(n, _BLOCK)), offset, 0
        return self.buf, pos

    def crc(self, upto: int) -> int:
        """The running CRC up to file offset `upto`, which must be in the buffer."""
        if upto > self._crc_to:
            view = memoryview(self.buf)[self._crc_to - self.base:upto - self.base]
            self._crc = zlib.crc32(view, self._crc)
            self._crc_to = upto
        return self._crc

    def restart_crc(self, offset: int) -> None:
        """The data section ended: the summary CRC starts at `offset`."""
        self.in_data, self._crc, self._crc_to = False, 0, offset

    def chunk_records(self, buf: bytes, start: int, stop: int) -> bytes:
        """The records of the chunk record body `buf[start:stop]`, decompressed and checked
        against its CRC; ValueError when damaged."""
        _, _, size, crc, name_length = _CHUNK_HEAD.unpack_from(buf, start)
        pos = start + _CHUNK_HEAD.size + name_length
        compression = buf[start + _CHUNK_HEAD.size:pos].decode()
        (length,) = _U64.unpack_from(buf, pos)
        if pos + 8 + length > stop:
            raise ValueError(f"chunk data of {length} bytes runs past its record")
        try:
            if compression == "zstd":
                data: bytes = self._zstd.decompress(memoryview(buf)[pos + 8:pos + 8 + length],
                                                    max_output_size=size)
            elif compression == "":
                data = buf[pos + 8:pos + 8 + length]
            else:
                raise ValueError(f"unsupported compression {compression!r}")
        except zstandard.ZstdError as err:
            raise ValueError(f"chunk does not decompress ({err})") from None
        if len(data) != size:
            raise ValueError(f"chunk holds {len(data)} bytes, {size} announced")
        if crc and zlib.crc32(data) != crc:
            raise ValueError("chunk CRC mismatch: its content changed")
        return data


_SUMMARY_ERRORS = (McapError, ValueError, struct.error, OSError, IndexError)


def _summary_groups(stream: IO[bytes], size: int) -> dict[int, SummaryOffset]:
    """The summary's groups by opcode, from the footer's summary offsets: empty when the file
    has no footer (cut by a crash) or no offsets. Raises the _SUMMARY_ERRORS."""
    stream.seek(-(_FOOTER_RECORD + 8), io.SEEK_END)
    tail = stream.read(_FOOTER_RECORD + 8)
    if tail[-8:] != MAGIC or tail[0] != Opcode.FOOTER:
        return {}
    footer = Footer.read(_stream(tail[9:-8]))
    length = size - _FOOTER_RECORD - 8 - footer.summary_offset_start
    if not footer.summary_offset_start or length <= 0:
        return {}
    stream.seek(footer.summary_offset_start)
    groups: dict[int, SummaryOffset] = {}
    for _, body in _iter_records(stream.read(length)):
        entry = SummaryOffset.read(_stream(body))
        groups[entry.group_opcode] = entry
    return groups


def message_counts(path: Path) -> dict[str, int] | None:
    """Messages per topic of a closed recording, from its summary's statistics and channels
    (a few small reads near the end, not the file); None when the file has no summary (cut
    by a crash or a write failure, or not an MCAP file): what it holds is unknown."""
    try:
        with open(path, "rb") as stream:
            groups = _summary_groups(stream, stream.seek(0, io.SEEK_END))
            if Opcode.STATISTICS not in groups or Opcode.CHANNEL not in groups:
                return None
            topics: dict[int, str] = {}
            per_channel: dict[int, int] = {}
            for opcode in (Opcode.CHANNEL, Opcode.STATISTICS):
                group = groups[opcode]
                stream.seek(group.group_start)
                for op, body in _iter_records(stream.read(group.group_length)):
                    if op == Opcode.CHANNEL:
                        channel = Channel.read(_stream(body))
                        topics[channel.id] = channel.topic
                    elif op == Opcode.STATISTICS:
                        per_channel = Statistics.read(_stream(body)).channel_message_counts
    except _SUMMARY_ERRORS:
        return None
    counts: Counter[str] = Counter()
    for channel_id, count in per_channel.items():
        counts[topics.get(channel_id, f"#{channel_id}")] += count
    return dict(counts)


def _iter_records(data: bytes) -> Iterator[tuple[int, bytes]]:
    """(opcode, body) of back-to-back records; ValueError where they do not fit."""
    pos = 0
    while pos < len(data):
        opcode, length = _RECORD.unpack_from(data, pos)
        if pos + 9 + length > len(data):
            raise ValueError("record runs past the end")
        yield opcode, data[pos + 9 : pos + 9 + length]
        pos += 9 + length


def _metadata_record(body: bytes) -> tuple[str, dict[str, str]]:
    """A metadata record's name and map, read as mcap's `Metadata.read` reads them (a
    string cut short by the record's end is kept short; EndOfFile where nothing is left)
    without its stream object and calls per field: a recording holds one per chain head."""
    name, pos = _string(body, 0)
    if pos >= len(body):
        raise EndOfFile()
    (length,) = _unpack_u32(body, pos)
    pos += 4
    end, size, unpack = pos + length, len(body), _unpack_u32
    strings: list[str] = []
    while pos < end or len(strings) % 2:  # keys and values; a key's value, past the end too
        if pos >= size:
            raise EndOfFile()
        (length,) = unpack(body, pos)
        pos += 4
        text = body[pos:pos + length]
        if length and not text:
            raise EndOfFile()
        strings.append(str(text, "utf-8"))
        pos += len(text)
    return name, dict(zip(strings[::2], strings[1::2], strict=True))


_unpack_u32 = struct.Struct("<I").unpack_from


def _string(body: bytes, pos: int) -> tuple[str, int]:
    """The string at `pos` and the position after it, as mcap reads one."""
    if pos >= len(body):
        raise EndOfFile()
    (length,) = _unpack_u32(body, pos)
    text = body[pos + 4:pos + 4 + length]
    if length and not text:
        raise EndOfFile()
    return str(text, "utf-8"), pos + 4 + len(text)


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))
