"""`cellctl replay --jobs`, `report` and `export` on real recordings of the synthetic cell."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from synthetic import SyntheticCell, example_config

from cellctl.audit import replay as replay_module
from cellctl.audit.replay import expand_paths
from cellctl.audit.report import ControlLimits, angle_spread, i_chart, pareto, valve_figures
from cellctl.audit.verify import Verdict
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
    """Two runs in one directory whose second one's cycle ids are the first one's again (two
    cells that do not go on from one another: the runtime never repeats an id; a restart is
    SyntheticCell.restart, tests/test_audit_restart.py)."""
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
    text = cli("replay", str(two_runs), "--jobs", "2")[1]
    assert "c000001#2" in text  # the second run's ids are told apart, as with one job


def test_jobs_must_be_positive(split_run: Path) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["replay", str(split_run), "--jobs", "0"])
    assert exit_.value.code == 2


# -- export ------------------------------------------------------------------------------------


def test_export_parquet_is_queried_with_duckdb(split_run: Path, tmp_path: Path) -> None:
    duckdb = pytest.importorskip("duckdb")
    out = tmp_path / "cycles.parquet"
    code, text = cli("export", str(split_run), "--out", str(out))
    assert code == 0 and "41 rows" in text  # 40 cycles and the calibration
    by_code = duckdb.sql(
        f"select valve_code, count(*) as n, count(fault_code) as faults, "
        f"bool_and(verified or fault_code is not null) as accounted "
        f"from '{out}' where kind = 'cycle' group by valve_code order by valve_code").fetchall()
    assert [row[0] for row in by_code] == [101, 102, 103, 104]
    assert sum(row[1] for row in by_code) == 40 and all(row[3] for row in by_code)
    types = {row[0]: row[1] for row in duckdb.sql(f"describe select * from '{out}'").fetchall()}
    assert types["started"] == "TIMESTAMP WITH TIME ZONE"
    faults = duckdb.sql(f"select fault_code, fault_name, count(*) from '{out}' "
                        "where fault_code is not null group by all order by 1").fetchall()
    assert faults == [(1, "ESTOP", 5), (8, "MARKERS_INVALID", 5), (9, "OUT_OF_LIMITS", 5)]
    moved = duckdb.sql(f"select count(*) from '{out}' where motion_x_mm is not null "
                       "and rms_mm > 0 and residual_max_mm >= rms_mm "
                       "and phase_weld_s > 0 and duration_s > phase_weld_s").fetchall()
    assert moved == [(25,)]  # the ok cycles: moved and welded


def test_export_csv_has_the_same_rows_and_filters_apply(split_run: Path, tmp_path: Path) -> None:
    duckdb = pytest.importorskip("duckdb")
    csv_out, parquet_out = tmp_path / "c.csv", tmp_path / "c.parquet"
    assert cli("export", str(split_run), "--valve", "102", "--out", str(csv_out))[0] == 0
    assert cli("export", str(split_run), "--valve", "102", "--out", str(parquet_out))[0] == 0
    query = "select cycle_id, verdict, fault_code, rms_mm, motion_t_deg from '{}' order by 1"
    from_csv = duckdb.sql(query.format(csv_out)).fetchall()
    assert from_csv == duckdb.sql(query.format(parquet_out)).fetchall()
    assert len(from_csv) == 10 and all(row[0].startswith("c") for row in from_csv)


def test_export_refuses_a_suffix_it_cannot_write(split_run: Path, tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["export", str(split_run), "--out", str(tmp_path / "cycles.xlsx")])
    assert exit_.value.code == 2
    assert cli("export", str(tmp_path / "nothing.mcap"), "--out",
               str(tmp_path / "c.csv"))[0] == 1
    assert not (tmp_path / "c.csv").exists()


# -- report ------------------------------------------------------------------------------------

#: anything a browser would fetch: a src/href or CSS url() to a scheme or host, an @import
_EXTERNAL = re.compile(r"""(?:src|href)\s*=\s*["']?\s*(?:[a-z]+:|//)"""
                       r"""|url\(\s*["']?\s*(?:[a-z]+:|//)|@import""", re.IGNORECASE)


