"""Reloading the recipe table while the cell runs (SIGHUP, `systemctl reload`): over loopback
with the real simulators, in process and as a `cellctl run` process with a NOTIFY_SOCKET."""

from __future__ import annotations

import asyncio
import configparser
import contextlib
import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from structlog.testing import capture_logs

from cellctl import config as config_module
from cellctl.config import CellConfig, ConfigError, load_config, reload_recipes, restart_keys
from cellctl.contract import Command, StatusBit
from cellctl.demo import Operator, Sims
from cellctl.faults import FaultCode
from cellctl.record import Recorder, RunMetadata, schemas
from cellctl.record.reader import RecordedMessage, RecordingReader
from cellctl.record.rotation import recording_files
from cellctl.runtime import CellRuntime
from cellctl.states import State

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "cell.toml"
CELLCTL = [sys.executable, "-m", "cellctl.cli"]
RECIPE, NEW = 103, 107
#: a valve code the plant adds: a scalene layout (no layout warning), between DN200 and DN300
NEW_RECIPE = f"""
[[recipes]]
code = {NEW}
name = "DN250"
height = 350.0
plate_thickness = 22.0
tolerance = 2.0
markers = {{ A = [-120.0, 0.0, 0.0], B = [140.0, 0.0, 0.0], C = [30.0, 150.0, 0.0] }}
"""
NEW_CSV_ROW = f"{NEW},DN250,350,22,2,0,0,0,-120,0,0,140,0,0,30,150,0\n"
#: short windows and fast motions, written into the file (a reload compares with it)
FAST = (("calibration_frames = 100", "calibration_frames = 20"),
        ("measure_timeout = 3.0", "measure_timeout = 0.6"),
        ("\nspeed = 100.0", "\nspeed = 1000.0"), ("home_speed = 100.0", "home_speed = 1000.0"),
        ("motion_margin = 5.0", "motion_margin = 0.5"), ("ack_timeout = 0.5", "ack_timeout = 0.3"))


def cell_text(sims: Sims | None, tmp_path: Path, *, csv: bool = False) -> str:
    """examples/cell.toml, fast, pointed at the simulators; with `csv` the table in
    tmp_path/recipes.csv (a copy of examples/recipes.csv) named by `recipes_csv`."""
    text = EXAMPLE.read_text(encoding="utf-8")
    for old, new in FAST:
        assert old in text, old
        text = text.replace(old, new)
    if sims is not None:
        text = sims.config_text(text, tmp_path / "state", tmp_path / "logs")
    if csv:
        (tmp_path / "recipes.csv").write_text(
            (ROOT / "examples" / "recipes.csv").read_text(encoding="utf-8"), encoding="utf-8")
        text = 'recipes_csv = "recipes.csv"\n' + text.split("\n[[recipes]]")[0]
    return text


def fast_config(tmp_path: Path) -> CellConfig:
    """The fast cell on its default ports: what the simulators are made for (home speed)."""
    path = tmp_path / "fast.toml"
    path.write_text(cell_text(None, tmp_path), encoding="utf-8")
    return load_config(path)


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text(encoding="utf-8")
    assert text.count(old) == 1, old
    path.write_text(text.replace(old, new), encoding="utf-8")


def append(path: Path, text: str) -> None:
    with path.open("a", encoding="utf-8") as f:
        f.write(text)


@dataclass
class Cell:
    sims: Sims
    runtime: CellRuntime
    op: Operator
    config: Path
    tmp: Path

    def recorded(self, topic: str) -> list[RecordedMessage]:
        path = self.runtime.recording
        assert path is not None
        return list(RecordingReader(path, topics=[topic]))


@contextlib.asynccontextmanager
async def running_cell(tmp_path: Path, *, csv: bool = False) -> AsyncIterator[Cell]:
    """The simulators, and the runtime in this process on a config FILE (a reload reads it)."""
    sims = await Sims.start(fast_config(tmp_path), speed_scale=1.0, rate_hz=200.0)
    config = tmp_path / "cell.toml"
    config.write_text(cell_text(sims, tmp_path, csv=csv), encoding="utf-8")
    cfg = load_config(config)
    runtime = CellRuntime(cfg, state_dir=tmp_path / "state", log_dir=tmp_path / "logs")
    try:
        await runtime.start()
        op = Operator(sims, cfg, np.random.default_rng(3), say=lambda _: None)
        yield Cell(sims, runtime, op, config, tmp_path)
    finally:
        await runtime.close()
        await sims.stop()


