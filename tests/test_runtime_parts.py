"""The runtime's parts on their own: the journal against a real recorder and file, the
activities, the motion gate and the supervisor against fake drivers (the runs against the
simulators are in test_runtime.py)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import structlog

from cellctl.config import CellConfig, example_config_path, load_config
from cellctl.contract import Safety, State
from cellctl.faults import CellFault, FaultCode
from cellctl.io.backoff import Backoff
from cellctl.io.mocap import MarkerFrame
from cellctl.io.robot import Motion
from cellctl.record import Recorder, RecorderState, RunMetadata, schemas
from cellctl.record.reader import RecordingReader
from cellctl.runtime.activities import Activities, MotionGate
from cellctl.runtime.journal import CycleJournal, IdSequence, RunId
from cellctl.runtime.supervisor import Supervisor
from cellctl.states import HomeChecked, HomeDone, MotionDone
from cellctl.systemd import Notifier, WatchdogFeeder
from cellctl.transform import Oat

OK = Safety(True, True, True)
OAT = Oat(10.0, -5.0, -100.0, 1.0, 2.0, 3.0)
HOME = Oat(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@pytest.fixture
def cfg() -> CellConfig:
    return load_config(example_config_path())


@pytest.fixture
def journal(tmp_path: Path) -> Iterator[CycleJournal]:
    j = CycleJournal(Recorder(tmp_path / "logs", RunMetadata.for_run("")),
                     IdSequence(tmp_path / "sequence.json"))
    j.open()
    yield j
    j.close()


def read(journal: CycleJournal, topic: str) -> list[dict[str, object]]:
    journal.close()
    assert journal.path is not None
    return [m.json() for m in RecordingReader(journal.path, topics=[topic])]


# --- the journal ---------------------------------------------------------------------------


def test_run_ids_are_typed_and_written_as_before() -> None:
    assert str(RunId("cycle", 3, "20250102T030405")) == "20250102T030405-3"
    assert str(RunId("calibration", 2, "20250102T030405")) == "20250102T030405-2-calibration"


def test_a_cycle_keeps_its_id_until_the_input_that_ended_it_is_done(
        journal: CycleJournal) -> None:
    journal.begin_cycle(1, 103)
    cycle_id = journal.run_id
    assert cycle_id is not None and journal.run is not None and journal.run.kind == "cycle"
    journal.transition(State.Calibrated, State.Measuring, "start")
    # one input: the fault, the cycle's end, then its last transition (the machine's order)
    journal.fault(FaultCode.MARKERS_INVALID, "3 markers", State.Measuring, True)
    journal.end_cycle("fault", {"code": 5, "name": "MARKERS_INVALID", "reason": "3 markers"})
    journal.transition(State.Measuring, State.Fault, "fault")
    assert journal.run_id == cycle_id
    journal.settle()
    assert journal.run is None and journal.cycle is None
    journal.transition(State.Fault, State.Reset, "reset")  # between runs: no id
    transitions = read(journal, schemas.TRANSITION)
    assert [t["cycle_id"] for t in transitions] == [cycle_id, cycle_id, None]
    [summary] = read(journal, schemas.CYCLE)
    assert summary["cycle_id"] == cycle_id and summary["result"] == "fault"
    assert set(summary["phases"]) == {"measure"}  # type: ignore[arg-type]
    assert [f["cycle_id"] for f in read(journal, schemas.FAULT)] == [cycle_id]


def test_a_calibration_is_a_run_of_its_own_kind_without_a_summary(
        journal: CycleJournal) -> None:
    journal.begin_calibration()
    assert journal.run is not None and journal.run.kind == "calibration"
    journal.end_cycle("ok")  # no cycle open: nothing to end
    journal.settle()
    assert journal.run is not None, "a calibration ends only when it is told so"
    journal.end_calibration()
    journal.settle()
    journal.settle()  # twice is once
    assert journal.run is None
    assert read(journal, schemas.CYCLE) == []


def test_log_lines_carry_the_run_id(journal: CycleJournal) -> None:
    journal.begin_cycle(1, 103)
    structlog.get_logger().info("inside")
    journal.end_cycle("ok")
    journal.settle()
    structlog.get_logger().info("outside")
    lines = {str(m["message"]).split()[0]: str(m["message"]) for m in read(journal, schemas.LOG)}
    assert "cycle_id=" in lines["inside"] and "cycle_id=" not in lines["outside"]


def test_abort_closes_the_open_cycle_as_aborted(journal: CycleJournal) -> None:
    journal.begin_cycle(4, 103)
    journal.abort("cellctl shut down")
    assert journal.run is None
    [summary] = read(journal, schemas.CYCLE)
    assert summary["result"] == "aborted" and summary["fault"] == {"reason": "cellctl shut down"}


# --- the activities, with fake drivers ---------------------------------------------------------


class FakePlc:
    def __init__(self, connected: bool = True, safety: Safety = OK) -> None:
        self.connected, self.safety = connected, safety


class FakeRobot:
    """Answers at once: WHERE with `pose`, MOVE and HOME with a finished motion."""

    def __init__(self, pose: Oat = HOME) -> None:
        self.pose, self.sent = pose, list[str]()

    def _motion(self, verb: str, target: Oat) -> Motion:
        loop = asyncio.get_running_loop()
        ack, done = loop.create_future(), loop.create_future()
        ack.set_result(None)
        done.set_result(None)
        self.sent.append(verb)
        return Motion(len(self.sent), verb, target, 1.0, ack, done)

    def move(self, oat: Oat, speed: float | None = None) -> Motion:
        return self._motion("MOVE", oat)

    def home(self) -> Motion:
        return self._motion("HOME", HOME)

    async def where(self) -> Oat:
        return self.pose


class FakeMocap:
    """Frames of a scene where too few markers are seen."""

    async def collect(self, n: int, timeout: float,
                      into: list[MarkerFrame] | None = None) -> list[MarkerFrame]:
        frames = [] if into is None else into
        frames.extend(MarkerFrame(i, float(i), float(i), np.zeros((2, 3))) for i in range(n))
        return frames


def activities(cfg: CellConfig, journal: CycleJournal, tmp_path: Path, *,
               plc: FakePlc | None = None, robot: FakeRobot | None = None,
               ) -> tuple[Activities, FakeRobot, list[Oat | None]]:
    robot = robot or FakeRobot()
    sent: list[Oat | None] = []
    gate = MotionGate(plc or FakePlc(), robot, journal, lambda motion, oat: sent.append(oat))
    acts = Activities(cfg, robot=robot, mocap=FakeMocap(), gate=gate, journal=journal,
                      calibration=None, calibration_path=tmp_path / "calibration.json")
    return acts, robot, sent


async def test_the_gate_sends_and_records_a_motion(
        cfg: CellConfig, journal: CycleJournal, tmp_path: Path) -> None:
    acts, robot, sent = activities(cfg, journal, tmp_path)
    journal.begin_cycle(1, 103)
    assert await acts.move(OAT) == MotionDone()
    assert await acts.home() == HomeDone()
    assert robot.sent == ["MOVE", "HOME"] and sent == [OAT, None]
    assert journal.cycle is not None and journal.cycle.motion == OAT
    motions = read(journal, schemas.ROBOT_MOTION)
    assert [m["kind"] for m in motions] == ["move", "home"]


@pytest.mark.parametrize(("plc", "code"), [
    (FakePlc(connected=False), FaultCode.PLC_LOST),
    (FakePlc(safety=Safety(False, True, True)), FaultCode.ESTOP),
    (FakePlc(safety=Safety(True, False, True)), FaultCode.GUARD_OPEN),
    (FakePlc(safety=Safety(True, True, False)), FaultCode.ROBOT_NOT_READY),
])
async def test_the_gate_withholds_a_motion_without_the_plc_or_a_safety_bit(
        cfg: CellConfig, journal: CycleJournal, tmp_path: Path, plc: FakePlc,
        code: FaultCode) -> None:
    acts, robot, sent = activities(cfg, journal, tmp_path, plc=plc)
    for motion in (acts.move(OAT), acts.home()):
        with pytest.raises(CellFault) as err:
            await motion
        assert err.value.code == code and "withheld" in err.value.reason
    assert robot.sent == [] and sent == []


@pytest.mark.parametrize("required", [True, False])
async def test_the_gate_withholds_a_move_while_the_recorder_is_short_of_space(
        cfg: CellConfig, tmp_path: Path, required: bool) -> None:
    """A reserve no disk has: the recorder writes, but its free-space check says LOW_SPACE
    at the open; a required recording withholds every MOVE, never a HOME."""
    low = CycleJournal(Recorder(tmp_path / "logs", RunMetadata.for_run(""), reserve_bytes=2**62),
                       IdSequence(tmp_path / "sequence.json"))
    low.open()
    try:
        health = low.recording_health
        assert health.state is RecorderState.LOW_SPACE and health.writing and not health.ok
        robot = FakeRobot()
        sent: list[Oat | None] = []
        gate = MotionGate(FakePlc(), robot, low, lambda motion, oat: sent.append(oat),
                          recording_required=required)
        if required:
            with pytest.raises(CellFault) as err:
                gate.send("move", OAT)
            assert err.value.code == FaultCode.RECORDING_FAILED
            assert "MOVE withheld" in err.value.reason and "below the reserve" in err.value.reason
        else:
            gate.send("move", OAT)
        gate.send("home", None)
        assert robot.sent == (["HOME"] if required else ["MOVE", "HOME"])
    finally:
        low.close()


async def test_an_aborted_window_is_recorded_with_its_run(
        cfg: CellConfig, journal: CycleJournal) -> None:
    """The run ends (a fault cancelled the collecting task) before the window closes: its
    frames and the calibration's end are recorded under its id; the late close adds none."""
    journal.begin_calibration()
    frames = journal.open_window("calibration")
    frames += [MarkerFrame(i, float(i), float(i), np.zeros((4, 3))) for i in range(3)]
    journal.fault(FaultCode.GUARD_OPEN, "GUARD_OK fell", State.Idle, latched=True)
    journal.end_calibration()
    journal.settle()
    journal.close_window(frames)  # the cancelled task's finally, later
    run = [m for m in read(journal, schemas.MOCAP)]
    assert len(run) == 3 and len({m["cycle_id"] for m in run}) == 1
    assert str(run[0]["cycle_id"]).endswith("-calibration")
    results = [m for m in read(journal, schemas.CALIBRATION) if m["event"] == "result"]
    assert results == [{"cycle_id": run[0]["cycle_id"], "event": "result", "calibration": None,
                        "error": "GUARD_OPEN: GUARD_OK fell"}]


