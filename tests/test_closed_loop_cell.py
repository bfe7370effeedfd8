"""The closed loop end to end (issue 12): the controller in this process against the PLC,
robot and motion-capture simulators over loopback, with tool markers and an honest robot."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
from prometheus_client.parser import text_string_to_metric_families

from cellctl.audit.replay import AuditRow, expand_paths, replay
from cellctl.audit.verify import Verdict
from cellctl.config import CellConfig, example_config_path, load_config
from cellctl.contract import CLOSED_LOOP_BLOCK_SIZE, STATUS_BLOCK_SIZE, Command, StatusBit
from cellctl.demo import SimCell, closed_loop_reference, sim_cell
from cellctl.faults import FaultCode
from cellctl.record import schemas
from cellctl.record.reader import RecordingReader
from cellctl.sim.robot import RobotErrorModel
from cellctl.states import State
from cellctl.transform import Transform

pytestmark = pytest.mark.slow

RECIPE = 103
#: a shorter verification than the default, written into the config (the replay reads it)
VERIFY = "\n[verify]\nsettle_s = 0.1\nframes = 30\nspeed = 50.0\n"


def cell_config(work: Path, tool: bool) -> CellConfig:
    """The reference cell, fast, with (or without) the demo's tool markers in its TOML."""
    work.mkdir(exist_ok=True)
    cfg = (closed_loop_reference(work, VERIFY) if tool
           else load_config(example_config_path()))
    return cfg.model_copy(update={  # the replay needs none of these
        "solver": cfg.solver.model_copy(update={"calibration_frames": 40}),
        "robot": cfg.robot.model_copy(update={"speed": 1000.0, "home_speed": 1000.0}),
    })


def run_cell(tmp_path: Path, cfg: CellConfig,
             error: RobotErrorModel | None) -> contextlib.AbstractAsyncContextManager[SimCell]:
    return sim_cell(cfg, state_dir=tmp_path / "state", log_dir=tmp_path / "logs",
                    speed_scale=1.0, rate_hz=200.0, say=lambda _: None, robot_error=error)


@pytest.fixture
async def honest(tmp_path: Path) -> AsyncIterator[SimCell]:
    cfg = cell_config(tmp_path / "cfg", True)
    async with run_cell(tmp_path, cfg, RobotErrorModel(seed=4)) as c:
        yield c


def moves(cell: SimCell) -> list[str]:
    return cell.sims.motions("MOVE")


def recorded(cell: SimCell, topic: str) -> list[dict[str, object]]:
    path = cell.runtime.recording
    assert path is not None
    return [m.json() for m in RecordingReader(path, topics=[topic])]


def status_writes(cell: SimCell) -> set[int]:
    """The register counts of cellctl's FC16 writes of the status block."""
    base = cell.sims.plc.status_base
    return {count for fc, address, count in cell.sims.plc.requests
            if fc == 16 and address == base}


