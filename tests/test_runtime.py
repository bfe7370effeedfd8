"""The runtime end to end over loopback with the real simulators: cycles, every fault code of
the contract provoked and checked on the wire, the PLC and the record, and RESET from each."""

from __future__ import annotations

import asyncio
import gc
import io
import json
import os
import re
import signal
import socket
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog
from structlog.testing import capture_logs

from cellctl.calibration_store import CALIBRATION_FILE
from cellctl.commands import run as run_command
from cellctl.config import CellConfig, example_config_path, load_config
from cellctl.contract import Command, StatusBit
from cellctl.demo import Operator, SimCell, Sims, sim_cell
from cellctl.io.robot import RobotClient
from cellctl.logs import configure_logging
from cellctl.record import schemas
from cellctl.record.reader import RecordingReader
from cellctl.record.rotation import recording_files
from cellctl.runtime import CellRuntime, activities, journal
from cellctl.states import State
from cellctl.systemd import Notifier, WatchdogFeeder
from cellctl.transform import Oat, Transform

pytestmark = pytest.mark.slow

RECIPE = 103


def fast(cfg: CellConfig) -> CellConfig:
    """The reference cell with short windows and time limits, so faults show quickly."""
    return cfg.model_copy(update={
        "solver": cfg.solver.model_copy(update={"calibration_frames": 20,
                                                "measure_timeout": 0.6}),
        "robot": cfg.robot.model_copy(update={"speed": 1000.0, "home_speed": 1000.0,
                                              "motion_margin": 0.5, "ack_timeout": 0.3}),
    })


@pytest.fixture
def base() -> CellConfig:
    return fast(load_config(example_config_path()))


@pytest.fixture
async def cell(tmp_path: Path, base: CellConfig) -> AsyncIterator[SimCell]:
    async with sim_cell(base, state_dir=tmp_path / "state", log_dir=tmp_path / "logs",
                        speed_scale=1.0, rate_hz=200.0, say=lambda _: None) as c:
        yield c


# --- operator steps -------------------------------------------------------------------


async def start(cell: SimCell, code: int = RECIPE) -> None:
    await cell.operator.ready()
    recipe = cell.cfg.recipe(code)
    if recipe is not None:
        cell.operator.place_casting(recipe)
    cell.sims.plc.set_valve_code(code)
    await cell.sims.plc.command(Command.START)


async def moving(cell: SimCell) -> None:
    await start(cell)
    await cell.operator.in_state(State.Moving)
    await asyncio.sleep(0.05)


async def welding(cell: SimCell) -> None:
    await start(cell)
    await cell.operator.in_state(State.AwaitingWeld)


def lines(cell: SimCell, verb: str) -> list[tuple[float, str]]:
    return [(t, ln) for t, ln in cell.sims.robot.received if ln.startswith(verb + " ")]


def recorded(cell: SimCell, topic: str) -> list[dict[str, object]]:
    path = cell.runtime.recording
    assert path is not None
    return [m.json() for m in RecordingReader(path, topics=[topic])]


async def recover(cell: SimCell, to: State = State.Calibrated) -> None:
    """Clear the cause, RESET, and check the robot was sent home and is there."""
    sims, rt = cell.sims, cell.runtime
    sims.robot.clear()
    sims.mocap.resume()
    sims.plc.resume_heartbeat()
    sims.scene.valve_visible = True
    sims.plc.set_safety(True, True, True)
    await until(lambda: rt.robot.connected and rt.plc.connected, "links up")
    homes = len(lines(cell, "HOME"))
    await sims.plc.command(Command.RESET)
    block = await cell.operator.in_state(State.Calibrated, State.Idle)
    assert block.state == to and block.fault_code == 0
    assert len(lines(cell, "HOME")) == homes + 1, "RESET sends the robot home"
    assert Transform.identity().distance_to(sims.robot.pose)[0] < 0.01
    if to == State.Calibrated:
        await cell.operator.until(lambda b: bool(b.status & StatusBit.READY), "READY")