@pytest.fixture(scope="module")
def report(split_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("matplotlib")
    out = tmp_path_factory.mktemp("report") / "report.html"
    code, text = cli("report", str(split_run), "--out", str(out), "--jobs", "2")
    assert code == 0 and "41 cycles" in text
    return out


def test_the_report_holds_every_section_and_loads_nothing(report: Path, split_run: Path) -> None:
    page = report.read_text(encoding="utf-8")
    assert not _EXTERNAL.search(page), _EXTERNAL.search(page)
    assert "<script" not in page and "<img" not in page
    assert page.count("<svg") == 4 + 1 + 1  # an I-chart per valve, Pareto, cycle times
    for heading in ("Per valve code", "individuals control charts", "Calibration history",
                    "Faults by code", "Cycle time", "Cycles not verified (10)"):
        assert heading in page
    assert "Achieved error" not in page  # open loop: no achieved error recorded, no section
    assert "9 OUT_OF_LIMITS" in page and "8 MARKERS_INVALID" in page and "1 ESTOP" in page
    result = replay_module.replay(expand_paths([split_run]))
    unverified = page[page.index("Cycles not verified"):]
    for row in result.rows:
        listed = f"<td class=\"text\">{row.cycle_id}</td>" in unverified
        assert listed == (row.verdict is not Verdict.VERIFIED), row.cycle_id


def test_the_report_filters_as_replay_does(split_run: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "r.html"
    assert cli("report", str(split_run), "--valve", "103", "--since", "2000-01-01T08:30",
               "--out", str(out))[0] == 0
    page = out.read_text(encoding="utf-8")
    assert "RMS residual, valve 103" in page and "valve 101" not in page
    assert "--since 2000-01-01T08:30:00" in page and "--valve 103" in page  # as given
    assert "No calibration in the selection" in page


def test_the_achieved_error_section_appears_with_the_closed_loop(split_run: Path) -> None:
    pytest.importorskip("matplotlib")
    from cellctl.audit.report import render

    result = replay_module.replay(expand_paths([split_run]), replay_module.Filters(valve=101))
    assert "Achieved error" not in render(result)
    for i, row in enumerate(r for r in result.rows if r.motion):
        row.achieved_mm, row.achieved_deg = 0.1 * (i + 1), 0.01
    page = render(result)
    assert "Achieved error (closed loop)" in page
    figures = {f.valve_code: f for f in valve_figures(result.rows)}
    moved = sum(1 for r in result.rows if r.motion)
    achieved = figures[101].achieved_mm
    assert achieved is not None and achieved.n == moved
    assert achieved.max == pytest.approx(0.1 * moved)


def test_control_limits_are_the_mean_and_2_66_moving_ranges() -> None:
    limits = ControlLimits.of([1.0, 3.0, 2.0, 4.0])  # moving ranges 2, 1, 2
    assert limits.mean == 2.5 and limits.moving_range == pytest.approx(5 / 3)
    assert limits.upper == pytest.approx(2.5 + 2.66 * 5 / 3)
    assert limits.lower == pytest.approx(2.5 - 2.66 * 5 / 3)
    assert limits.outside([2.5, 7.0, -2.0]) == [1, 2]
    assert angle_spread([179.0, -179.0]) == pytest.approx(1.0)


def test_pareto_orders_faults_by_count(split_run: Path) -> None:
    rows = replay_module.replay(expand_paths([split_run])).rows
    faults = pareto(rows)
    assert sorted(n for _, n in faults) == [5, 5, 5]
    assert {f for f, _ in faults} == {"1 ESTOP", "8 MARKERS_INVALID", "9 OUT_OF_LIMITS"}


@pytest.mark.parametrize("spacing_s", [0.0, 40.0, 3 * 3600.0])  # as recorded, a cell, a month
def test_the_time_axis_labels_are_short_whatever_the_span(split_run: Path,
                                                          spacing_s: float) -> None:
    """Level labels of a few characters and the date once: the fixed margins cut long ones
    (rotated date and time, or seconds to the microsecond) off."""
    pytest.importorskip("matplotlib")
    rows = [r for r in replay_module.replay(expand_paths([split_run])).rows if r.rms_mm]
    if spacing_s:
        rows = [dataclasses.replace(r, started=1.74e9 + i * spacing_s) for i, r in enumerate(rows)]
    chart = i_chart(rows, "title")
    assert chart is not None
    texts = set(re.findall(r"<text[^>]*>([^<]*)</text>", chart[0])) - {"title", "RMS residual, mm"}
    dated = [t for t in texts if re.search(r"\b20\d\d\b", t)]
    assert len(dated) == 1, texts
    assert all(len(t) <= 6 for t in texts - set(dated)), texts


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium is not installed")
def test_the_report_renders_in_a_headless_browser(report: Path, tmp_path: Path) -> None:
    image = pytest.importorskip("matplotlib.image")
    shot = tmp_path / "shot.png"
    run = subprocess.run(
        ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
         "--enable-logging=stderr", "--v=0", "--window-size=1100,1400",
         f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", report.as_uri()],
        capture_output=True, text=True, timeout=120, check=False)
    assert run.returncode == 0, run.stderr[-2000:]
    console = [line for line in run.stderr.splitlines() if ":CONSOLE" in line]
    assert not console, console  # no script errors, no blocked or failed loads
    pixels = image.imread(shot)
    assert pixels.shape[:2] == (1400, 1100)
    ink = (pixels[..., :3].mean(axis=2) < 0.9).mean()  # not a blank page: text and charts
    assert 0.02 < ink < 0.5