@pytest.mark.parametrize(("pose", "at_home"), [
    (Oat(0.5, 0.0, 0.0, 0.0, 0.0, 0.0), True),
    (Oat(2.0, 0.0, 0.0, 0.0, 0.0, 0.0), False),
    (Oat(0.0, 0.0, 0.0, 0.0, 0.5, 0.0), False),
])
async def test_verify_home_compares_where_with_the_tolerance(
        cfg: CellConfig, journal: CycleJournal, tmp_path: Path, pose: Oat,
        at_home: bool) -> None:
    acts, _, _ = activities(cfg, journal, tmp_path, robot=FakeRobot(pose))
    answer = await acts.verify_home()
    assert isinstance(answer, HomeChecked) and answer.at_home is at_home
    assert "mm" in answer.detail


async def test_measure_without_calibration_is_a_fault(
        cfg: CellConfig, journal: CycleJournal, tmp_path: Path) -> None:
    acts, _, _ = activities(cfg, journal, tmp_path)
    with pytest.raises(CellFault, match="without recipe 103 or calibration"):
        await acts.measure(103)


async def test_a_refused_calibration_is_recorded_and_nothing_is_saved(
        cfg: CellConfig, journal: CycleJournal, tmp_path: Path) -> None:
    acts, _, _ = activities(cfg, journal, tmp_path)
    journal.begin_calibration()
    with pytest.raises(CellFault) as err:
        await acts.calibrate()
    assert acts.calibration is None and not (tmp_path / "calibration.json").exists()
    [result] = read(journal, schemas.CALIBRATION)
    assert result["error"] == str(err.value) and result["cycle_id"] == str(journal.run)