async def test_corrections_converge_with_the_honest_robot(honest: SimCell) -> None:
    op, robot = honest.operator, honest.sims.robot
    await op.calibrate()
    recipe = honest.cfg.recipes[RECIPE]
    report = await op.cycle(1, 1, RECIPE)
    assert report.ok, report.note
    # against the truth: far better than the robot's own 1-2 mm
    assert report.error_mm is not None and report.error_mm < 0.8
    block = honest.sims.plc.status()
    assert block.loop is not None and block.state == State.Calibrated
    corrections = block.loop.corrections
    lines = moves(honest)
    assert 1 <= corrections <= honest.cfg.verify.max_corrections
    assert len(lines) == 1 + corrections
    assert all(float(ln.split()[8]) == honest.cfg.verify.speed for ln in lines[1:])
    tol_mm, tol_deg = honest.cfg.verify.tolerance_for(recipe)
    assert block.loop.achieved_mm <= tol_mm and block.loop.achieved_deg <= tol_deg
    assert status_writes(honest) == {CLOSED_LOOP_BLOCK_SIZE}
    assert not robot.moving
    # the record: each window, each correction, the drift, and the cycle's figures
    await asyncio.to_thread(honest.runtime.recorder.drain)
    checks = [m["check"] for m in recorded(honest, schemas.VERIFICATION)]
    assert len(checks) == corrections + 1 and checks[-1]["within"] is True
    assert len(recorded(honest, schemas.CORRECTION)) == corrections
    drifts = [m["check"] for m in recorded(honest, schemas.DRIFT)]
    assert drifts and drifts[0]["level"] in ("ok", "warning")
    outs = [m["values"] for m in recorded(honest, schemas.PLC_OUT)]
    assert outs[-1]["loop"]["corrections"] == corrections  # type: ignore[index]
    windows = {m["window"] for m in recorded(honest, schemas.MOCAP)}
    assert {"measure", "verify"} <= windows
    cycle = recorded(honest, schemas.CYCLE)[-1]
    assert cycle["closed_loop"]["corrections"] == corrections  # type: ignore[index]
    assert "verify" in cycle["phases"]  # type: ignore[operator]
    tf = {t["child_frame_id"] for m in recorded(honest, schemas.TF)
          for t in m["transforms"]}  # type: ignore[attr-defined]
    assert {"tool_measured", "tool_target_measured"} <= tf
    # the replay derives the drift look, each verification and correction again
    row = replayed(honest)[-1]
    assert row.verdict == Verdict.VERIFIED, row.detail
    assert f"{len(checks)} verification(s) and {corrections} correction(s) re-derived" in row.detail
    # the audit's row (report, export) and the metrics carry the achieved error and drift
    assert row.achieved_mm == pytest.approx(checks[-1]["position_mm"])
    assert row.achieved_deg == pytest.approx(checks[-1]["angle_deg"])
    metrics = {s.name: s.value for f in text_string_to_metric_families(
        honest.runtime.monitoring.metrics.render().decode()) for s in f.samples}
    assert metrics["cellctl_positioning_error_meters_count"] == 1
    assert metrics["cellctl_positioning_error_meters_sum"] == pytest.approx(
        checks[-1]["position_mm"] / 1000)
    assert metrics["cellctl_calibration_drift_meters"] == pytest.approx(
        drifts[-1]["translation_mm"] / 1000)


def replayed(cell: SimCell) -> list[AuditRow]:
    path = cell.runtime.recording
    assert path is not None
    result = replay(expand_paths([path.parent]))
    assert result.ok, [(r.verdict, r.detail) for r in result.rows]
    return [r for r in result.rows if not r.cycle_id.endswith("calibration")]


async def test_a_robot_that_lands_anywhere_is_position_not_reached(tmp_path: Path) -> None:
    wild = RobotErrorModel(seed=2, max_mm=0.1, max_deg=0.05, repeatability_mm=1.5)
    async with run_cell(tmp_path, cell_config(tmp_path / "cfg", True), wild) as cell:
        op, plc = cell.operator, cell.sims.plc
        await op.calibrate()
        await op.ready()
        op.place_casting(cell.cfg.recipes[RECIPE])
        plc.set_valve_code(RECIPE)
        seen: set[int] = set()

        async def watch() -> None:
            while True:
                seen.add(plc.status().status)
                await asyncio.sleep(0.002)

        watcher = asyncio.create_task(watch())
        await plc.command(Command.START)
        block = await op.in_state(State.Fault)
        watcher.cancel()
        assert block.fault_code == FaultCode.POSITION_NOT_REACHED
        assert not any(s & StatusBit.IN_POSITION for s in seen), "nothing welded"
        assert any(ln.startswith("STOP ") for _, ln in cell.sims.robot.received)
        assert 1 <= len(moves(cell)) <= 1 + cell.cfg.verify.max_corrections