async def until(test: Callable[[], bool], what: str, timeout: float = 10.0) -> None:
    async with asyncio.timeout(timeout):
        while not test():
            await asyncio.sleep(0.01)


# --- the happy path --------------------------------------------------------------------


async def test_calibration_and_cycles_are_mirrored_and_recorded(
        cell: SimCell, tmp_path: Path) -> None:
    op, plc = cell.operator, cell.sims.plc
    await op.calibrate()
    assert (tmp_path / "state" / CALIBRATION_FILE).is_file()
    for n in (1, 2):
        report = await op.cycle(n, 2, RECIPE)
        assert report.ok, report.note
        assert report.error_mm is not None and report.error_mm < 2.0
        assert report.error_deg is not None and report.error_deg < 0.5
    block = plc.status()
    assert block.state == State.Calibrated and block.cycle_count == 2
    assert block.status == (StatusBit.READY | StatusBit.CALIBRATED | StatusBit.RECORDING_OK
                            | StatusBit.ROBOT_LINK_OK | StatusBit.MOCAP_LINK_OK)
    moves = lines(cell, "MOVE")
    assert len(moves) == 2 and len(lines(cell, "HOME")) == 2
    # last_motion on the PLC is the last MOVE, in 0.1 mm / 0.01 deg
    sent = Oat(*(float(v) for v in moves[-1][1].split()[2:8]))
    assert all(abs(a - b) <= 0.051 for a, b in zip(block.last_motion or (), sent, strict=True))
    await cell.runtime.close()
    summaries = recorded(cell, schemas.CYCLE)
    assert [s["result"] for s in summaries] == ["ok", "ok"]
    ids = [str(s["cycle_id"]) for s in summaries]
    assert all(re.fullmatch(r"\d{8}T\d{6}-[12]", i) for i in ids) and len(set(ids)) == 2
    assert set(summaries[0]["phases"]) == {"measure", "move", "weld", "home"}  # type: ignore
    solutions = recorded(cell, schemas.SOLUTION)
    assert [s["cycle_id"] for s in solutions] == ids
    windows = [f["window"] for f in recorded(cell, schemas.MOCAP)]
    assert windows.count("calibration") == 20 and windows.count("measure") == 20
    motions = recorded(cell, schemas.ROBOT_MOTION)
    assert [m["kind"] for m in motions] == ["move", "home", "move", "home"]
    trans = [(t["source"], t["dest"]) for t in recorded(cell, schemas.TRANSITION)]
    assert trans[:2] == [("Idle", "Calibrated"), ("Calibrated", "Measuring")]
    assert ("Reset", "Calibrated") in trans
    tx = [r["line"] for r in recorded(cell, schemas.ROBOT_LINES) if r["direction"] == "tx"]
    assert any(str(line).startswith("MOVE ") for line in tx)
    assert recorded(cell, schemas.PLC_OUT) and recorded(cell, schemas.PLC_IN)


async def test_every_log_line_of_a_cycle_carries_its_id(cell: SimCell) -> None:
    out = io.StringIO()
    configure_logging("info", json=True, stream=out)
    try:
        await cell.operator.calibrate()
        assert (await cell.operator.cycle(1, 1, RECIPE)).ok
    finally:
        structlog.reset_defaults()
    events = [json.loads(line) for line in out.getvalue().splitlines()]
    cycle = [e for e in events if e["event"] in ("cycle_started", "solved", "motion_sent",
                                                 "transition", "cycle_ended")
             and e.get("cycle_id") and not e["cycle_id"].endswith("calibration")]
    assert {e["event"] for e in cycle} == {"cycle_started", "solved", "motion_sent",
                                          "transition", "cycle_ended"}
    assert len({e["cycle_id"] for e in cycle}) == 1
    calibration = [e for e in events if e["event"] == "calibration_done"]
    assert calibration[0]["cycle_id"].endswith("-calibration")
    # lines of the PLC poll task (created long before the cycle) carry the id too
    cycle_id = cycle[0]["cycle_id"]
    welds = [e for e in events if e["event"] == "plc_command" and e["command"] == "WELD_DONE"]
    assert [e.get("cycle_id") for e in welds] == [cycle_id]
    # and every line is in the recording's /log topic as well
    await cell.runtime.close()
    texts = [str(m["message"]) for m in recorded(cell, schemas.LOG)]
    assert any(t.startswith("cycle_started ") and f'cycle_id="{cycle_id}"' in t for t in texts)
    assert any(t.startswith("plc_command ") and "WELD_DONE" in t for t in texts)


