"""What a recording holds, from its summary section alone when it has one.

A closed file's footer points at statistics (message counts per channel, time
span), channel definitions and a metadata index, so its span, cycle and fault
counts and run metadata come from there. A file without a footer (cut, or still
being written) is scanned instead, and the result says so. Either way every CRC
(chunks, data section, summary) is checked: a walk of the records, cheap next to
what a replay does, so that a changed byte is never reported as a clean file.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import SeekingReader

from cellctl.record import schemas
from cellctl.record.metadata import RunMetadata
from cellctl.record.reader import MAGIC, RecordingReader


@dataclass
class FileInfo:
    path: Path
    size: int
    indexed: bool  #: read from the summary; False: scanned (see `scan_note`)
    scan_note: str = ""
    first_ns: int | None = None
    last_ns: int | None = None
    messages: int = 0
    chunks: int = 0
    topics: dict[str, int] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def recovered(self) -> dict[str, str] | None:
        """The damage record of a copy written by `cellctl recover`, else None."""
        return self.metadata.get(schemas.RECOVERED_METADATA)

    @property
    def status(self) -> str:
        """Who closed the file and what was checked, in words."""
        if self.recovered is not None:
            source = self.recovered.get("source", "?")
            return (f"indexed, a copy written by cellctl recover from {source} "
                    "(not the recorder's own file; see `recovered` below)")
        if schemas.RUN_METADATA not in self.metadata:
            return ("indexed" if self.indexed else self.scan_note) + (
                ": NOT A CELLCTL RECORDING (no run metadata: cellctl did not write it)")
        if self.indexed:
            return ("indexed (closed by the recorder), CRCs checked" if not self.problems
                    else "indexed, but DAMAGED (see below)")
        return self.scan_note

    @property
    def cycles(self) -> int:
        return self.topics.get(schemas.CYCLE, 0)

    @property
    def faults(self) -> int:
        return self.topics.get(schemas.FAULT, 0)

    def run(self) -> RunMetadata | None:
        data = self.metadata.get(schemas.RUN_METADATA)
        try:
            return RunMetadata.from_mcap(data) if data is not None else None
        except ValueError as err:
            self.problems.append(str(err))
            return None

    def to_dict(self) -> dict[str, Any]:
        run = self.run()
        return {
            "path": str(self.path), "size": self.size, "indexed": self.indexed,
            "scan_note": self.scan_note, "first_ns": self.first_ns, "last_ns": self.last_ns,
            "messages": self.messages, "chunks": self.chunks, "cycles": self.cycles,
            "faults": self.faults, "topics": self.topics,
            "software_version": run.software_version if run else None,
            "host": run.host if run else None,
            "config_sha256": run.config_sha256 if run else None,
            "recipes_sha256": run.recipes_sha256 if run else None,
            "calibration": run.calibration if run else None,
            "format_version": run.format_version if run else None,
            "status": self.status,
            "recovered": self.recovered,
            "metadata_records": sorted(self.metadata),
            "problems": self.problems,
        }


def file_info(path: Path, scan: bool = False) -> FileInfo:
    """Summary-based info; scans when there is no usable summary or `scan` is asked. Every
    CRC is checked in both cases (the records are walked), and a summary that disagrees
    with the records it indexes is a problem."""
    walked = _from_scan(path, "scanned on request")
    if scan:
        return walked
    try:
        info = _from_summary(path)
    except (McapError, ValueError, struct.error, OSError, KeyError) as err:
        walked.scan_note = "; ".join(filter(None, (
            f"no usable summary ({err or type(err).__name__}): scanned the file",
            walked.scan_note.partition("; ")[2])))
        return walked
    info.problems = walked.problems
    if not walked.problems and info.messages != walked.messages:
        info.problems.append(f"the summary counts {info.messages} messages, the records hold "
                             f"{walked.messages}")
    return info


def _from_summary(path: Path) -> FileInfo:
    with open(path, "rb") as stream:
        if stream.read(len(MAGIC)) != MAGIC:
            raise ValueError("the file is empty" if not stream.tell() else
                             "not an MCAP file: it does not start with the MCAP magic")
        stream.seek(-len(MAGIC), io.SEEK_END)
        if stream.read(len(MAGIC)) != MAGIC:
            raise ValueError("no footer: the recorder did not close the file")
        stream.seek(0)
        reader = SeekingReader(stream)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            raise ValueError("the file has no statistics")
        stats = summary.statistics
        info = FileInfo(path, path.stat().st_size, indexed=True,
                        first_ns=stats.message_start_time if stats.message_count else None,
                        last_ns=stats.message_end_time if stats.message_count else None,
                        messages=stats.message_count, chunks=stats.chunk_count)
        for channel_id, count in stats.channel_message_counts.items():
            topic = summary.channels[channel_id].topic
            info.topics[topic] = info.topics.get(topic, 0) + count
        for record in reader.iter_metadata():
            info.metadata.setdefault(record.name, record.metadata)
    return info


def _from_scan(path: Path, note: str) -> FileInfo:
    reader = RecordingReader(path, topics=())
    for _ in reader:
        pass
    report = reader.report
    info = FileInfo(path, report.size, indexed=False,
                    scan_note="; ".join(filter(None, (
                        note, "closed" if report.closed else report.end))),
                    first_ns=report.first_ns, last_ns=report.last_ns, messages=report.messages,
                    chunks=report.chunks, topics=dict(report.topics),
                    problems=list(report.problems))
    for name, data in reader.metadata:
        info.metadata.setdefault(name, data)
    return info