RELOAD_EVENTS = ("recipes_applied", "recipes_held", "recipes_unchanged", "recipes_reload_refused",
                 "config_restart_needed", "config_warning")


def reload_events(logs: list[dict[str, Any]]) -> list[str]:
    """What a reload logged, in order (the drivers' tasks log meanwhile)."""
    return [e["event"] for e in logs if e["event"] in RELOAD_EVENTS]


async def start_cycle(cell: Cell, code: int) -> None:
    """START with a casting of `code` placed (its recipe as the runtime has it now)."""
    await cell.op.ready()
    recipe = cell.runtime.cfg.recipe(code)
    assert recipe is not None
    cell.op.place_casting(recipe)
    cell.sims.plc.set_valve_code(code)
    await cell.sims.plc.command(Command.START)


# --- the table, read again (pure) ------------------------------------------------------------


def test_restart_keys_name_what_a_reload_does_not_apply(tmp_path: Path) -> None:
    path = tmp_path / "cell.toml"
    path.write_text(cell_text(None, tmp_path), encoding="utf-8")
    running = load_config(path)
    edit(path, "poll_period = 0.02", "poll_period = 0.05")
    edit(path, 'name = "reference-cell"', 'name = "cell-3"')
    edit(path, "G = [0.0, 250.0, 0.0]", "G = [0.0, 260.0, 0.0]")
    edit(path, "height = 150.0", "height = 170.0")  # a recipe: not a restart key
    assert restart_keys(running, load_config(path)) == [
        "cell.name", "plc.poll_period", "calibration.rod"]
    # a key written out with its default value is no change
    edit(path, "frame_timeout = 0.5", "frame_timeout = 0.5\nreconnect_min = 0.1")
    assert "mocap.reconnect_min" not in restart_keys(running, load_config(path))


def test_the_new_table_is_checked_against_the_running_config(tmp_path: Path) -> None:
    """A file that lowers solver.collinear_ratio does not let a nearly collinear valve in:
    the ratio in force is the running one (a restart key)."""
    path = tmp_path / "cell.toml"
    path.write_text(cell_text(None, tmp_path), encoding="utf-8")
    running = load_config(path)
    edit(path, "collinear_ratio = 0.15", "collinear_ratio = 0.01")
    append(path, NEW_RECIPE.replace("C = [30.0, 150.0, 0.0]", "C = [30.0, 8.0, 0.0]"))
    load_config(path)  # valid as a file of its own
    with pytest.raises(ConfigError) as err:
        reload_recipes(running)
    assert err.value.path == str(path)
    assert any(f"recipe {NEW} (DN250): markers are nearly collinear" in p
               and "solver.collinear_ratio 0.15" in p and "running config" in p
               for p in err.value.problems), err.value.problems


def test_a_reload_keeps_the_running_sections_and_the_start_up_text(tmp_path: Path) -> None:
    path = tmp_path / "cell.toml"
    path.write_text(cell_text(None, tmp_path), encoding="utf-8")
    running = load_config(path)
    edit(path, "poll_period = 0.02", "poll_period = 0.05")
    append(path, NEW_RECIPE)
    reload = reload_recipes(running)
    new = reload.config
    assert sorted(new.recipes) == [101, 102, 103, 104, 105, 106, NEW]
    assert new.plc == running.plc and new.model_dump(exclude={"recipes"}) == running.model_dump(
        exclude={"recipes"})
    assert new.source is not None and running.source is not None
    assert new.source.text == running.source.text  # config_text: the file the cell started on
    assert reload.restart_keys == ["plc.poll_period"] and reload.warnings == []


