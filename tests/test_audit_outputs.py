"""`cellctl replay --jobs`, `report` and `export` on real recordings of the synthetic cell."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import pytest
from synthetic import SyntheticCell, example_config

from cellctl.audit import replay as replay_module
from cellctl.audit.replay import expand_paths
from cellctl.cli import main
from cellctl.config import CellConfig
from cellctl.record import Recorder, RunMetadata

KIB = 1024


@pytest.fixture(scope="module")
def config() -> CellConfig:
    return example_config()


def _metadata(config: CellConfig) -> RunMetadata:
    return RunMetadata.for_run(config.config_text, config.recipes_json())


def _shift(cell: SyntheticCell, cycles: int) -> None:
    cell.calibrate()
    outcomes = ["ok", "ok", "markers", "ok", "limits", "ok", "estop", "ok"]
    for i in range(cycles):
        cell.cycle(101 + i % 4, outcomes[i % len(outcomes)])  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def split_run(tmp_path_factory: pytest.TempPathFactory, config: CellConfig) -> Path:
    """One run split into several files (small split size): cycle ids go on across them."""
    log_dir = tmp_path_factory.mktemp("split")
    with Recorder(log_dir, _metadata(config), split_bytes=24 * KIB) as recorder:
        _shift(SyntheticCell(recorder, config), 40)
    assert recorder.stats.dropped == 0
    return log_dir


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory, config: CellConfig) -> Path:
    """Two runs in one directory: the second one's cycle ids are the first one's again."""
    log_dir = tmp_path_factory.mktemp("runs")
    for _ in range(2):
        with Recorder(log_dir, _metadata(config)) as recorder:
            _shift(SyntheticCell(recorder, config), 6)
    return log_dir


def cli(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(list(argv))
    return code, out.getvalue()


def test_the_split_run_has_several_files(split_run: Path) -> None:
    files = expand_paths([split_run])
    assert len(files) >= 3
    # the files do not depend on each other: the parallel path is taken, not the fallback
    assert replay_module._in_parallel(files, None, False, 2, None) is not None


@pytest.mark.parametrize("output", [["--json", "-"], ["--csv", "-"], []])
def test_jobs_2_prints_what_jobs_1_prints(split_run: Path, output: list[str]) -> None:
    one = cli("replay", str(split_run), "--jobs", "1", *output)
    two = cli("replay", str(split_run), "--jobs", "2", *output)
    assert one[0] == 0 and two == one
    assert "fault reproduced" in one[1]


def test_jobs_2_with_filters_and_a_reused_cycle_id(two_runs: Path) -> None:
    files = expand_paths([two_runs])
    assert replay_module._in_parallel(files, None, False, 2, None) is None  # ids repeat
    for argv in (["--json", "-"], ["--valve", "102", "--csv", "-"]):
        assert cli("replay", str(two_runs), "--jobs", "2", *argv) == cli(
            "replay", str(two_runs), "--jobs", "1", *argv)
    code, text = cli("replay", str(two_runs), "--jobs", "2")
    assert "c000001#2" in text  # the second run's ids are told apart, as with one job


def test_jobs_must_be_positive(split_run: Path) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["replay", str(split_run), "--jobs", "0"])
    assert exit_.value.code == 2
