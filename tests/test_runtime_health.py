"""Issue 11, the controller side, end to end over loopback with the real simulators: the
recorder's health on the PLC (RECORDING_OK, READY, fault 16 at START and before a MOVE) with
a real full disk (a small tmpfs), `recording.required = false`, the link bits, RESET while
the robot link is down, and an aborted calibration's record and replay."""

from __future__ import annotations

import asyncio
import errno
import io
import json
import os
import shutil
import subprocess
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog

from cellctl.audit.replay import expand_paths, replay
from cellctl.audit.verify import Verdict
from cellctl.config import CellConfig, example_config_path, load_config
from cellctl.contract import Command, StatusBit
from cellctl.demo import SimCell, sim_cell
from cellctl.logs import configure_logging
from cellctl.record import RecorderState, schemas
from cellctl.record.reader import RecordingReader
from cellctl.runtime import activities
from cellctl.sim.plc import describe
from cellctl.states import State

pytestmark = pytest.mark.slow

RECIPE = 103
LINKS = StatusBit.RECORDING_OK | StatusBit.ROBOT_LINK_OK | StatusBit.MOCAP_LINK_OK


def fast(cfg: CellConfig, calibration_frames: int = 20, **recording: Any) -> CellConfig:
    """The reference cell with short windows and time limits, and `recording` keys."""
    return cfg.model_copy(update={
        "solver": cfg.solver.model_copy(update={"calibration_frames": calibration_frames,
                                                "measure_timeout": 0.6}),
        "robot": cfg.robot.model_copy(update={"speed": 1000.0, "home_speed": 1000.0,
                                              "motion_margin": 0.5, "ack_timeout": 0.3}),
        "recording": cfg.recording.model_copy(update=recording),
    })


@pytest.fixture
def base() -> CellConfig:
    return load_config(example_config_path())