# --- the supervisor, with fake drivers ---------------------------------------------------------


class FakePolls:
    """A PLC poll loop that turns while `turning`."""

    def __init__(self) -> None:
        self.polls, self.turning = 0, True

    async def run(self) -> None:
        while True:
            await asyncio.sleep(0.002)
            self.polls += self.turning


class FakeLink:
    """A robot link that fails `failures` times, then connects."""

    def __init__(self, failures: int) -> None:
        self.backoff = Backoff(0.01, 0.01)
        self.failures, self.attempts = failures, 0
        self.endpoint = "fake"

    async def connect(self) -> None:
        self.attempts += 1
        if self.attempts <= self.failures:
            raise CellFault("refused", FaultCode.ROBOT_LOST)


async def eventually(condition: Callable[[], bool], what: str) -> None:
    for _ in range(400):
        if condition():
            return
        await asyncio.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")


class Feeder(WatchdogFeeder):
    def __init__(self) -> None:
        super().__init__(Notifier({}), interval=0.08)  # the supervisor looks every 10 ms
        self.calls = 0

    def progress(self) -> None:
        self.calls += 1


async def test_a_task_that_ends_is_reported_once_and_starves_the_watchdog() -> None:
    plc, feeder, dead = FakePolls(), Feeder(), list[str]()
    sup = Supervisor(plc, FakeLink(0), watchdog=feeder, on_dead=dead.append,
                     on_relinked=lambda: None)
    ended = asyncio.Event()

    async def short_lived() -> None:
        await ended.wait()
        raise RuntimeError("pump broke")

    sup.start({"cell-plc-events": plc.run(), "cell-short": short_lived()})
    try:
        await eventually(lambda: feeder.calls >= 3, "the watchdog fed")
        assert dead == []
        plc.turning = False
        await asyncio.sleep(0.05)
        calls = feeder.calls
        await asyncio.sleep(0.1)
        assert feeder.calls == calls, "a poll loop that does not turn starves the watchdog"
        plc.turning = True
        await eventually(lambda: feeder.calls > calls, "the watchdog fed again")
        ended.set()
        await eventually(lambda: bool(dead), "the death reported")
        assert dead == ["cell-short ended: RuntimeError('pump broke')"]
        assert sup.dead_task == "cell-short"
        calls = feeder.calls
        await asyncio.sleep(0.1)
        assert feeder.calls == calls, "a dead task starves the watchdog"
    finally:
        await sup.stop()
    assert dead == ["cell-short ended: RuntimeError('pump broke')"], "stop() is no death"


async def test_a_lost_robot_link_is_retried_until_it_is_back() -> None:
    link, relinked = FakeLink(failures=3), list[int]()
    sup = Supervisor(FakePolls(), link, watchdog=None, on_dead=lambda reason: None,
                     on_relinked=lambda: relinked.append(link.attempts))
    sup.start({})
    try:
        await asyncio.sleep(0.05)
        assert link.attempts == 0, "no reconnect while the link is up"
        sup.robot_lost()
        await eventually(lambda: bool(relinked), "the link back")
        assert relinked == [4]
        await asyncio.sleep(0.05)
        assert link.attempts == 4
    finally:
        await sup.stop()
