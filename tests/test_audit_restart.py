"""A second run of the recorder into the same log directory (the service restarted) audits OK.

The files are made by the recorder (SyntheticCell through Recorder): the first run
calibrates and records cycles and closes; the second is the same cell after a restart
(SyntheticCell.restart: its ids go on and its calibration stays in force, as the
runtime's IdSequence and saved calibration make them), and its chain goes on from the
first file's last link.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from synthetic import SyntheticCell, example_config

from cellctl.audit import replay as replay_module
from cellctl.audit.replay import expand_paths, replay, to_json, totals
from cellctl.audit.verify import Verdict
from cellctl.cli import main
from cellctl.config import CellConfig
from cellctl.record import Recorder, RunMetadata

SYNTHETIC = Path(__file__).parent / "synthetic.py"


@pytest.fixture(scope="module")
def config() -> CellConfig:
    return example_config()


def _metadata(config: CellConfig, cell: SyntheticCell | None = None) -> RunMetadata:
    """The run metadata a start writes: the calibration in force, if any."""
    calibration = None if cell is None or cell.calibration is None else cell.calibration.to_dict()
    return RunMetadata.for_run(config.config_text, config.recipes_json(), calibration)


def _restarted(log_dir: Path, config: CellConfig, recalibrate: bool = False) -> Path:
    with Recorder(log_dir, _metadata(config)) as recorder:
        first = SyntheticCell(recorder, config)
        first.calibrate(frames=30)
        for code, outcome in ((101, "ok"), (102, "markers"), (103, "ok")):
            first.cycle(code, outcome, frames=5)  # type: ignore[arg-type]
    with Recorder(log_dir, _metadata(config, first)) as recorder:
        second = first.restart(recorder)
        if recalibrate:
            second.calibrate(frames=30)
        for code, outcome in ((104, "ok"), (101, "limits"), (102, "ok")):
            second.cycle(code, outcome, frames=5)  # type: ignore[arg-type]
    return log_dir


@pytest.fixture(scope="module")
def restarted(tmp_path_factory: pytest.TempPathFactory, config: CellConfig) -> Path:
    return _restarted(tmp_path_factory.mktemp("restart"), config)


def test_a_restart_into_the_same_directory_audits_ok(restarted: Path) -> None:
    files = expand_paths([restarted])
    assert len(files) == 2
    result = replay(files)
    assert result.ok, totals(result)
    assert not result.problems and not any("more than one cycle" in n for n in result.notes)
    ids = [r.cycle_id for r in result.rows]
    assert ids == ["cal-0", "c000001", "c000002", "c000003", "c000004", "c000005", "c000006"]
    assert {r.cycle_id: r.verdict for r in result.rows}["c000005"] is Verdict.FAULT_REPRODUCED
    assert [r.file for r in result.rows].count(files[1].name) == 3
    # the second file continues the first one's chain, and says that it resumed
    second = result.chain.files[files[1].name]
    assert second.startswith("OK (after the file before it)") and "resumed" in second
    assert result.chain.ok and result.chain.links == 6 + 2  # a summary's each, a file's tail


def test_a_restart_replays_in_parallel_with_the_same_result(restarted: Path) -> None:
    files = expand_paths([restarted])
    # the files do not depend on each other: the parallel path is taken
    assert replay_module._in_parallel(files, None, False, 2, None) is not None
    assert to_json(replay(files, jobs=2)) == to_json(replay(files, jobs=1))


def test_a_restart_that_calibrates_again_audits_ok(tmp_path: Path, config: CellConfig) -> None:
    result = replay(expand_paths([_restarted(tmp_path, config, recalibrate=True)]))
    assert result.ok, totals(result)
    calibrations = [r.cycle_id for r in result.rows if r.kind == "calibration"]
    assert calibrations == ["cal-0", "cal-1"]
    assert all(r.verdict in (Verdict.VERIFIED, Verdict.FAULT_REPRODUCED) for r in result.rows)


def test_two_runs_of_the_synthetic_script_into_one_directory_audit_ok(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Two processes, each its own cell: their ids do not repeat, the chain goes on."""
    for _ in range(2):
        subprocess.run([sys.executable, str(SYNTHETIC), str(tmp_path), "3"], check=True,
                       capture_output=True, timeout=120)
    assert main(["replay", str(tmp_path), "--jobs", "1", "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["ok"] and len(doc["cycles"]) == 8 and not doc["problems"]
    assert len({c["cycle_id"] for c in doc["cycles"]}) == 8
    assert doc["chain"]["ok"] and len(doc["chain"]["files"]) == 2


@pytest.mark.slow
def test_the_runtime_restarted_into_the_same_directory_audits_ok(tmp_path: Path) -> None:
    """The whole simulated cell (cellctl demo, its own process) run twice into one log dir."""
    for _ in range(2):
        demo = subprocess.run([sys.executable, "-m", "cellctl.cli", "demo", "--cycles", "2",
                               "--logs", str(tmp_path)], capture_output=True, text=True,
                              timeout=120)
        assert demo.returncode == 0, demo.stdout + demo.stderr
    files = expand_paths([tmp_path])
    result = replay(files)
    assert len(files) == 2 and result.ok, totals(result)
    assert result.counts["verified"] == 6 and len({r.cycle_id for r in result.rows}) == 6
    assert result.chain.files[files[1].name].startswith("OK (after the file before it)")
