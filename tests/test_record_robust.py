"""Issue 11, the recorder side: a full disk (a real small tmpfs) leaves no empty files and
retention keeps the files that hold the record; replay of a directory with an empty and a
damaged file; the robot link summary instead of PING/PONG lines; the split by chunk count."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pytest
from synthetic import SyntheticCell, example_config
from test_runtime_health import disk, fill, free  # noqa: F401 - `disk` is a fixture

from cellctl.audit.replay import replay, totals
from cellctl.cli import main
from cellctl.record import Recorder, RecorderState, RunMetadata, schemas, writer
from cellctl.record.reader import RecordingReader, message_counts
from cellctl.record.rotation import recording_files


def metadata() -> RunMetadata:
    config = example_config()
    return RunMetadata.for_run(config.config_text, config.recipes_json())


def wait_for(test: Callable[[], bool], what: str, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not test():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.02)


def fail_writes(recorder: Recorder) -> None:
    """Events until a flush meets the full disk (the last page of a file may still take a
    few bytes)."""
    for i in range(20_000):
        recorder.plc("out", {"state": 2, "status": i, "pad": "x" * 200})
        if i % 100 == 99:
            time.sleep(0.01)
            if recorder.health.state is RecorderState.FAILED:
                return
    wait_for(lambda: recorder.health.state is RecorderState.FAILED, "the recorder fails")


def cycles_in(path: Path) -> int:
    return sum(1 for m in RecordingReader(path, topics={schemas.CYCLE}))


# --- a full disk ------------------------------------------------------------------------


def test_a_full_disk_leaves_no_files_and_retention_keeps_the_calibration_and_cycles(
        disk: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: F811 - the fixture
    """The issue's scenario: keep_files = 3, a file with the calibration and 5 fsynced
    cycles, then a full disk for many retries (the open retried at the flush tick, events or
    not): no file appears, and once space is back the first successful open keeps the
    good file."""
    monkeypatch.setattr(writer, "_RETRY_OPEN_SECONDS", (0.05, 0.2))  # 25 s of retries, fast
    log_dir = disk / "logs"
    recorder = Recorder(log_dir, metadata(), retention_files=3, flush_seconds=0.05)
    with recorder:
        cell = SyntheticCell(recorder, example_config())
        cell.calibrate()
        for code in (101, 102, 103, 101, 102):
            cell.cycle(code, "ok")
        assert recorder.drain()
        good = recorder.path
        assert good is not None
        filler = fill(disk)
        fail_writes(recorder)
        failures = recorder.health.failures
        wait_for(lambda: recorder.health.failures >= failures + 10, "ten failed opens")
        assert recording_files(log_dir) == [good], "a failed open left a file behind"
        filler.unlink()
        free(disk)
        wait_for(lambda: recorder.health.ok, "the record comes back without an event")
        assert recorder.path != good
        cell.cycle(104, "ok")
    files = recording_files(log_dir)
    assert good in files and len(files) == 2
    assert cycles_in(good) == 5, "the cycles fsynced before the disk filled are kept"
    result = replay(files)
    assert [r.kind for r in result.rows].count("calibration") == 1
    assert len(result.rows) == 7 and not any(f.damaged for f in result.files)


def test_a_write_failure_cuts_the_file_back_to_its_last_whole_chunk(
        disk: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: F811
    monkeypatch.setattr(writer, "_RETRY_OPEN_SECONDS", (10.0, 10.0))  # no reopen meanwhile
    recorder = Recorder(disk / "logs", metadata(), flush_seconds=0.05)
    with recorder:
        cell = SyntheticCell(recorder, example_config())
        cell.calibrate()
        cell.cycle(101, "ok")
        assert recorder.drain()
        path = recorder.path
        assert path is not None
        fill(disk)
        fail_writes(recorder)
    reader = RecordingReader(path)
    messages = list(reader)
    assert not reader.report.damaged and not reader.report.closed  # a cut file, not damage
    assert reader.report.size == reader.report.bytes_read
    assert sum(m.topic == schemas.CYCLE for m in messages) == 1


def test_a_file_that_held_nothing_is_removed_when_its_write_fails(
        disk: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: F811
    monkeypatch.setattr(writer, "_RETRY_OPEN_SECONDS", (10.0, 10.0))
    recorder = Recorder(disk / "logs", metadata(), flush_seconds=0.05)
    with recorder:
        fill(disk)
        fail_writes(recorder)
        wait_for(lambda: recording_files(disk / "logs") == [], "the file that held nothing goes")
        time.sleep(0.3)  # retries (none due for 10 s) and ticks leave nothing either
        assert recording_files(disk / "logs") == []


# --- retention reads what a file holds ----------------------------------------------------


def test_a_closed_file_says_what_it_holds_from_its_summary(tmp_path: Path) -> None:
    with Recorder(tmp_path / "idle", metadata()) as idle:
        idle.plc("out", {"state": 2})
    with Recorder(tmp_path / "cycles", metadata()) as recorder:
        cell = SyntheticCell(recorder, example_config())
        cell.calibrate()
        cell.cycle(101, "ok")
    assert idle.path is not None and recorder.path is not None
    idle_counts = message_counts(idle.path)
    assert idle_counts is not None and schemas.CYCLE not in idle_counts
    counts = message_counts(recorder.path)
    assert counts is not None and counts[schemas.CYCLE] == 1
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorder.path.read_bytes()[:4000])
    assert message_counts(cut) is None  # no summary: unknown


# --- replay of a directory with debris -----------------------------------------------------


def test_replay_of_a_directory_with_an_empty_and_a_damaged_file_replays_the_rest(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log_dir = tmp_path / "logs"
    with Recorder(log_dir, metadata()) as recorder:
        cell = SyntheticCell(recorder, example_config())
        cell.calibrate()
        cell.cycle(101, "ok")
        cell.cycle(102, "ok")
    assert recorder.path is not None
    empty = log_dir / "cellctl-20000101T000000.000Z.mcap"
    empty.write_bytes(b"")
    damaged = log_dir / "cellctl-20000101T000001.000Z.mcap"
    damaged.write_bytes(b"\x89MCAP0\r\n" + b"\xff" * 500)
    for args in ([str(log_dir)], [str(p) for p in sorted(log_dir.iterdir())]):
        assert main(["replay", *args]) == 1
        out = capsys.readouterr().out
        assert "3 cycles: 3 verified" in out, out
        assert f"{empty}: NOT CLOSED" in out and "empty (0 bytes)" in out
        assert f"{damaged}: NOT CLOSED" in out and "DAMAGED" in out
        assert "AUDIT FAILED" in out
    assert empty.exists() and damaged.exists()  # the audit deletes nothing


# --- the robot link summary -----------------------------------------------------------------


def robot_lines(recorder: Recorder) -> None:
    t = 1_000_000_000_000
    for seq in range(1, 11):
        recorder.robot_line(None, "tx", f"PING {seq}", t_ns=t)
        recorder.robot_line(None, "rx", f"PONG {seq}", t_ns=t + seq * 1_000_000)  # seq ms
        t += 500_000_000
    recorder.robot_line("c1", "tx", "MOVE 11 1 2 3 4 5 6", t_ns=t)
    recorder.robot_line("c1", "rx", "ACK 11", t_ns=t + 1)


def test_ping_and_pong_become_a_link_summary(tmp_path: Path) -> None:
    with Recorder(tmp_path, metadata()) as recorder:
        robot_lines(recorder)
    assert recorder.path is not None
    messages = list(RecordingReader(recorder.path))
    lines = [m.json()["line"] for m in messages if m.topic == schemas.ROBOT_LINES]
    assert lines == ["MOVE 11 1 2 3 4 5 6", "ACK 11"]
    [link] = [m.json() for m in messages if m.topic == schemas.ROBOT_LINK]
    assert (link["pings"], link["pongs"]) == (10, 10)
    assert link["worst_round_trip_s"] == pytest.approx(0.010)
    assert link["since_ns"] == 1_000_000_000_000


def test_the_debug_key_records_every_robot_line(tmp_path: Path) -> None:
    with Recorder(tmp_path, metadata(), every_robot_line=True) as recorder:
        robot_lines(recorder)
    assert recorder.path is not None
    messages = list(RecordingReader(recorder.path))
    lines = [m.json()["line"] for m in messages if m.topic == schemas.ROBOT_LINES]
    assert len(lines) == 22 and lines[:2] == ["PING 1", "PONG 1"]
    assert not any(m.topic == schemas.ROBOT_LINK for m in messages)


def test_a_link_summary_is_written_each_period(tmp_path: Path) -> None:
    with Recorder(tmp_path, metadata(), flush_seconds=0.05,
                  link_summary_seconds=0.2) as recorder:
        for seq in range(12):
            recorder.robot_line(None, "tx", f"PING {seq}")
            recorder.robot_line(None, "rx", f"PONG {seq}")
            time.sleep(0.05)
    assert recorder.path is not None
    links = [m.json() for m in RecordingReader(recorder.path, topics={schemas.ROBOT_LINK})]
    assert len(links) >= 2
    assert sum(link["pings"] for link in links) == 12


# --- the split by chunk count ---------------------------------------------------------------


def test_files_split_at_the_chunk_count(tmp_path: Path) -> None:
    with Recorder(tmp_path, metadata(), split_chunks=4) as recorder:
        cell = SyntheticCell(recorder, example_config())
        cell.calibrate()
        for code in (101, 102, 103, 101, 102, 103, 101, 102):
            cell.cycle(code, "ok")  # a chunk at each cycle end at least
    files = recording_files(tmp_path)
    assert len(files) >= 3
    result = replay(files)
    assert len(result.rows) == 9 and result.ok, totals(result)


def test_a_period_ends_at_the_log_time_of_a_line_after_it(tmp_path: Path) -> None:
    """150 s of keep-alive (log times) every 0.5 s: a summary at 60 s, at 120 s, and the
    rest at the close; every PING counted once."""
    t0 = 2_000_000_000_000
    with Recorder(tmp_path, metadata()) as recorder:
        for seq in range(300):
            t = t0 + seq * 500_000_000
            recorder.robot_line(None, "tx", f"PING {seq}", t_ns=t)
            recorder.robot_line(None, "rx", f"PONG {seq}", t_ns=t + 3_000_000)
    assert recorder.path is not None
    links = [m.json() for m in RecordingReader(recorder.path, topics={schemas.ROBOT_LINK})]
    assert [link["pings"] for link in links] == [120, 120, 60]
    assert [link["since_ns"] - t0 for link in links[:2]] == [0, 60 * 10**9]
    assert all(link["worst_round_trip_s"] == pytest.approx(0.003) for link in links)


def test_the_first_open_deletes_the_debris_and_keeps_the_file_with_the_record(
        tmp_path: Path) -> None:
    """What an older recorder left after 25 s of full disk (keep_files = 3): the file with
    the calibration and cycles, then empty files and a file that holds no record."""
    with Recorder(tmp_path, metadata()) as recorder:
        cell = SyntheticCell(recorder, example_config())
        cell.calibrate()
        for code in (101, 102, 103, 101, 102):
            cell.cycle(code, "ok")
    good = recorder.path
    assert good is not None
    time.sleep(0.01)
    with Recorder(tmp_path, metadata()) as idle:
        idle.plc("out", {"state": 2})
    empties = [tmp_path / f"cellctl-2999010{i}T000000.000Z.mcap" for i in range(1, 6)]
    for path in empties:
        path.write_bytes(b"")
    with Recorder(tmp_path, metadata(), retention_files=3) as recorder:
        pass
    assert recording_files(tmp_path) == sorted([good, idle.path, recorder.path])
    with Recorder(tmp_path, metadata(), retention_files=2) as last:
        pass
    # the one being written and the oldest, with the record: the two that hold none went
    assert recording_files(tmp_path) == sorted([good, last.path])