async def test_the_weld_done_line_carries_its_cycle_id_however_late_the_poll_thread_runs(
        cell: SimCell) -> None:
    """The poll thread hands an edge to the loop before anything else: a line it wrote after
    (the thread held up on a loaded machine) could come after the cycle ended, without its
    id. Here a PLC command line from that thread waits for the end of the run in progress."""
    out = io.StringIO()
    configure_logging("info", json=True, stream=out)
    journal = cell.runtime.journal

    def late_poll_thread(logger: Any, method: str, event: Any) -> Any:
        if threading.current_thread().name == "plc-poll" and event["event"] == "plc_command":
            deadline = time.monotonic() + 2.0
            while journal.run is not None and time.monotonic() < deadline:
                time.sleep(0.005)
        return event

    structlog.configure(processors=[late_poll_thread, *structlog.get_config()["processors"]])
    try:
        await cell.operator.calibrate()
        report = await cell.operator.cycle(1, 1, RECIPE)
    finally:
        structlog.reset_defaults()
    assert report.ok, report.note
    events = [json.loads(line) for line in out.getvalue().splitlines()]
    [started] = [e for e in events if e["event"] == "cycle_started"]
    welds = [e for e in events if e["event"] == "plc_command" and e["command"] == "WELD_DONE"]
    assert [e.get("cycle_id") for e in welds] == [started["cycle_id"]]


async def test_what_start_up_made_is_out_of_the_collectors_way_while_the_cell_runs(
        cell: SimCell) -> None:
    """A full collection walks every object it tracks with the GIL held, and every thread
    waits, the PLC poll too: over the whole heap that took most of a second on a loaded
    machine (PLC_LOST mid-cycle). While the cell runs the start-up heap is frozen."""
    rt = cell.runtime
    assert gc.get_freeze_count() > 0
    assert not any(o is rt or o is rt.journal for o in gc.get_objects())  # not walked
    await cell.operator.calibrate()
    assert (await cell.operator.cycle(1, 1, RECIPE)).ok
    await rt.close()
    assert gc.get_freeze_count() == 0  # what the cell held may be collected again


# --- every fault code ----------------------------------------------------------------------


async def estop(cell: SimCell) -> None:
    await moving(cell)
    cell.sims.plc.set_safety(False, True, True)


async def guard_open(cell: SimCell) -> None:
    await moving(cell)
    cell.sims.plc.set_safety(True, False, True)


async def robot_not_ready(cell: SimCell) -> None:
    await moving(cell)
    cell.sims.plc.set_safety(True, True, False)


async def plc_lost(cell: SimCell) -> None:
    await moving(cell)
    cell.sims.plc.pause_heartbeat()


async def robot_lost(cell: SimCell) -> None:
    await moving(cell)
    cell.sims.robot.inject("drop")


async def robot_error(cell: SimCell) -> None:
    cell.sims.robot.inject("err", code=42, text="collision detected")
    await start(cell)


async def robot_timeout(cell: SimCell) -> None:
    cell.sims.robot.inject("hang")
    await start(cell)


async def mocap_lost(cell: SimCell) -> None:
    cell.sims.mocap.pause()
    await start(cell)


async def markers_invalid(cell: SimCell) -> None:
    await cell.operator.ready()
    cell.operator.place_casting(cell.cfg.recipes[RECIPE])
    cell.sims.scene.valve_visible = False
    cell.sims.plc.set_valve_code(RECIPE)
    await cell.sims.plc.command(Command.START)