async def test_a_bumped_camera_is_calibration_drift_before_any_motion(honest: SimCell) -> None:
    op, plc, scene = honest.operator, honest.sims.plc, honest.sims.scene
    await op.calibrate()
    scene.T_C_R0 = Transform.from_rpy(3.0, -2.0, 0.0, 0.0, 0.0, 0.3) @ scene.T_C_R0
    await op.ready()
    op.place_casting(honest.cfg.recipes[RECIPE])
    plc.set_valve_code(RECIPE)
    await plc.command(Command.START)
    block = await op.in_state(State.Fault)
    assert block.fault_code == FaultCode.CALIBRATION_DRIFT
    assert moves(honest) == [], "no motion before the drift check"
    assert not block.status & (StatusBit.CALIBRATED | StatusBit.READY)
    assert block.loop is not None and block.loop.drift_mm > 2.0
    await asyncio.to_thread(honest.runtime.recorder.drain)
    looks = [m["check"]["look"] for m in recorded(honest, schemas.DRIFT)]  # type: ignore[index]
    assert looks == [1, 2], "confirmed by a second look"
    # RESET clears the fault, not the drift: home, Idle, READY 0 until CALIBRATE
    await plc.command(Command.RESET)
    block = await op.in_state(State.Idle)
    assert block.fault_code == 0 and not block.status & (StatusBit.CALIBRATED | StatusBit.READY)
    await op.calibrate()
    assert op.status.status & StatusBit.READY
    await asyncio.to_thread(honest.runtime.recorder.drain)
    row = replayed(honest)[0]
    assert row.verdict == Verdict.FAULT_REPRODUCED and "drift re-derived: 2" in row.detail


async def test_a_cell_without_tool_markers_writes_12_registers_and_is_unchanged(
        tmp_path: Path) -> None:  # fmt: skip
    async with run_cell(tmp_path, cell_config(tmp_path / "cfg", False), None) as cell:
        await cell.operator.calibrate()
        report = await cell.operator.cycle(1, 1, RECIPE)
        assert report.ok, report.note
        assert status_writes(cell) == {STATUS_BLOCK_SIZE}
        assert len(moves(cell)) == 1 and cell.sims.plc.status().loop is None
        await asyncio.to_thread(cell.runtime.recorder.drain)
        states = [m["dest"] for m in recorded(cell, schemas.TRANSITION)]
        assert "Verifying" not in states
        assert not recorded(cell, schemas.VERIFICATION) and not recorded(cell, schemas.DRIFT)
        assert not any("loop" in m["values"] for m in recorded(cell, schemas.PLC_OUT))  # type: ignore[operator]


async def test_resets_home_looks_for_drift_before_calibrated(honest: SimCell) -> None:
    """A camera bumped while the cell is in Fault: RESET's HOME is followed by the drift
    check (fault 15 from Reset), not by READY."""
    op, plc, scene = honest.operator, honest.sims.plc, honest.sims.scene
    await op.calibrate()
    await op.ready()
    honest.sims.robot.inject("err", code=17, text="joint 3 soft limit")
    op.place_casting(honest.cfg.recipes[RECIPE])
    plc.set_valve_code(RECIPE)
    await plc.command(Command.START)
    assert (await op.in_state(State.Fault)).fault_code == FaultCode.ROBOT_ERROR
    honest.sims.robot.clear()
    scene.T_C_R0 = Transform.from_rpy(3.0, -2.0, 0.0, 0.0, 0.0, 0.3) @ scene.T_C_R0
    homes = len(honest.sims.motions("HOME"))
    await plc.command(Command.RESET)
    await op.in_state(State.Reset)
    block = await op.in_state(State.Fault, State.Calibrated)
    assert block.state == State.Fault and block.fault_code == FaultCode.CALIBRATION_DRIFT
    assert len(honest.sims.motions("HOME")) == homes + 1
    assert not block.status & (StatusBit.CALIBRATED | StatusBit.READY)