def test_a_reload_checks_the_layouts_of_the_recipes_it_changes_only(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A reload runs in a thread beside the PLC poll, maybe during a cycle, holding the GIL
    while it computes: the layouts it leaves as they are were checked at start-up and are
    not walked again. A warning that an added recipe brings is reported all the same."""
    path = tmp_path / "cell.toml"
    path.write_text(cell_text(None, tmp_path), encoding="utf-8")
    running = load_config(path)
    edit(path, "height = 150.0", "height = 170.0")  # recipe 103 changed, its layout not
    append(path, NEW_RECIPE.replace("A = [-120.0, 0.0, 0.0]", "A = [-140.0, 0.0, 0.0]")
           .replace("C = [30.0, 150.0, 0.0]", "C = [0.0, 150.0, 0.0]"))  # isosceles: a warning
    checked: list[str] = []
    real = config_module.symmetry_warning
    monkeypatch.setattr(config_module, "symmetry_warning",
                        lambda where, *rest: checked.append(where) or real(where, *rest))
    reload = reload_recipes(running)
    names = {code: f"recipe {code} ({r.name})" for code, r in reload.config.recipes.items()}
    assert sorted(checked) == sorted([names[103], names[103], names[NEW]])  # old and new 103
    [warning] = reload.warnings
    assert warning.startswith(f"{names[NEW]}: marker layout is ambiguous"), warning


# --- in the running cell ------------------------------------------------------------------


async def test_a_new_valve_code_is_accepted_by_the_next_start(tmp_path: Path) -> None:
    async with running_cell(tmp_path) as cell:
        plc, rt = cell.sims.plc, cell.runtime
        await cell.op.calibrate()
        before = rt.cfg.recipes_sha256
        plc.set_valve_code(NEW)  # before the reload: no recipe, refused
        await plc.command(Command.START)
        block = await cell.op.in_state(State.Fault)
        assert block.fault_code == FaultCode.UNKNOWN_RECIPE
        await plc.command(Command.RESET)
        await cell.op.until(lambda b: bool(b.status & StatusBit.READY), "READY after RESET")

        append(cell.config, NEW_RECIPE)
        result = await rt.reload_recipes()
        assert result.outcome == "applied" and result.restart_keys == ()
        assert result.recipes_sha256 == rt.cfg.recipes_sha256 != before
        cell.op.cfg = rt.cfg
        report = await cell.op.cycle(1, 1, NEW)
        assert report.ok, report.note
        assert report.error_mm is not None and report.error_mm < 2.0  # where DN250 puts it
        await rt.close()
        [table] = [m.json() for m in cell.recorded(schemas.RECIPES)]
        assert table["recipes_sha256"] == result.recipes_sha256
        assert hashlib.sha256(table["recipes_json"].encode()).hexdigest() == result.recipes_sha256
        assert table["previous_sha256"] == before and table["source"] is None
        assert table["cycle_id"] is None
        [solution] = [m.json() for m in cell.recorded(schemas.SOLUTION)]
        assert solution["valve_code"] == NEW and solution["recipe"]["name"] == "DN250"


async def test_a_reload_during_a_cycle_keeps_its_recipe_and_applies_after_it(
        tmp_path: Path) -> None:
    async with running_cell(tmp_path) as cell:
        plc, rt = cell.sims.plc, cell.runtime
        await cell.op.calibrate()
        before = rt.cfg.recipes_sha256
        await start_cycle(cell, RECIPE)
        await cell.op.in_state(State.AwaitingWeld)
        edit(cell.config, "height = 150.0", "height = 170.0")  # DN100's plate, 20 mm higher
        append(cell.config, NEW_RECIPE)
        with capture_logs() as logs:
            result = await rt.reload_recipes()
        assert result.outcome == "held"
        assert reload_events(logs) == ["recipes_held"]
        assert rt.cfg.recipes_sha256 == before and NEW not in rt.machine.recipes
        recipe = rt.activities.cfg.recipe(RECIPE)
        assert recipe is not None and recipe.height == 150.0
        # the file put back before the cycle ends: nothing is held any more; changed again
        changed = cell.config.read_text(encoding="utf-8")
        cell.config.write_text(changed.replace(NEW_RECIPE, "").replace(
            "height = 170.0", "height = 150.0"), encoding="utf-8")
        assert (await rt.reload_recipes()).outcome == "unchanged"
        assert rt._held_recipes is None
        cell.config.write_text(changed, encoding="utf-8")
        assert (await rt.reload_recipes()) == result
        await plc.command(Command.WELD_DONE)
        await cell.op.until(lambda b: b.state == State.Calibrated and b.cycle_count == 1, "home")
        # the cycle is over: the table is in force
        assert rt.cfg.recipes_sha256 == result.recipes_sha256 and NEW in rt.machine.recipes
        cell.op.cfg = rt.cfg
        report = await cell.op.cycle(2, 2, RECIPE)  # checked against the new height
        assert report.ok and report.error_mm is not None and report.error_mm < 2.0, report
        await rt.close()
        solutions = cell.recorded(schemas.SOLUTION)
        assert [m.json()["recipe"]["height"] for m in solutions] == [150.0, 170.0]
        [first, _] = cell.recorded(schemas.CYCLE)
        [table] = cell.recorded(schemas.RECIPES)
        assert first.log_time <= table.log_time < solutions[1].log_time
        assert first.json()["result"] == "ok"


async def test_an_invalid_table_is_refused_and_the_old_one_runs_on(tmp_path: Path) -> None:
    async with running_cell(tmp_path, csv=True) as cell:
        rt = cell.runtime
        csv = cell.tmp / "recipes.csv"
        before = rt.cfg.recipes_sha256
        edit(csv, "105,DN200,290,", "105,DN200,2x0,")
        append(csv, NEW_CSV_ROW)
        with capture_logs() as logs:
            result = await rt.reload_recipes()
        assert result.outcome == "refused" and result.recipes_sha256 == before
        assert result.problems == ("line 6, column 'height': expected a finite number, got '2x0'",)
        [refusal] = [e for e in logs if e["event"] == "recipes_reload_refused"]
        assert refusal["log_level"] == "error" and refusal["path"] == str(csv)
        assert refusal["problems"] == list(result.problems) and refusal["kept_sha256"] == before
        # a TOML that does not parse, and a table without a row: refused the same way
        edit(csv, "2x0", "290")
        good_toml = cell.config.read_text(encoding="utf-8")
        cell.config.write_text(good_toml.replace("[plc]", "[plc\n"), encoding="utf-8")
        broken = await rt.reload_recipes()
        assert broken.outcome == "refused" and "line" in broken.problems[0], broken.problems
        cell.config.write_text(good_toml, encoding="utf-8")
        csv.write_text(csv.read_text(encoding="utf-8").splitlines()[0] + "\n", encoding="utf-8")
        empty = await rt.reload_recipes()
        assert empty.outcome == "refused" and "no recipe" in empty.problems[0]
        assert rt.cfg.recipes_sha256 == before and NEW not in rt.machine.recipes
        await cell.op.calibrate()
        assert (await cell.op.cycle(1, 1, RECIPE)).ok  # the old table runs on
        await rt.close()
        assert cell.recorded(schemas.RECIPES) == []


async def test_changed_keys_are_named_once_and_not_applied(tmp_path: Path) -> None:
    async with running_cell(tmp_path) as cell:
        rt = cell.runtime
        edit(cell.config, "poll_period = 0.02", "poll_period = 0.05")
        edit(cell.config, "\nspeed = 1000.0", "\nspeed = 900.0")
        append(cell.config, NEW_RECIPE)
        with capture_logs() as logs:
            result = await rt.reload_recipes()
        assert result.outcome == "applied"
        assert result.restart_keys == ("plc.poll_period", "robot.speed")
        warnings = [e for e in logs if e["event"] == "config_restart_needed"]
        assert len(warnings) == 1 and warnings[0]["log_level"] == "warning"
        assert warnings[0]["keys"] == ["plc.poll_period", "robot.speed"]
        assert warnings[0]["path"] == str(cell.config)
        assert reload_events(logs) == ["config_restart_needed", "recipes_applied"]
        # the recipes are in force, the rest runs as started
        assert NEW in rt.machine.recipes
        assert rt.cfg.plc.poll_period == 0.02 == rt.plc.cfg.poll_period
        assert rt.cfg.robot.speed == 1000.0 == rt.activities.cfg.robot.speed
        # the same file again: the table is unchanged, the keys are still named
        with capture_logs() as logs:
            again = await rt.reload_recipes()
        assert again.outcome == "unchanged" and again.restart_keys == result.restart_keys
        assert reload_events(logs) == ["config_restart_needed", "recipes_unchanged"]


def test_a_reloaded_table_is_in_the_metadata_of_the_next_file(tmp_path: Path) -> None:
    """Every split file repeats the run metadata: after a reload, with the table in force."""
    path = tmp_path / "cell.toml"
    path.write_text(cell_text(None, tmp_path), encoding="utf-8")
    running = load_config(path)
    append(path, NEW_RECIPE)
    new = reload_recipes(running).config
    recorder = Recorder(tmp_path / "logs", RunMetadata.for_run(
        running.config_text, recipes_json=running.recipes_json()), split_seconds=0.2,
        flush_seconds=0.05)
    recorder.start()
    try:
        recorder.set_recipes(new.recipes_json(), new.recipes_sha256, running.recipes_sha256, None)
        deadline = time.monotonic() + 10
        while len(recording_files(tmp_path / "logs")) < 2:
            assert time.monotonic() < deadline, "no split file"
            time.sleep(0.05)
    finally:
        recorder.close()
    first, second = (RecordingReader(p) for p in recording_files(tmp_path / "logs")[:2])
    for reader in (first, second):
        list(reader)
    before, after = first.run_metadata(), second.run_metadata()
    assert before is not None and after is not None
    assert before.recipes_sha256 == running.recipes_sha256
    assert after.recipes_sha256 == new.recipes_sha256 and after.problems() == []
    assert sorted(after.config().recipes) == sorted(new.recipes)  # a replay's config


# --- the service: SIGHUP to `cellctl run`, systemd notified ----------------------------------


def test_the_unit_reloads_with_sighup_to_the_main_process() -> None:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(ROOT / "packaging" / "cellctl.service", encoding="utf-8")
    service = parser["Service"]
    assert service["ExecReload"] == "/bin/kill -HUP $MAINPID"
    assert service["Type"] == "notify"  # notify-reload needs systemd >= 253 (docs/service.md)


async def test_sighup_to_cellctl_run_reloads_and_notifies(tmp_path: Path) -> None:
    sims = await Sims.start(load_config(EXAMPLE), speed_scale=5.0,
                            rate_hz=200.0)
    notify = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(notify))
    sock.setblocking(False)
    messages: list[tuple[float, str]] = []

    async def listen() -> None:  # drain as systemd would
        loop = asyncio.get_running_loop()
        while True:
            data = await loop.sock_recv(sock, 4096)
            messages.append((time.monotonic(), data.decode()))

    async def notified(text: str, after: int = 0, timeout: float = 30.0) -> int:
        async with asyncio.timeout(timeout):
            while True:
                found = [i for i, (_, m) in enumerate(messages) if i >= after and text in m]
                if found:
                    return found[0]
                await asyncio.sleep(0.02)

    config = tmp_path / "cell.toml"
    config.write_text(cell_text(sims, tmp_path), encoding="utf-8")
    listener = asyncio.create_task(listen())
    log = tmp_path / "run.log"
    proc = subprocess.Popen([*CELLCTL, "run", "--config", str(config)], stdout=log.open("wb"),
                            stderr=subprocess.STDOUT,
                            env={**os.environ, "NOTIFY_SOCKET": str(notify)})
    try:
        ready = await notified("READY=1")
        append(config, NEW_RECIPE)
        sent = time.monotonic()
        proc.send_signal(signal.SIGHUP)
        reloading = await notified("RELOADING=1", ready + 1)
        again = await notified("READY=1", reloading + 1)
        fields = dict(line.split("=", 1) for line in messages[reloading][1].splitlines())
        usec = int(fields["MONOTONIC_USEC"])  # CLOCK_MONOTONIC, as time.monotonic here
        assert sent * 1e6 <= usec <= messages[reloading][0] * 1e6
        assert "in force" in messages[again][1]
        # the next START takes the new valve code
        cfg = load_config(config)
        op = Operator(sims, cfg, np.random.default_rng(1), say=lambda _: None)
        await op.calibrate()
        report = await op.cycle(1, 1, NEW)
        assert report.ok, report.note
        proc.send_signal(signal.SIGTERM)
        async with asyncio.timeout(20):
            while proc.poll() is None:
                await asyncio.sleep(0.02)
        assert proc.returncode == 0
    finally:
        proc.kill()
        await asyncio.sleep(0.05)
        listener.cancel()
        sock.close()
        await sims.stop()
    assert "STOPPING=1" in messages[-1][1]
    events = [json.loads(line) for line in log.read_text().splitlines() if line.startswith("{")]
    [applied] = [e for e in events if e["event"] == "recipes_applied"]
    assert applied["recipes_sha256"] == cfg.recipes_sha256 and NEW in applied["codes"]
    [recording] = recording_files(tmp_path / "logs")
    [table] = [m.json() for m in RecordingReader(recording, topics=[schemas.RECIPES])]
    assert table["recipes_sha256"] == cfg.recipes_sha256