@pytest.fixture
def disk(tmp_path: Path) -> Iterator[Path]:
    """A 16 MB tmpfs: a log dir whose file system really fills up."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mount)],
                          capture_output=True, text=True, check=False)
    if done.returncode != 0:
        pytest.skip(f"a small tmpfs cannot be mounted here ({done.stderr.strip()}); the "
                    "full-disk tests need one (run them as root or in a user namespace)")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def fill(disk: Path, leave: int = 0) -> Path:
    """Take the free space of `disk` but `leave` bytes (0: until a write fails ENOSPC)."""
    filler = disk / f"filler-{len(list(disk.glob('filler-*')))}"
    with filler.open("wb", buffering=0) as f:
        if leave:
            os.posix_fallocate(f.fileno(), 0, shutil.disk_usage(disk).free - leave)
            return filler
        for size in (65536, 512):
            try:
                while True:
                    f.write(b"\0" * size)
            except OSError as err:
                assert err.errno == errno.ENOSPC
    return filler


def free(disk: Path) -> None:
    for filler in disk.glob("filler-*"):
        filler.unlink()


@pytest.fixture
async def cell_on(tmp_path: Path, base: CellConfig) -> AsyncIterator[
        Callable[..., Any]]:
    """`await cell_on(log_dir, **recording_keys)`: a simulated cell recording to `log_dir`."""
    stack: list[Any] = []

    async def make(log_dir: Path, calibration_frames: int = 20, **recording: Any) -> SimCell:
        ctx = sim_cell(fast(base, calibration_frames, **recording),
                       state_dir=tmp_path / "state", log_dir=log_dir, speed_scale=1.0,
                       rate_hz=200.0, say=lambda _: None)
        stack.append(ctx)
        return await ctx.__aenter__()

    yield make
    for ctx in reversed(stack):
        await ctx.__aexit__(None, None, None)


def lines(cell: SimCell, verb: str) -> list[str]:
    return [ln for _, ln in cell.sims.robot.received if ln.startswith(verb + " ")]


async def until(test: Callable[[], bool], what: str, timeout: float = 10.0) -> None:
    try:
        async with asyncio.timeout(timeout):
            while not test():
                await asyncio.sleep(0.01)
    except TimeoutError:
        raise AssertionError(f"{what}: not within {timeout} s") from None


async def recording_down(cell: SimCell) -> None:
    await cell.operator.until(lambda b: not b.status & StatusBit.RECORDING_OK,
                              "RECORDING_OK drops", timeout=10.0)


async def recording_up(cell: SimCell) -> None:
    """Free space back: the writer opens a new file at its next retry (<= 8 s) and says OK."""
    await cell.operator.until(lambda b: bool(b.status & StatusBit.RECORDING_OK),
                              "RECORDING_OK back", timeout=15.0)


async def reset_to_calibrated(cell: SimCell) -> None:
    cell.sims.plc.set_safety(True, True, True)
    await cell.sims.plc.command(Command.RESET)
    await cell.operator.in_state(State.Calibrated)


def start(cell: SimCell) -> Any:
    cell.operator.place_casting(cell.cfg.recipes[RECIPE])
    cell.sims.plc.set_valve_code(RECIPE)
    return cell.sims.plc.command(Command.START)


# --- recording.required = true ---------------------------------------------------------


async def test_a_full_disk_drops_recording_ok_and_ready_and_start_is_refused_with_16(
        disk: Path, cell_on: Callable[..., Any]) -> None:
    cell: SimCell = await cell_on(disk, reserve_mb=0)
    await cell.operator.calibrate()
    block = await cell.operator.until(lambda b: bool(b.status & StatusBit.READY), "READY")
    assert block.status & LINKS == LINKS
    fill(disk)  # the flush tick finds no byte free (or the next write meets the full disk)
    block = await cell.operator.until(lambda b: not b.status & StatusBit.RECORDING_OK,
                                      "RECORDING_OK drops")
    assert block.state == State.Calibrated and not block.status & StatusBit.READY
    assert block.status & StatusBit.CALIBRATED and block.fault_code == 0
    health = cell.runtime.recorder.health
    assert health.state is RecorderState.FAILED and "No space left" in health.reason
    await start(cell)
    block = await cell.operator.in_state(State.Fault)
    assert block.fault_code == 16 and not lines(cell, "MOVE")
    assert "!RECORDING_OK" in describe(block) and "RECORDING_FAILED" in describe(block)
    free(disk)
    await recording_up(cell)
    await reset_to_calibrated(cell)
    assert (await cell.operator.cycle(1, 1, RECIPE)).ok, "recorded again, the cell runs"
    await cell.runtime.close()
    summaries = [m.json() for m in RecordingReader(cell.runtime.recording,  # type: ignore[arg-type]
                                                   topics=[schemas.CYCLE])]
    assert [s["result"] for s in summaries] == ["ok"]


async def test_the_move_is_withheld_with_16_when_the_disk_fills_during_the_measure(
        disk: Path, cell_on: Callable[..., Any], monkeypatch: pytest.MonkeyPatch) -> None:
    """The reserve: free space below it counts as "cannot write", before the disk is full;
    the motion gate reads the recorder's state, so the MOVE never leaves."""
    cell: SimCell = await cell_on(disk, reserve_mb=4)
    await cell.operator.calibrate()
    await cell.operator.until(lambda b: bool(b.status & StatusBit.READY), "READY")
    rec = cell.runtime.recorder
    real = activities.solve_cycle

    def solve_while_the_disk_fills(*args: Any) -> Any:  # runs in a worker thread
        fill(disk, leave=2 * 2**20)
        for _ in range(300):  # the writer looks at the free space at its flush tick (1 s)
            if rec.health.state is RecorderState.LOW_SPACE:
                break
            time.sleep(0.01)
        return real(*args)

    monkeypatch.setattr(activities, "solve_cycle", solve_while_the_disk_fills)
    await start(cell)
    block = await cell.operator.in_state(State.Fault)
    assert block.fault_code == 16
    assert not lines(cell, "MOVE"), "no MOVE while the record cannot be kept"
    assert "below the reserve" in cell.runtime.machine.fault_reason
    assert cell.runtime.recorder.health.writing, "low space is still written"
    monkeypatch.undo()
    free(disk)
    await recording_up(cell)
    await reset_to_calibrated(cell)
    await cell.runtime.close()
    faults = [m.json() for m in RecordingReader(cell.runtime.recording,  # type: ignore[arg-type]
                                                topics=[schemas.FAULT])]
    assert [f["code"] for f in faults] == [16] and "MOVE withheld" in str(faults[0]["reason"])


async def test_a_recorder_failure_while_welding_does_not_stop_the_cycle(
        disk: Path, cell_on: Callable[..., Any]) -> None:
    cell: SimCell = await cell_on(disk, reserve_mb=0)
    op, plc = cell.operator, cell.sims.plc
    await op.calibrate()
    await op.until(lambda b: bool(b.status & StatusBit.READY), "READY")
    await start(cell)
    await op.in_state(State.AwaitingWeld)
    stops = len(lines(cell, "STOP"))
    fill(disk)
    block = await op.until(lambda b: not b.status & StatusBit.RECORDING_OK, "RECORDING_OK drops")
    assert block.state == State.AwaitingWeld and block.status & StatusBit.IN_POSITION
    assert block.fault_code == 0 and len(lines(cell, "STOP")) == stops
    await plc.command(Command.WELD_DONE)
    block = await op.until(lambda b: b.state == State.Calibrated and b.cycle_count == 1,
                           "the cycle ends at home")
    assert not block.status & StatusBit.READY and len(lines(cell, "HOME")) == 1
    await start(cell)  # the next one is refused
    assert (await op.in_state(State.Fault)).fault_code == 16
    assert len(lines(cell, "MOVE")) == 1
    free(disk)


# --- recording.required = false --------------------------------------------------------