async def out_of_limits(cell: SimCell) -> None:
    await cell.operator.ready()
    pose = cell.operator.place_casting(cell.cfg.recipes[RECIPE])
    far = pose.translation + np.array([1500.0, 0.0, 0.0])  # beyond limits.x
    cell.sims.scene.T_C_V = Transform(pose.rotation, far)
    cell.sims.plc.set_valve_code(RECIPE)
    await cell.sims.plc.command(Command.START)


async def unknown_recipe(cell: SimCell) -> None:
    await start(cell, code=999)


async def not_calibrated(cell: SimCell) -> None:
    await start(cell)


async def calibration_invalid(cell: SimCell) -> None:
    await cell.operator.ready()
    cell.sims.scene.rod_visible = False  # only the casting in view
    cell.sims.scene.valve_visible = True
    await cell.sims.plc.command(Command.CALIBRATE)


async def internal(cell: SimCell) -> None:
    await start(cell)


async def estop_at_start(cell: SimCell) -> None:
    await cell.operator.ready()
    cell.sims.plc.set_safety(False, True, True)
    await cell.operator.until(lambda b: not b.status & StatusBit.READY, "READY drops")
    cell.sims.plc.set_valve_code(RECIPE)
    await cell.sims.plc.command(Command.START)


async def estop_while_welding(cell: SimCell) -> None:
    await welding(cell)
    cell.sims.plc.set_safety(False, True, True)


async def guard_open_while_homing(cell: SimCell) -> None:
    await welding(cell)
    await cell.sims.plc.command(Command.WELD_DONE)
    await cell.operator.in_state(State.Reset)
    await asyncio.sleep(0.05)
    cell.sims.plc.set_safety(True, False, True)


Provoke = Callable[[SimCell], Awaitable[None]]
#: name: (provoke, fault code, MOVE/HOME lines sent before the fault, the last one still
#: under way when it came, state after RESET, calibrate first)
FAULT_CASES: dict[str, tuple[Provoke, int, int, bool, State, bool]] = {
    "ESTOP": (estop, 1, 1, True, State.Calibrated, True),
    "GUARD_OPEN": (guard_open, 2, 1, True, State.Calibrated, True),
    "PLC_LOST": (plc_lost, 3, 1, True, State.Calibrated, True),
    "ROBOT_LOST": (robot_lost, 4, 1, True, State.Calibrated, True),
    "ROBOT_ERROR": (robot_error, 5, 1, True, State.Calibrated, True),
    "ROBOT_TIMEOUT": (robot_timeout, 6, 1, True, State.Calibrated, True),
    "MOCAP_LOST": (mocap_lost, 7, 0, False, State.Calibrated, True),
    "MARKERS_INVALID": (markers_invalid, 8, 0, False, State.Calibrated, True),
    "OUT_OF_LIMITS": (out_of_limits, 9, 0, False, State.Calibrated, True),
    "NOT_CALIBRATED": (not_calibrated, 10, 0, False, State.Idle, False),
    "UNKNOWN_RECIPE": (unknown_recipe, 11, 0, False, State.Calibrated, True),
    "CALIBRATION_INVALID": (calibration_invalid, 12, 0, False, State.Idle, False),
    "ROBOT_NOT_READY": (robot_not_ready, 13, 1, True, State.Calibrated, True),
    "INTERNAL": (internal, 99, 0, False, State.Calibrated, True),
    "ESTOP at START": (estop_at_start, 1, 0, False, State.Calibrated, True),
    "ESTOP while welding": (estop_while_welding, 1, 1, False, State.Calibrated, True),
    "GUARD_OPEN while homing": (guard_open_while_homing, 2, 2, True, State.Calibrated, True),
}


