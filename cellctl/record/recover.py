"""A clean, indexed copy of whatever can be read from a cut or damaged recording.

The copy has the same channels, schemas and metadata, every readable message,
a footer with summary and index (so any MCAP tool, Foxglove included, opens it
quickly), and one more metadata record, `cellctl.recovered`, saying what the
source was and what was lost.
"""

from __future__ import annotations

import os
import struct
from datetime import UTC, datetime
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.writer import CompressionType, Writer

from cellctl import __version__
from cellctl.record import schemas
from cellctl.record.reader import MAGIC, ReadReport, RecordingReader

#: the end of the library string in the header of every copy `recover` writes
_LIBRARY_MARK = " (recover)"
_HEADER_OPCODE = 0x01


class NothingToRecover(ValueError):
    """The source holds no metadata and no message: a copy would be an empty recording."""


def recover(source: Path, target: Path) -> ReadReport:
    """Copy what `source` holds to `target` (created; never overwritten); the read report.
    Raises NothingToRecover, writing nothing, when there is nothing to copy."""
    if target.exists():
        raise FileExistsError(f"{target}: exists, will not overwrite")
    reader = RecordingReader(source)
    tmp = target.with_name(f".{target.name}.part")
    try:
        with open(tmp, "wb") as stream:
            writer = Writer(stream, compression=CompressionType.ZSTD, enable_crcs=True,
                            enable_data_crcs=True)
            writer.start(profile="", library=f"cellctl {__version__}{_LIBRARY_MARK}")
            channels: dict[str, int] = {}
            schema_ids: dict[tuple[str, bytes], int] = {}
            copied = 0
            for msg in reader:
                for name, data in reader.metadata[copied:]:
                    writer.add_metadata(name, data)
                copied = len(reader.metadata)
                if msg.topic not in channels:
                    info = next(c for c in reader.channels.values() if c.topic == msg.topic)
                    key = (info.schema_name, info.schema_data)
                    if key not in schema_ids:
                        schema_ids[key] = writer.register_schema(
                            info.schema_name, info.schema_encoding, info.schema_data)
                    channels[msg.topic] = writer.register_channel(
                        msg.topic, info.message_encoding, schema_ids[key])
                writer.add_message(channels[msg.topic], log_time=msg.log_time, data=msg.data,
                                   publish_time=msg.log_time, sequence=msg.sequence)
            report = reader.report
            if not reader.metadata and not report.messages:
                raise NothingToRecover(f"{source}: nothing readable (no metadata, no message): "
                                       + (report.end or "; ".join(report.problems)))
            for name, data in reader.metadata[copied:]:
                writer.add_metadata(name, data)
            writer.add_metadata(schemas.RECOVERED_METADATA, {
                "source": str(source),
                "source_bytes": str(report.size),
                "bytes_read": str(report.bytes_read),
                "messages": str(report.messages),
                "source_closed": str(report.closed).lower(),
                "end": report.end,
                "problems": "; ".join(report.problems),
                "recovered_utc": datetime.now(UTC).isoformat(),
            })
            writer.finish()
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    return reader.report


def recovered_from(metadata: dict[str, str]) -> str:
    """A `cellctl.recovered` record in words: the source and what reading it lost."""
    read, size = metadata.get("bytes_read", "?"), metadata.get("source_bytes", "?")
    lost = [text for text in (metadata.get("end", ""), metadata.get("problems", "")) if text]
    return (f"recovered copy of {metadata.get('source', '?')} ({read} of {size} bytes read"
            + (f"; {'; '.join(lost)}" if lost else "") + ")")


def copy_record(path: Path) -> dict[str, str] | None:
    """The `cellctl.recovered` record of a copy `recover` wrote, None for any other file.

    Its header says who wrote the file (a few bytes: every recording is asked), and a
    copy's record is written after its messages, so it is read through the copy's
    metadata index (the whole file only when that index is unreadable)."""
    try:
        with open(path, "rb") as stream:
            head = stream.read(4096)
            if not _library(head).endswith(_LIBRARY_MARK):
                return None
            stream.seek(0)
            try:
                records = [(m.name, dict(m.metadata))
                           for m in SeekingReader(stream).iter_metadata()]
            except (McapError, struct.error, ValueError, EOFError):
                reader = RecordingReader(path, topics=())
                for _ in reader.batches():
                    pass
                records = reader.metadata
    except OSError:
        return None  # the replay that follows says why the file cannot be read
    return next((data for name, data in records if name == schemas.RECOVERED_METADATA), None)


def _library(head: bytes) -> str:
    """The library string of the MCAP header at the start of `head` ('' when there is none)."""
    try:
        if head[:8] != MAGIC or head[8] != _HEADER_OPCODE:
            return ""
        profile = struct.unpack_from("<I", head, 17)[0]
        size = struct.unpack_from("<I", head, 21 + profile)[0]
        return head[25 + profile: 25 + profile + size].decode("utf-8", "replace")
    except (IndexError, struct.error):
        return ""