async def test_a_cell_that_does_not_require_its_record_runs_on_and_counts(
        disk: Path, cell_on: Callable[..., Any]) -> None:
    out = io.StringIO()
    configure_logging("info", json=True, stream=out)
    try:
        cell: SimCell = await cell_on(disk, reserve_mb=0, required=False)
        op = cell.operator
        await op.calibrate()
        fill(disk)
        await recording_down(cell)
        block = op.status
        assert block.status & StatusBit.READY, "not required: READY stays"
        assert (await op.cycle(1, 2, RECIPE)).ok, "runs unrecorded"
        free(disk)
        await recording_up(cell)
        assert (await op.cycle(2, 2, RECIPE)).ok
        await cell.runtime.close()
    finally:
        structlog.reset_defaults()
    events = [json.loads(line) for line in out.getvalue().splitlines()]
    lost = [e for e in events if e["event"] == "cycle_not_recorded"]
    assert [e["unrecorded_cycles"] for e in lost] == [1] and lost[0]["cycle_id"]
    caught_up = [e for e in events if e["event"] == "recording_caught_up"]
    assert [e["unrecorded_cycles"] for e in caught_up] == [1]
    summaries = [m.json() for m in RecordingReader(cell.runtime.recording,  # type: ignore[arg-type]
                                                   topics=[schemas.CYCLE])]
    assert [(s["result"], s.get("unrecorded_cycles")) for s in summaries] == [("ok", 1)]
    assert summaries[0]["cycle_id"] == caught_up[0]["cycle_id"]


# --- the link bits and RESET while the robot link is down --------------------------------


async def test_the_link_bits_follow_the_links_and_reset_waits_for_the_robot(
        tmp_path: Path, cell_on: Callable[..., Any]) -> None:
    cell: SimCell = await cell_on(tmp_path / "logs")
    op, sims = cell.operator, cell.sims
    await op.calibrate()
    await op.until(lambda b: b.status & LINKS == LINKS, "all three bits")
    sims.mocap.pause()  # no frames: the source ends its session after its stall timeout
    block = await op.until(lambda b: not b.status & StatusBit.MOCAP_LINK_OK, "MOCAP_LINK_OK 0")
    assert block.status & StatusBit.ROBOT_LINK_OK and block.state == State.Calibrated
    assert describe(block).endswith("!MOCAP_LINK_OK")
    sims.mocap.resume()
    await op.until(lambda b: bool(b.status & StatusBit.MOCAP_LINK_OK), "MOCAP_LINK_OK back")

    await sims.robot.stop()  # the robot controller is gone and stays gone for a while
    block = await op.in_state(State.Fault)
    assert block.fault_code == 4 and not block.status & StatusBit.ROBOT_LINK_OK
    homes = len(lines(cell, "HOME"))
    await sims.plc.command(Command.RESET)  # acknowledged (the handshake completes) ...
    await asyncio.sleep(0.3)
    block = sims.plc.status()
    assert block.state == State.Fault and block.fault_code == 4, "... and ignored"
    assert len(lines(cell, "HOME")) == homes
    await sims.robot.start()  # same port: the supervisor relinks
    await op.until(lambda b: bool(b.status & StatusBit.ROBOT_LINK_OK), "ROBOT_LINK_OK back")
    await sims.plc.command(Command.RESET)
    block = await op.in_state(State.Calibrated)
    assert block.fault_code == 0 and len(lines(cell, "HOME")) == homes + 1
    await cell.runtime.close()
    transitions = [(m.json()["source"], m.json()["dest"]) for m in RecordingReader(
        cell.runtime.recording, topics=[schemas.TRANSITION])]  # type: ignore[arg-type]
    assert transitions.count(("Fault", "Reset")) == 1, "no Fault -> Reset -> Fault 4"


# --- the aborted calibration ----------------------------------------------------------


async def test_an_aborted_calibration_is_recorded_with_its_frames_and_replays_as_one(
        tmp_path: Path, cell_on: Callable[..., Any]) -> None:
    logs = tmp_path / "logs"
    cell: SimCell = await cell_on(logs, calibration_frames=400)  # a 2 s window at 200 Hz
    op, sims = cell.operator, cell.sims
    await op.ready()
    sims.scene.T_R0_R = sims.robot.pose
    sims.scene.rod_visible, sims.scene.valve_visible = True, False
    await sims.plc.command(Command.CALIBRATE)
    await asyncio.sleep(0.5)  # inside the T-rod window
    sims.plc.set_safety(True, False, True)
    block = await op.in_state(State.Fault)
    assert block.fault_code == 2
    sims.plc.set_safety(True, True, True)
    await sims.plc.command(Command.RESET)
    await op.in_state(State.Idle)
    sims.scene.rod_visible = False  # a CALIBRATE that fails its checks: only the casting
    sims.scene.valve_visible = True
    await sims.plc.command(Command.CALIBRATE)
    assert (await op.in_state(State.Fault)).fault_code == 12
    await cell.runtime.close()
    result = replay(expand_paths([logs]))
    rows = [(r.kind, r.verdict, r.fault.split(":")[0]) for r in result.rows]
    assert rows == [("calibration", Verdict.ABORTED, "2 GUARD_OPEN"),
                    ("calibration", Verdict.FAULT_REPRODUCED, "12 CALIBRATION_INVALID")], rows
    aborted = result.rows[0]
    assert 0 < aborted.frames < 400, "the frames that arrived before the guard opened"
    assert aborted.result == "fault" and aborted.cycle_id.endswith("-calibration")