@pytest.mark.parametrize("case", list(FAULT_CASES))
async def test_fault_stops_reaches_plc_and_record_then_reset(
        case: str, cell: SimCell, monkeypatch: pytest.MonkeyPatch) -> None:
    provoke, code, sent, under_way, after_reset, calibrate = FAULT_CASES[case]
    if case == "INTERNAL":
        def boom(*args: object) -> None:
            raise RuntimeError("boom in the solver")
        monkeypatch.setattr(activities, "solve_cycle", boom)
    if calibrate:
        await cell.operator.calibrate()
    robot = cell.sims.robot
    await provoke(cell)
    block = await cell.operator.in_state(State.Fault)
    assert block.fault_code == code
    assert block.status & StatusBit.FAULT and not block.status & StatusBit.READY
    motions = sorted(lines(cell, "MOVE") + lines(cell, "HOME"))
    assert len(motions) == sent, motions
    if under_way:
        last_motion_t = motions[-1][0]
        if case != "ROBOT_LOST":  # a dropped link cannot carry STOP: the robot holds by itself
            await until(lambda: any(t > last_motion_t for t, _ in lines(cell, "STOP")),
                        "STOP after the motion")
        await until(lambda: not robot.moving, "robot stopped")
    await asyncio.sleep(0.1)
    assert not robot.moving
    assert len(lines(cell, "MOVE") + lines(cell, "HOME")) == sent, "nothing resumed"
    await recover(cell, after_reset)
    if case == "INTERNAL":
        monkeypatch.undo()
    await cell.runtime.close()
    faults = recorded(cell, schemas.FAULT)
    assert faults[0]["code"] == code and faults[0]["name"]
    if case == "INTERNAL":
        assert "boom in the solver" in str(faults[0]["reason"])


async def test_guard_open_while_welding_is_no_fault_and_weld_done_waits(cell: SimCell) -> None:
    await cell.operator.calibrate()
    await welding(cell)
    plc, op = cell.sims.plc, cell.operator
    plc.set_safety(True, False, True)
    await asyncio.sleep(0.1)
    await plc.command(Command.WELD_DONE)  # acked, but not taken while the guard is open
    await asyncio.sleep(0.1)
    block = plc.status()
    assert block.state == State.AwaitingWeld and block.status & StatusBit.IN_POSITION
    assert not lines(cell, "HOME") and not cell.sims.robot.moving
    plc.set_safety(True, True, True)
    await asyncio.sleep(0.1)
    await plc.command(Command.WELD_DONE)
    block = await op.until(lambda b: b.state == State.Calibrated and b.cycle_count == 1, "home")
    assert len(lines(cell, "HOME")) == 1


async def test_reset_while_safety_not_ok_is_ignored(cell: SimCell) -> None:
    await cell.operator.calibrate()
    await estop(cell)
    await cell.operator.in_state(State.Fault)
    homes = len(lines(cell, "HOME"))
    await cell.sims.plc.command(Command.RESET)  # acked by the handshake
    await asyncio.sleep(0.2)
    block = cell.sims.plc.status()
    assert block.state == State.Fault and block.fault_code == 1
    assert len(lines(cell, "HOME")) == homes
    await recover(cell)


async def test_robot_not_at_home_at_start_up_needs_a_reset(
        tmp_path: Path, base: CellConfig) -> None:
    sims = await Sims.start(base, speed_scale=1.0, rate_hz=200.0)
    cfg = sims.config(base)
    try:
        # somebody moved the robot while cellctl was down
        jog = RobotClient(cfg.robot)
        await jog.connect()
        await jog.move(Oat(50.0, 0.0, -30.0, 0.0, 0.0, 0.0)).done
        await jog.close()
        sent_before = len(sims.robot.received)
        rt = CellRuntime(cfg, state_dir=tmp_path / "state", log_dir=tmp_path / "logs")
        cell = SimCell(sims, cfg, rt, Operator(sims, cfg, np.random.default_rng(0),
                                               say=lambda _: None))
        await rt.start()
        try:
            sims.plc.set_safety(True, True, True)
            block = await cell.operator.in_state(State.Fault)
            assert block.fault_code == 99
            await asyncio.sleep(0.3)
            later = [ln for _, ln in sims.robot.received[sent_before:]]
            assert not [ln for ln in later if ln.startswith(("MOVE", "HOME"))]
            await recover(cell, State.Idle)
        finally:
            await rt.close()
        faults = recorded(cell, schemas.FAULT)
        assert faults[0]["code"] == 99 and "not at home" in str(faults[0]["reason"])
    finally:
        await sims.stop()


# --- cycle ids -------------------------------------------------------------------------------


