"""The split and retention rules of the recorder's files, without a recorder (the recorder's
own tests, in test_record.py, check them end to end on real recordings)."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import pytest

from cellctl.record.rotation import (
    Retention,
    Rotation,
    StoredFile,
    file_name,
    prune,
    recording_files,
    stored_files,
)

KB = 1000


def files(*sizes: int) -> list[StoredFile]:
    """Closed files, oldest first, of these sizes."""
    return [StoredFile(Path(f"f{i}.mcap"), size, empty=size == 0) for i, size in enumerate(sizes)]


def names(doomed: list[StoredFile]) -> list[str]:
    return [f.path.name for f in doomed]


def test_a_split_is_due_at_either_limit() -> None:
    rule = Rotation(split_bytes=100 * KB, split_seconds=60.0)
    assert not rule.due(99 * KB, 59.0, cycle_open=False)
    assert rule.due(100 * KB, 0.0, cycle_open=False)
    assert rule.due(0, 60.0, cycle_open=False)


def test_a_cycle_in_progress_holds_the_split_until_the_overrun() -> None:
    rule = Rotation(split_bytes=100 * KB, split_seconds=60.0)
    assert not rule.due(124 * KB, 0.0, cycle_open=True)
    assert not rule.due(0, 74.0, cycle_open=True)
    assert rule.due(125 * KB, 0.0, cycle_open=True)  # 1.25 x: split even inside a cycle
    assert rule.due(0, 75.0, cycle_open=True)
    assert not rule.due(99 * KB, 59.0, cycle_open=True)


@pytest.mark.parametrize("kwargs", [{"split_bytes": 0, "split_seconds": 1.0},
                                    {"split_bytes": 1, "split_seconds": 0.0}])
def test_rotation_limits_must_be_positive(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="must be positive"):
        Rotation(**kwargs)  # type: ignore[arg-type]


def test_retention_by_count_keeps_the_newest_and_counts_the_open_file() -> None:
    closed = files(10, 10, 10, 10, 10)
    assert names(Retention(keep_files=3).doomed(closed, open_reserve=10)) == ["f0.mcap",
                                                                               "f1.mcap", "f2.mcap"]
    assert Retention(keep_files=6).doomed(closed, open_reserve=10) == []
    assert names(Retention(keep_files=1).doomed(closed, open_reserve=10)) == [
        f"f{i}.mcap" for i in range(5)]


def test_retention_by_bytes_counts_the_open_file_at_its_split_size() -> None:
    """Five closed files of 100 kB and the open one at 100 kB: 600 kB against 400 kB."""
    closed = files(*[100 * KB] * 5)
    rule = Retention(keep_files=500, keep_bytes=400 * KB)
    assert names(rule.doomed(closed, open_reserve=100 * KB)) == ["f0.mcap", "f1.mcap"]
    assert names(rule.doomed(closed, open_reserve=400 * KB)) == [f"f{i}.mcap" for i in range(5)]
    assert rule.doomed(files(300 * KB), open_reserve=100 * KB) == []  # exactly the limit


def test_retention_applies_the_count_first_then_the_bytes() -> None:
    closed = files(50 * KB, 300 * KB, 100 * KB, 100 * KB)
    rule = Retention(keep_files=4, keep_bytes=350 * KB)
    # the count takes f0; f1 + f2 + f3 + 100 kB open = 600 kB: f1 goes, then 300 kB fits
    assert names(rule.doomed(closed, open_reserve=100 * KB)) == ["f0.mcap", "f1.mcap"]


def test_today_an_empty_file_counts_like_any_other() -> None:
    """The rule that issue 11 changes: files that hold nothing still count toward
    keep_files, so they push out the oldest file even when it holds cycles."""
    closed = files(100 * KB, 0, 0)
    assert names(Retention(keep_files=3).doomed(closed, open_reserve=0)) == ["f0.mcap"]


def test_keep_files_must_be_positive() -> None:
    with pytest.raises(ValueError, match="keep_files"):
        Retention(keep_files=0)


def test_prune_deletes_the_doomed_files_and_never_the_open_one(tmp_path: Path) -> None:
    paths = [tmp_path / file_name(datetime(2026, 1, day, tzinfo=UTC)) for day in range(1, 6)]
    for path in paths[:-1]:
        path.write_bytes(b"\0" * 10)
    paths[-1].write_bytes(b"")  # the open file, named newest
    (tmp_path / "notes.mcap").write_bytes(b"\0")  # not the recorder's: never touched
    assert [f.path for f in stored_files(tmp_path, paths[-1])] == paths[:-1]
    assert [f.empty for f in stored_files(tmp_path, None)] == [False] * 4 + [True]
    deleted = prune(tmp_path, paths[-1], Retention(keep_files=2), open_reserve=0)
    assert deleted == paths[:3]
    assert recording_files(tmp_path) == paths[3:]
    assert (tmp_path / "notes.mcap").exists()
    assert prune(tmp_path, paths[-1], Retention(keep_files=1), open_reserve=0) == [paths[3]]
    assert recording_files(tmp_path) == [paths[-1]]
