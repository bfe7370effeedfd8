"""The words cellctl prints for people: recordings, help texts, the log's colours."""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import pytest
import structlog
from mcap.reader import make_reader
from test_replay import config, recording  # noqa: F401  (the module's recording fixture)

from cellctl.audit.replay import ReplayResult, totals
from cellctl.cli import main
from cellctl.commands import sim as sim_command
from cellctl.logs import configure_logging
from cellctl.record.reader import ReadReport


def test_a_report_reads_as_english() -> None:
    report = ReadReport(Path("x.mcap"), size=10)
    assert report.describe().startswith("x.mcap: NOT CLOSED; read 0 of 10 bytes")
    report.end = "cut short in a chunk at offset 8"
    assert "NOT CLOSED (cut short in a chunk at offset 8)" in report.describe()
    report.problem("chunk at offset 8: CRC mismatch")
    assert "DAMAGED (1 problem):" in report.describe()
    assert totals(ReplayResult(rows=[], files=[], problems=[], notes=[]))[0] == "0 cycles: none"


def test_a_flipped_byte_inside_a_chunk_is_named_and_recover_counts_the_lost_messages(
        recording: Path, tmp_path: Path,  # noqa: F811
        capsys: pytest.CaptureFixture[str]) -> None:
    data = bytearray(recording.read_bytes())
    with open(recording, "rb") as stream:  # the chunk reaching past a third of the file
        summary = make_reader(stream).get_summary()
    assert summary is not None
    chunk = next(c for c in summary.chunk_indexes
                 if c.chunk_start_offset + c.chunk_length > len(data) // 3)
    data[chunk.chunk_start_offset + chunk.chunk_length - 20] ^= 0xFF  # in its records
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(data)
    assert main(["info", "--scan", str(damaged)]) == 1
    out = capsys.readouterr().out
    assert "outside the chunks" not in out and "DAMAGE" in out
    assert main(["recover", str(damaged), str(tmp_path / "copy.mcap")]) == 0
    line = capsys.readouterr().out.splitlines()[0]
    assert "its index lists" in line and " lost)" in line and "(0 lost)" not in line


def test_info_of_a_cut_recording_has_no_dangling_separator(
        recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:  # noqa: F811
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recording.read_bytes()[:-5000])
    assert main(["info", str(cut)]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert "no footer: the recorder did not close the file" in first
    assert not first.rstrip().endswith(";") and "()" not in first


def test_sim_log_level_is_taken_before_and_after_the_machine_name() -> None:
    parser = argparse.ArgumentParser()
    sim_command.add_arguments(parser)
    assert parser.parse_args(["robot", "--log-level", "debug"]).log_level == "debug"
    assert parser.parse_args(["--log-level", "warning", "robot"]).log_level == "warning"
    assert parser.parse_args(["robot"]).log_level == "info"


def test_sim_help_speaks_to_a_plc_or_robot_programmer(
        capsys: pytest.CaptureFixture[str]) -> None:
    for machine in ("plc", "robot", "mocap"):
        with pytest.raises(SystemExit):
            main(["sim", machine, "--help"])
        text = capsys.readouterr().out
        for developer_word in ("StreamSim", "add_cli", "run_cli", "so tests", "Sim("):
            assert developer_word not in text, (machine, developer_word)
        assert "docs/contracts.md" in text and "(default" in text
    with pytest.raises(SystemExit):
        main(["sim", "mocap", "--help"])
    assert "Qualisys" in capsys.readouterr().out  # --protocol says what each one is


@pytest.mark.parametrize(("no_color", "coloured"), [("1", False), ("", True)])
def test_no_color_turns_the_readable_log_colours_off(
        monkeypatch: pytest.MonkeyPatch, no_color: str, coloured: bool) -> None:
    if no_color:
        monkeypatch.setenv("NO_COLOR", no_color)
    else:
        monkeypatch.delenv("NO_COLOR", raising=False)
    out = io.StringIO()
    configure_logging("info", json=False, stream=out)
    try:
        structlog.get_logger().info("plc_command", command="START")
    finally:
        configure_logging("info", json=True)
    assert ("\x1b[" in out.getvalue()) is coloured
