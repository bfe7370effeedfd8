"""The recorder's files on disk: their names, when the next one starts, which old ones go.

The two rules are pure (`Rotation.due`: is a split due; `Retention.doomed`: given the
closed files with their sizes and what they hold, which to delete), so they are tested
without a recorder and changed in one place; `stored_files` and `prune` are the I/O
around them. The Recorder asks `due` after each cycle end and flush tick, and calls
`prune` once a new file is open.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import structlog

log = structlog.get_logger()

FILE_PREFIX = "cellctl-"
FILE_SUFFIX = ".mcap"
#: a split that is due waits for the cycle in progress, but not beyond this factor
SPLIT_OVERRUN = 1.25


def file_name(t: datetime) -> str:
    """`cellctl-20250102T030405.678Z.mcap`: UTC, so names sort by time."""
    return f"{FILE_PREFIX}{t:%Y%m%dT%H%M%S}.{t.microsecond // 1000:03d}Z{FILE_SUFFIX}"


def recording_files(log_dir: Path) -> list[Path]:
    """The recorder's files in `log_dir`, oldest first."""
    return sorted(log_dir.glob(f"{FILE_PREFIX}*{FILE_SUFFIX}"))


@dataclass(frozen=True)
class Rotation:
    """When the open file is closed and the next one begins: by size or by age."""

    split_bytes: int
    split_seconds: float

    def __post_init__(self) -> None:
        if self.split_bytes <= 0 or self.split_seconds <= 0:
            raise ValueError("split_bytes and split_seconds must be positive")

    def due(self, size: int, age: float, cycle_open: bool) -> bool:
        """Split now? A file of `size` bytes open for `age` seconds splits at either limit;
        a cycle in progress keeps it open (a cycle is not cut across files) up to
        SPLIT_OVERRUN times either limit, so a cycle that never ends cannot grow it forever."""
        due = size >= self.split_bytes or age >= self.split_seconds
        overdue = (size >= SPLIT_OVERRUN * self.split_bytes
                   or age >= SPLIT_OVERRUN * self.split_seconds)
        return due and (not cycle_open or overdue)


@dataclass(frozen=True)
class StoredFile:
    """A closed recording in the log directory, as retention sees it."""

    path: Path
    size: int  #: bytes on disk
    #: holds nothing: no byte was written (what a failed open leaves behind)
    empty: bool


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

        The oldest beyond `keep_files` go (the open file counts as one), then the oldest
        while the rest and the open file, counted at `open_reserve` bytes (its split size),
        would take more than `keep_bytes`. Every file counts, empty or not.
        """
        files = list(closed)
        excess = max(0, len(files) + 1 - self.keep_files)
        doomed, kept = files[:excess], files[excess:]
        if self.keep_bytes is not None:
            total = sum(f.size for f in kept) + open_reserve
            while kept and total > self.keep_bytes:
                total -= kept[0].size
                doomed.append(kept.pop(0))
        return doomed


def stored_files(log_dir: Path, open_file: Path | None) -> list[StoredFile]:
    """The recordings in `log_dir` other than `open_file`, oldest first."""
    found = []
    for path in recording_files(log_dir):
        if path != open_file:
            size = _size(path)
            found.append(StoredFile(path, size, empty=size == 0))
    return found


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:  # gone meanwhile
        return 0


def prune(log_dir: Path, open_file: Path, retention: Retention, open_reserve: int) -> list[Path]:
    """Delete what `retention` dooms in `log_dir` (`open_file` is never a candidate);
    the files deleted. A file that cannot be deleted is logged and left."""
    deleted = []
    for old in retention.doomed(stored_files(log_dir, open_file), open_reserve):
        try:
            old.path.unlink()
        except OSError as err:
            log.warning("recording_delete_failed", path=str(old.path), error=str(err))
            continue
        deleted.append(old.path)
        log.info("recording_deleted_retention", path=str(old.path))
    return deleted