def test_id_sequence_only_goes_up_and_survives_a_restart(tmp_path: Path) -> None:
    path = tmp_path / "state" / journal.SEQUENCE_FILE
    ids = journal.IdSequence(path)
    assert [ids.next("cycle"), ids.next("cycle"), ids.next("calibration")] == [1, 2, 1]
    again = journal.IdSequence(path)  # the next process
    assert (again.next("cycle"), again.next("calibration")) == (3, 2)
    path.write_text('{"cycle": -4, "calibration": 1}')
    with capture_logs() as logs:
        damaged = journal.IdSequence(path)
    assert damaged.next("cycle") == 1
    assert logs[0]["event"] == "id_sequence_reset" and "'cycle'" in logs[0]["reason"]


async def test_a_faulted_cycle_and_the_next_in_the_same_second_have_two_ids(
        cell: SimCell, monkeypatch: pytest.MonkeyPatch) -> None:
    await cell.operator.calibrate()
    monkeypatch.setattr(journal, "stamp", lambda t=None: "20250102T030405")
    await markers_invalid(cell)  # the cycle faults: cycle_count stays 0
    await cell.operator.in_state(State.Fault)
    await recover(cell)
    assert (await cell.operator.cycle(2, 2, RECIPE)).ok
    await cell.runtime.close()
    summaries = recorded(cell, schemas.CYCLE)
    assert [s["result"] for s in summaries] == ["fault", "ok"]
    assert [s["cycle_id"] for s in summaries] == ["20250102T030405-1", "20250102T030405-2"]


# --- the calibration's record ------------------------------------------------------------


