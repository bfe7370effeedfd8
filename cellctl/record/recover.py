"""A clean, indexed copy of whatever can be read from a cut or damaged recording.

The copy has the same channels, schemas and metadata, every readable message,
a footer with summary and index (so any MCAP tool, Foxglove included, opens it
quickly), and one more metadata record, `cellctl.recovered`, saying what the
source was and what was lost.
"""

from __future__ import annotations

import os
from datetime import UTC, datetime
from pathlib import Path

from mcap.writer import CompressionType, Writer

from cellctl import __version__
from cellctl.record import schemas
from cellctl.record.reader import ReadReport, RecordingReader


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
            writer.start(profile="", library=f"cellctl {__version__} (recover)")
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
