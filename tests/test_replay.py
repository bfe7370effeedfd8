"""`cellctl replay`, `info`, `recover`: verdicts, filters, exports and exit codes on real files."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from synthetic import SyntheticCell, example_config

from cellctl.audit.replay import Filters, expand_paths, replay
from cellctl.audit.verify import Verdict
from cellctl.cli import main
from cellctl.config import CellConfig
from cellctl.faults import CalibrationInvalid
from cellctl.record import Recorder, RunMetadata
from cellctl.solver import calibrate


@pytest.fixture(scope="module")
def config() -> CellConfig:
    return example_config()


def metadata(config: CellConfig, **changes: Any) -> RunMetadata:
    return dataclasses.replace(RunMetadata.for_run(config.config_text, config.recipes_json()),
                               **changes)


Script = Callable[[SyntheticCell], None]


def recorded(path: Path, config: CellConfig, script: Script, **changes: Any) -> Path:
    with Recorder(path, metadata(config, **changes)) as recorder:
        script(SyntheticCell(recorder, config))
    assert recorder.path is not None and recorder.stats.dropped == 0
    return recorder.path


def production(cell: SyntheticCell) -> None:
    cell.calibrate()
    for code, outcome in [(101, "ok"), (102, "ok"), (103, "markers"), (104, "limits"),
                          (105, "estop"), (106, "ok"), (101, "ok")]:
        cell.cycle(code, outcome)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory, config: CellConfig) -> Path:
    return recorded(tmp_path_factory.mktemp("replay"), config, production)


def verdicts(path: Path, **kwargs: Any) -> dict[str, Verdict]:
    return {r.cycle_id: r.verdict for r in replay([path], **kwargs).rows}


def test_every_cycle_gets_its_verdict(recording: Path) -> None:
    result = replay([recording])
    assert result.ok
    rows = {r.cycle_id: r for r in result.rows}
    assert rows["cal-0"].kind == "calibration" and rows["cal-0"].verdict is Verdict.VERIFIED
    assert [rows[f"c00000{i}"].verdict for i in range(1, 8)] == [
        Verdict.VERIFIED, Verdict.VERIFIED, Verdict.FAULT_REPRODUCED, Verdict.FAULT_REPRODUCED,
        Verdict.VERIFIED, Verdict.VERIFIED, Verdict.VERIFIED]
    ok = rows["c000001"]
    assert ok.valve_code == 101 and ok.frames == 10 and ok.markers == "10x3"
    assert ok.motion is not None and ok.rms_mm is not None and ok.result == "ok"
    assert ok.replies == "ACKx2 DONEx2" and ok.phases["weld"] == 31.0
    assert rows["c000003"].fault.startswith("8 MARKERS_INVALID")
    assert rows["c000004"].fault.startswith("9 OUT_OF_LIMITS")
    estop = rows["c000005"]  # moved, then e-stopped: the motion sent still verifies
    assert estop.result == "fault" and estop.fault.startswith("1 ESTOP") and estop.motion


def test_full_re_solve_agrees_with_the_batch_path(recording: Path) -> None:
    assert verdicts(recording, full=True) == verdicts(recording)


def test_filters(recording: Path) -> None:
    rows = replay([recording]).rows
    assert {r.cycle_id for r in replay([recording], Filters(valve=101)).rows} == {
        "c000001", "c000007"}
    assert {r.cycle_id for r in replay([recording], Filters(faults_only=True)).rows} == {
        "c000003", "c000004", "c000005"}
    t = rows[3].started
    since = replay([recording], Filters(since=t)).rows
    until = replay([recording], Filters(until=t)).rows
    assert [r.cycle_id for r in until + since] == [r.cycle_id for r in rows]
    assert since[0].cycle_id == rows[3].cycle_id


def _tamper(cell: SyntheticCell, method: str, change: Callable[..., tuple[Any, ...]]) -> None:
    """Make the recorder record something other than what the cell did."""
    original = getattr(cell.recorder, method)
    setattr(cell.recorder, method, lambda *args, **kw: original(*change(*args), **kw))


def test_a_motion_other_than_the_solution_is_a_mismatch(tmp_path: Path,
                                                        config: CellConfig) -> None:
    def script(cell: SyntheticCell) -> None:
        cell.calibrate()
        cell.cycle(101)
        _tamper(cell, "motion", lambda cid, kind, oat, seq: (
            cid, kind, None if oat is None else oat._replace(x=oat.x + 1e-4), seq))
        cell.cycle(102)

    path = recorded(tmp_path, config, script)
    result = replay([path])
    row = {r.cycle_id: r for r in result.rows}["c000002"]
    assert row.verdict is Verdict.MISMATCH and "0.0001 mm" in row.detail
    assert not result.ok
    assert main(["replay", str(path)]) == 1


def test_a_changed_frame_is_a_mismatch(tmp_path: Path, config: CellConfig) -> None:
    def shifted(cid: str, window: str, frame: int, ts: float, tr: float,
                markers: np.ndarray) -> tuple[Any, ...]:
        markers = markers.copy()
        markers[0, 0] += 0.05
        return cid, window, frame, ts, tr, markers

    def script(cell: SyntheticCell) -> None:
        cell.calibrate()
        _tamper(cell, "mocap_frame", shifted)
        cell.cycle(106)

    path = recorded(tmp_path, config, script)
    assert verdicts(path)["c000001"] is Verdict.MISMATCH


def test_a_frame_that_is_not_points_fails_the_audit_with_its_place(
    tmp_path: Path, config: CellConfig
) -> None:
    """Markers that are not [x, y, z] triples are named (topic, log time, shape); the replay
    goes on and the audit fails."""
    def two_columns(cid: str, window: str, frame: int, ts: float, tr: float,
                    markers: np.ndarray) -> tuple[Any, ...]:
        return cid, window, frame, ts, tr, markers[:, :2] if frame % 10 == 5 else markers

    def script(cell: SyntheticCell) -> None:
        cell.calibrate()
        _tamper(cell, "mocap_frame", two_columns)
        cell.cycle(101)
        cell.cycle(102)

    result = replay([recorded(tmp_path, config, script)])
    assert not result.ok and len(result.problems) == 2
    assert all("unreadable /mocap/frames message" in p and "shape (3, 2)" in p
               for p in result.problems)
    assert {r.cycle_id for r in result.rows} == {"cal-0", "c000001", "c000002"}


def test_a_move_line_other_than_the_motion_is_a_mismatch(tmp_path: Path,
                                                         config: CellConfig) -> None:
    def script(cell: SyntheticCell) -> None:
        cell.calibrate()
        _tamper(cell, "robot_line", lambda cid, d, line: (
            cid, d, line.replace("MOVE 1 ", "MOVE 1 1") if line.startswith("MOVE") else line))
        cell.cycle(101)

    path = recorded(tmp_path, config, script)
    row = replay([path]).rows[-1]
    assert row.verdict is Verdict.MISMATCH and "MOVE line" in row.detail


def _faulted(cell: SyntheticCell, cycle_id: str, valve_code: int, code: int, name: str) -> None:
    rec = cell.recorder
    rec.transition(cycle_id, "Calibrated", "Fault", "start")
    rec.fault(cycle_id, code, name, "refused", "Fault")
    rec.cycle_summary({"cycle_id": cycle_id, "valve_code": valve_code, "result": "fault",
                       "fault": {"code": code, "name": name, "reason": "refused"},
                       "phases": {}, "motion": None})
    rec.end_cycle(cycle_id)


def test_refusals_before_measuring(tmp_path: Path, config: CellConfig) -> None:
    def script(cell: SyntheticCell) -> None:
        _faulted(cell, "x1", 101, 10, "NOT_CALIBRATED")  # nothing calibrated yet
        cell.calibrate()
        _faulted(cell, "x2", 999, 11, "UNKNOWN_RECIPE")
        _faulted(cell, "x3", 101, 1, "ESTOP")
        _faulted(cell, "x4", 101, 10, "NOT_CALIBRATED")  # but there is a calibration

    v = verdicts(recorded(tmp_path, config, script))
    assert v["x1"] is Verdict.FAULT_REPRODUCED and v["x2"] is Verdict.FAULT_REPRODUCED
    assert v["x3"] is Verdict.NOT_SOLVED
    assert v["x4"] is Verdict.MISMATCH


def test_a_recorded_solver_fault_that_does_not_reproduce_is_a_mismatch(
    tmp_path: Path, config: CellConfig
) -> None:
    def script(cell: SyntheticCell) -> None:
        cell.calibrate()
        cell.place(config.recipes[101], "ok")
        for i in range(10):
            cell.recorder.mocap_frame("y1", "measure", i, 0.0, 0.0,
                                      cell.scene.frame_points(cell.rng))
        _faulted(cell, "y1", 101, 8, "MARKERS_INVALID")  # good frames, yet "invalid"

    row = replay([recorded(tmp_path, config, script)]).rows[-1]
    assert row.verdict is Verdict.MISMATCH and "succeeded" in row.detail


def test_calibration_failures_and_changed_calibrations(tmp_path: Path,
                                                       config: CellConfig) -> None:
    def script(cell: SyntheticCell) -> None:
        rec = cell.recorder
        cell.scene.rod_visible = True
        cell.scene.strays = 0
        frames = [cell.scene.frame_points(cell.rng)[:2] for _ in range(20)]  # two markers only
        for i, f in enumerate(frames):
            rec.mocap_frame("cal-bad", "calibration", i, 0.0, 0.0, f)
        with pytest.raises(CalibrationInvalid) as err:
            calibrate(frames, config)
        rec.calibration_result("cal-bad", None, str(err.value))
        rec.end_cycle("cal-bad")
        good = cell.calibrate()
        _tamper(cell, "calibration_result", lambda cid, result, error: (
            cid, {**result, "T_C_R0": (good.T_C_R0 @ good.T_C_R0).to_list()}, error))
        cell.calibrate()

    v = verdicts(recorded(tmp_path, config, script))
    assert v["cal-bad"] is Verdict.FAULT_REPRODUCED
    assert v["cal-0"] is Verdict.VERIFIED and v["cal-1"] is Verdict.MISMATCH


def test_unusable_or_altered_metadata_fails_the_audit(tmp_path: Path, config: CellConfig) -> None:
    def script(cell: SyntheticCell) -> None:
        cell.calibrate()
        cell.cycle(101)

    broken = recorded(tmp_path / "a", config, script, config_text="[solver\n", config_sha256="0")
    result = replay([broken])
    assert {r.verdict for r in result.rows} == {Verdict.UNVERIFIABLE}
    assert not result.ok
    altered = recorded(tmp_path / "b", config, script, config_sha256="0" * 64)
    result = replay([altered])
    assert result.counts["verified"] == 2  # the config still parses ...
    assert not result.ok and "altered" in result.problems[0]  # ... but not as recorded


def test_cli_replay_table_json_and_csv(recording: Path, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    out_json, out_csv = tmp_path / "audit.json", tmp_path / "audit.csv"
    assert main(["replay", str(recording.parent), "--json", str(out_json),
                 "--csv", str(out_csv)]) == 0
    table = capsys.readouterr().out
    assert "c000004" in table and "fault reproduced" in table and "AUDIT OK" in table
    doc = json.loads(out_json.read_text())
    assert doc["ok"] and len(doc["cycles"]) == 8 and doc["counts"]["verified"] == 6
    rows = list(csv.DictReader(io.StringIO(out_csv.read_text())))
    assert [r["cycle_id"] for r in rows] == [c["cycle_id"] for c in doc["cycles"]]
    assert float(rows[1]["x"]) == doc["cycles"][1]["motion"]["x"]
    assert main(["replay", str(recording), "--json", "-", "--valve", "103"]) == 0
    streamed = capsys.readouterr()
    assert [c["cycle_id"] for c in json.loads(streamed.out)["cycles"]] == ["c000003"]
    assert "AUDIT OK" in streamed.err
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 1


def test_cli_since_until(recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(recording), "--since", "2999-01-01", "--json", "-"]) == 0
    assert json.loads(capsys.readouterr().out)["cycles"] == []
    assert main(["replay", str(recording), "--until", "2999-01-01T00:00+00:00",
                 "--json", "-"]) == 0
    assert len(json.loads(capsys.readouterr().out)["cycles"]) == 8
    with pytest.raises(SystemExit):
        main(["replay", str(recording), "--since", "yesterday"])


def test_cli_info_and_recover(recording: Path, tmp_path: Path,
                              capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(recording)]) == 0
    out = capsys.readouterr().out
    assert "indexed" in out and "cycles: 7" in out and "faults: 3" in out
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recording.read_bytes()[:-5000])
    assert main(["info", str(cut)]) == 0
    assert "scanned" in capsys.readouterr().out
    copy = tmp_path / "copy.mcap"
    assert main(["recover", str(cut), str(copy)]) == 0
    assert "recovered" in capsys.readouterr().out
    assert main(["recover", str(cut), str(copy)]) == 1  # never overwrites
    assert main(["info", "--json", str(copy)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["indexed"] and "cellctl.recovered" in doc["metadata_records"]
    damaged = tmp_path / "damaged.mcap"
    data = bytearray(recording.read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(data)
    assert main(["info", "--scan", str(damaged)]) == 1
    assert main(["replay", str(damaged)]) == 1


def test_a_cycle_id_used_twice_gives_two_cycles(tmp_path: Path, config: CellConfig) -> None:
    def script(cell: SyntheticCell) -> None:
        cell.calibrate()
        cell.cycle(101, "markers")
        cell.cycles = 0  # the next cycle gets the same id again
        cell.cycle(102)

    result = replay([recorded(tmp_path, config, script)])
    assert {r.cycle_id: r.verdict for r in result.rows} == {
        "cal-0": Verdict.VERIFIED, "c000001": Verdict.FAULT_REPRODUCED,
        "c000001#2": Verdict.VERIFIED}
    assert result.ok and "c000001" in result.notes[0]


@pytest.mark.slow
def test_the_runtime_s_recording_replays(tmp_path: Path) -> None:
    """The whole simulated cell (cellctl demo, its own process) records; every cycle verifies."""
    demo = subprocess.run([sys.executable, "-m", "cellctl.cli", "demo", "--cycles", "3",
                           "--logs", str(tmp_path), "--fault", "lost-markers"],
                          capture_output=True, text=True, timeout=120)
    assert demo.returncode == 0, demo.stdout + demo.stderr
    result = replay(expand_paths([tmp_path]))
    counts = result.counts
    assert result.ok, (result.problems, [r.detail for r in result.rows])
    assert counts["verified"] == 3 and counts["fault reproduced"] == 1  # calibration + 2 + 1
