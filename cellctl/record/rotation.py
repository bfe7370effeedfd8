"""The recorder's files on disk: their names, when the next one starts, which old ones go.

The two rules are pure (`Rotation.due`: is a split due; `Retention.doomed`: given the
closed files with their sizes and what they hold, which to delete), so they are tested
without a recorder and changed in one place; `stored_files` and `prune` are the I/O
around them. The Recorder asks `due` after each cycle end and flush tick, and calls
`prune` once a new file is open (never after a failed open).

What a file holds comes from its own summary (reader.message_counts: the statistics and
channel records near its end, a few small reads, no sidecar that could disagree with the
file): it holds a record when it has a cycle summary, a calibration or a fault. A file
without a summary (cut by a crash) is taken to hold one: only what is known to hold
nothing is sacrificed first.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import structlog

from cellctl.record import schemas
from cellctl.record.reader import message_counts

log = structlog.get_logger()

FILE_PREFIX = "cellctl-"
FILE_SUFFIX = ".mcap"
#: a split that is due waits for the cycle in progress, but not beyond this factor
SPLIT_OVERRUN = 1.25
#: the topics whose messages make a file worth keeping: what an audit or an inquiry reads
HOLDING_TOPICS = frozenset({schemas.CYCLE, schemas.CALIBRATION, schemas.FAULT})


def file_name(t: datetime) -> str:
    """`cellctl-20250102T030405.678Z.mcap`: UTC, so names sort by time."""
    return f"{FILE_PREFIX}{t:%Y%m%dT%H%M%S}.{t.microsecond // 1000:03d}Z{FILE_SUFFIX}"


def recording_files(log_dir: Path) -> list[Path]:
    """The recorder's files in `log_dir`, oldest first."""
    return sorted(log_dir.glob(f"{FILE_PREFIX}*{FILE_SUFFIX}"))


@dataclass(frozen=True)
class Rotation:
    """When the open file is closed and the next one begins: by size, age or chunk count.

    The chunk count bounds the writer's memory: the MCAP writer keeps the open file's chunk
    index (one entry per chunk) until it writes the summary at close."""

    split_bytes: int
    split_seconds: float
    split_chunks: int = 2**62

    def __post_init__(self) -> None:
        if self.split_bytes <= 0 or self.split_seconds <= 0 or self.split_chunks <= 0:
            raise ValueError("split_bytes, split_seconds and split_chunks must be positive")

    def due(self, size: int, age: float, cycle_open: bool, chunks: int = 0) -> bool:
        """Split now? A file of `size` bytes and `chunks` chunks open for `age` seconds splits
        at any limit; a cycle in progress keeps it open (a cycle is not cut across files) up
        to SPLIT_OVERRUN times a limit, so a cycle that never ends cannot grow it forever."""
        due = (size >= self.split_bytes or age >= self.split_seconds
               or chunks >= self.split_chunks)
        overdue = (size >= SPLIT_OVERRUN * self.split_bytes
                   or age >= SPLIT_OVERRUN * self.split_seconds
                   or chunks >= SPLIT_OVERRUN * self.split_chunks)
        return due and (not cycle_open or overdue)


@dataclass(frozen=True)
class StoredFile:
    """A closed recording in the log directory, as retention sees it."""

    path: Path
    size: int  #: bytes on disk
    #: holds a cycle summary, a calibration or a fault (or may: a file cut without summary)
    holds: bool = True

    @property
    def empty(self) -> bool:
        """No byte at all: debris of a failed open (before issue 11 the writer left these)."""
        return self.size == 0


@dataclass(frozen=True)
class Retention:
    """How much recording the log directory keeps: a number of files and, optionally, bytes."""

    keep_files: int
    keep_bytes: int | None = None

    def __post_init__(self) -> None:
        if self.keep_files < 1:
            raise ValueError("keep_files must be positive")

    def doomed(self, closed: Sequence[StoredFile], open_reserve: int) -> list[StoredFile]:
        """The files to delete, oldest first, from the closed files `closed` (oldest first).

        Empty files (0 bytes) always go. Then files go beyond `keep_files` (the open file
        counts as one), then while the rest and the open file, counted at `open_reserve`
        bytes (its split size), would take more than `keep_bytes`; in both, the files that
        hold nothing go first (oldest first), then the oldest that hold a record. So files
        that hold nothing never push out one that holds a cycle or a calibration.
        """
        files = [f for f in closed if not f.empty]
        doomed = [f for f in closed if f.empty]
        order = [f for f in files if not f.holds] + [f for f in files if f.holds]
        excess = max(0, len(order) + 1 - self.keep_files)
        doomed, kept = doomed + order[:excess], order[excess:]
        if self.keep_bytes is not None:
            total = sum(f.size for f in kept) + open_reserve
            while kept and total > self.keep_bytes:
                total -= kept[0].size
                doomed.append(kept.pop(0))
        rank = {f.path: i for i, f in enumerate(closed)}
        return sorted(doomed, key=lambda f: rank[f.path])


def stored_files(log_dir: Path, open_file: Path | None) -> list[StoredFile]:
    """The recordings in `log_dir` other than `open_file`, oldest first, with what they hold."""
    found = []
    for path in recording_files(log_dir):
        if path != open_file:
            size = _size(path)
            found.append(StoredFile(path, size, holds=size > 0 and holds_record(path)))
    return found


def holds_record(path: Path) -> bool:
    """Whether a closed file holds a cycle, a calibration or a fault, from its summary;
    True when it has none (cut by a crash: what it holds is unknown, so it is kept)."""
    counts = message_counts(path)
    return counts is None or any(counts.get(topic, 0) for topic in HOLDING_TOPICS)


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:  # gone meanwhile
        return 0


def prune(log_dir: Path, open_file: Path, retention: Retention, open_reserve: int,
          before_delete: Callable[[Path], object] | None = None) -> list[Path]:
    """Delete what `retention` dooms in `log_dir` (`open_file` is never a candidate);
    the files deleted. A file that cannot be deleted is logged and left. `before_delete`
    sees each file before it goes (the recorder's chain reads its last head)."""
    deleted = []
    for old in retention.doomed(stored_files(log_dir, open_file), open_reserve):
        if before_delete is not None:
            before_delete(old.path)
        try:
            old.path.unlink()
        except OSError as err:
            log.warning("recording_delete_failed", path=str(old.path), error=str(err))
            continue
        deleted.append(old.path)
        log.info("recording_deleted_retention", path=str(old.path))
    return deleted