async def test_calibration_result_is_recorded_before_its_flush(
        cell: SimCell, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rec = cell.runtime.recorder
    assert rec is not None
    calls: list[tuple[str, bool]] = []
    def spying(name: str) -> Callable[..., None]:
        real = getattr(rec, name)

        def spy(*args: Any, **kwargs: Any) -> None:
            calls.append((name, (tmp_path / "state" / CALIBRATION_FILE).is_file()))
            real(*args, **kwargs)
        return spy

    for name in ("calibration_result", "set_calibration", "end_cycle"):
        monkeypatch.setattr(rec, name, spying(name))
    await cell.operator.calibrate()
    assert calls == [("calibration_result", True), ("set_calibration", True),
                     ("end_cycle", True)]
    calls.clear()
    await calibration_invalid(cell)  # a failed recalibration is ended and flushed as well
    await cell.operator.in_state(State.Fault)
    await until(lambda: len(calls) == 2, "end of the failed calibration")
    assert [c for c, _ in calls] == ["calibration_result", "end_cycle"]


# --- log lines ---------------------------------------------------------------------------


async def test_the_recording_keys_split_and_prune_the_files(tmp_path: Path,
                                                            base: CellConfig) -> None:
    rec = base.recording.model_copy(update={"split_hours": 0.3 / 3600, "keep_files": 2})
    cfg = base.model_copy(update={"recording": rec})
    logs = tmp_path / "logs"
    async with sim_cell(cfg, state_dir=tmp_path / "state", log_dir=logs, speed_scale=1.0,
                        rate_hz=200.0, say=lambda _: None) as cell:
        await cell.operator.calibrate()
        await asyncio.sleep(2.5)  # a file 0.3 s old is split at the next flush tick (1 s)
        assert cell.runtime.recorder.stats.files >= 3
    assert len(recording_files(logs)) == 2


def test_a_log_line_that_cannot_be_written_is_lost_not_raised() -> None:
    """stdout gone (journald restarted: EPIPE): the code that logs goes on."""
    class Gone(io.StringIO):
        def write(self, text: str) -> int:
            raise BrokenPipeError(32, "Broken pipe")

    configure_logging("info", json=True, stream=Gone())
    try:
        structlog.get_logger().error("plc_lost", reason="test")
    finally:
        structlog.reset_defaults()


async def test_log_lines_land_in_the_recording_without_configure_logging(
        cell: SimCell) -> None:
    await cell.operator.calibrate()
    await cell.runtime.close()
    texts = [str(m["message"]) for m in recorded(cell, schemas.LOG)]
    assert any(t.startswith("calibration_done ") and "-calibration" in t for t in texts)


# --- the systemd watchdog ------------------------------------------------------------------


class CountingFeeder(WatchdogFeeder):
    """A feeder that counts `progress()` (no systemd here)."""

    def __init__(self) -> None:
        super().__init__(Notifier({}), interval=0.4)  # the runtime looks every 50 ms
        self.calls = 0

    def progress(self) -> None:
        self.calls += 1


async def progress_in(feeder: CountingFeeder, seconds: float) -> int:
    before = feeder.calls
    await asyncio.sleep(seconds)
    return feeder.calls - before


async def test_watchdog_is_fed_while_the_plc_poll_loop_turns_even_when_the_plc_is_lost(
        tmp_path: Path, base: CellConfig) -> None:
    sims = await Sims.start(base, speed_scale=1.0, rate_hz=200.0)
    cfg = sims.config(base)
    cfg = cfg.model_copy(update={"plc": cfg.plc.model_copy(update={
        "reconnect_min": 1.5, "reconnect_max": 1.5})})
    feeder = CountingFeeder()
    rt = CellRuntime(cfg, state_dir=tmp_path / "state", log_dir=tmp_path / "logs",
                     watchdog=feeder)
    released = threading.Event()
    await rt.start()
    try:
        await until(lambda: rt.plc.connected, "PLC up")
        assert await progress_in(feeder, 0.3) >= 2
        await sims.plc.stop()  # PLC lost: reconnect attempts 1.5 s apart
        await until(lambda: not rt.plc.connected, "PLC lost")
        assert rt.state == State.Fault
        for _ in range(3):  # at most one connection attempt in these 1.2 s
            assert await progress_in(feeder, 0.4) >= 1, "a lost PLC is no hang"
        await sims.plc.start()
        await until(lambda: rt.plc.connected, "PLC back")

        def hang() -> None:  # a Modbus request that never returns (until the test ends)
            released.wait()

        rt.plc._poll = hang  # type: ignore[method-assign]
        await asyncio.sleep(0.2)
        assert await progress_in(feeder, 0.5) == 0, "a hung poll loop must starve the watchdog"
    finally:
        released.set()
        await rt.close()
        await sims.stop()


async def test_no_watchdog_ping_follows_stopping(
        tmp_path: Path, base: CellConfig, monkeypatch: pytest.MonkeyPatch) -> None:
    """`cellctl run` stops the watchdog before it says STOPPING=1 (a ping every 5 ms here,
    so a feeder still running during close() would be heard after it)."""
    sims = await Sims.start(base, speed_scale=1.0, rate_hz=200.0)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify.sock"))
    sock.setblocking(False)
    for key, value in {"NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "10000",
                       "STATE_DIRECTORY": str(tmp_path / "sd"),
                       "LOGS_DIRECTORY": str(tmp_path / "ld")}.items():
        monkeypatch.setenv(key, value)
    messages: list[str] = []

    async def listen() -> None:
        loop = asyncio.get_running_loop()
        while True:
            messages.append((await loop.sock_recv(sock, 4096)).decode())

    listener = asyncio.create_task(listen())
    cfg = sims.config(base)  # a poll every 2 ms: the feeder has progress at every ping
    cfg = cfg.model_copy(update={"plc": cfg.plc.model_copy(update={"poll_period": 0.002})})
    serving = asyncio.create_task(run_command.serve(cfg))
    try:
        await until(lambda: any("WATCHDOG=1" in m for m in messages), "a watchdog ping")
        os.kill(os.getpid(), signal.SIGTERM)  # serve() took SIGTERM over from the default
        assert await asyncio.wait_for(serving, 10.0) == 0
        await asyncio.sleep(0.05)
    finally:
        serving.cancel()
        listener.cancel()
        sock.close()
        await sims.stop()
    assert "STOPPING=1" in messages[-1], messages[-3:]


# --- review findings: a stale safety picture, a robot back mid-motion, a dead task ----------


async def test_plc_back_with_the_estop_chain_open_does_not_take_reset(cell: SimCell) -> None:
    """The bits seen before a PLC loss are forgotten: RESET needs them seen 1 again."""
    await cell.operator.calibrate()
    await plc_lost(cell)
    await cell.operator.in_state(State.Fault)
    plc = cell.sims.plc
    plc.set_safety(False, True, True)
    plc.resume_heartbeat()
    await until(lambda: cell.runtime.plc.connected, "PLC back")
    homes = len(lines(cell, "HOME"))
    await plc.command(Command.RESET)
    await asyncio.sleep(0.2)
    block = plc.status()
    assert block.state == State.Fault and block.fault_code == 3, "the root cause stays"
    assert len(lines(cell, "HOME")) == homes
    await recover(cell)


async def test_robot_link_back_in_fault_hears_stop_first_and_no_motion(cell: SimCell) -> None:
    await cell.operator.calibrate()
    await robot_lost(cell)
    await cell.operator.in_state(State.Fault)
    rt, robot = cell.runtime, cell.sims.robot
    await until(lambda: rt.robot.connected, "robot link back")
    await until(lambda: bool(lines(cell, "STOP")), "STOP after the reconnect")
    back = max(t for t, ln in robot.received if ln.startswith("WHERE "))
    after = [ln.split()[0] for t, ln in robot.received if t >= back]
    assert "STOP" in after and not {"MOVE", "HOME"} & set(after)
    stops = len(lines(cell, "STOP"))
    cell.sims.plc.set_safety(True, False, True)  # a bit that falls in Fault: STOP again
    await until(lambda: len(lines(cell, "STOP")) > stops, "STOP on a falling bit")
    await recover(cell)


async def test_a_runtime_task_that_dies_is_a_fault_and_starves_the_watchdog(
        tmp_path: Path, base: CellConfig) -> None:
    sims = await Sims.start(base, speed_scale=1.0, rate_hz=200.0)
    feeder = CountingFeeder()
    rt = CellRuntime(sims.config(base), state_dir=tmp_path / "state",
                     log_dir=tmp_path / "logs", watchdog=feeder)
    await rt.start()
    try:
        await until(lambda: rt.plc.connected, "PLC up")
        assert await progress_in(feeder, 0.3) >= 2

        async def broken() -> None:
            raise RuntimeError("event pump broke")

        rt.plc.next_event = broken  # type: ignore[method-assign,assignment]
        sims.plc.set_safety(True, True, False)  # an event, so the pump asks for it
        await until(lambda: rt.state == State.Fault, "fault")
        assert rt.status.fault_code == 99
        await asyncio.sleep(0.1)
        assert await progress_in(feeder, 0.5) == 0, "a dead task must starve the watchdog"
    finally:
        await rt.close()
        await sims.stop()


async def test_a_fault_during_the_calibration_save_leaves_the_previous_file(
        cell: SimCell, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The save thread outlives the cancelled task: the file it wrote is rolled back, so
    disk and memory agree (no calibration here, before and after)."""
    import threading
    import time as time_module

    saving = threading.Event()
    real_save = activities.save_calibration

    def slow_save(result: Any, path: Path) -> None:
        saving.set()
        time_module.sleep(0.4)
        real_save(result, path)

    monkeypatch.setattr(activities, "save_calibration", slow_save)
    await cell.operator.ready()
    scene = cell.sims.scene  # the T-rod on the flange at home, as Operator.calibrate sets it
    scene.T_R0_R = cell.sims.robot.pose
    scene.rod_visible, scene.valve_visible = True, False
    await cell.sims.plc.command(Command.CALIBRATE)
    await until(saving.is_set, "the save started")
    cell.sims.plc.set_safety(True, False, True)  # the guard opens during the save
    await cell.operator.in_state(State.Fault)
    calibration_file = tmp_path / "state" / CALIBRATION_FILE
    await asyncio.sleep(0.8)  # the thread has written by now, and been rolled back
    assert not calibration_file.exists()
    assert cell.runtime.calibration is None
    await recover(cell, to=State.Idle)
