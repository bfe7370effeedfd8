"""The cell's activities: calibrate, measure, move, home, verify home.

Each is a coroutine that drives the drivers and answers with one `states.Input` (or
raises a `CellFault`, which the core turns into a `FaultInput`). They know neither the
machine nor the task that runs them: the core starts one per effect, cancels it on a
fault, and feeds its answer back only while it is still the current one. Drivers come in
as the small protocols below, so a test can run an activity against fakes.

Every MOVE and HOME goes through `MotionGate.send`, the one motion gate.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, Protocol

import structlog

from cellctl import states
from cellctl.calibration_store import save_calibration, write_atomic
from cellctl.config import CellConfig
from cellctl.contract import Safety
from cellctl.faults import CellFault, FaultCode
from cellctl.io.mocap import MarkerFrame
from cellctl.io.robot import Motion
from cellctl.runtime.journal import CycleJournal, Window
from cellctl.solver import Calibration, SolutionOutOfLimits, calibrate, solve_cycle
from cellctl.states import safety_fault
from cellctl.transform import Oat, Transform

log = structlog.get_logger()


class Robot(Protocol):
    """What the activities need of `RobotClient`."""

    def move(self, oat: Oat, speed: float | None = None) -> Motion: ...
    def home(self) -> Motion: ...
    async def where(self) -> Oat: ...


class Frames(Protocol):
    """What the activities need of a `MocapSource`."""

    async def collect(self, n: int, timeout: float,
                      into: list[MarkerFrame] | None = None) -> list[MarkerFrame]: ...


class SafetyView(Protocol):
    """What the motion gate needs of `PlcClient`: the freshest safety bits and the link."""

    @property
    def connected(self) -> bool: ...
    @property
    def safety(self) -> Safety: ...


class MotionGate:
    """No MOVE or HOME unless the PLC is connected and ESTOP_OK, GUARD_OK, ROBOT_READY are
    1 now (the freshest register value, not the machine's last picture of it); with
    `recording_required`, no MOVE (corrective ones too) while the recorder cannot write,
    read from its state (no fsync, no I/O: the MOVE leaves as fast as before). A HOME is
    never withheld for the record: a robot goes home whatever the disk."""

    def __init__(self, plc: SafetyView, robot: Robot, journal: CycleJournal,
                 on_sent: Callable[[Motion, Oat | None], None], *,
                 recording_required: bool = True) -> None:
        self.plc, self.robot, self.journal = plc, robot, journal
        self.on_sent = on_sent
        self.recording_required = recording_required

    def send(self, kind: Literal["move", "home"], oat: Oat | None) -> Motion:
        if not self.plc.connected:
            raise CellFault(f"{kind.upper()} withheld: PLC not connected", FaultCode.PLC_LOST)
        live = self.plc.safety
        code = safety_fault(live)
        if code is not None:
            raise CellFault(f"{kind.upper()} withheld: {code.name} (safety {live})", code)
        if kind == "move" and self.recording_required:
            health = self.journal.recording_health
            if not health.ok:
                raise CellFault(f"MOVE withheld: the recorder cannot write ({health.reason})",
                                FaultCode.RECORDING_FAILED)
        if kind == "move":
            assert oat is not None
            motion = self.robot.move(oat)
        else:
            motion = self.robot.home()
        self.journal.motion(kind, oat, motion.seq)
        log.info("motion_sent", kind=kind, seq=motion.seq, oat=None if oat is None else [
            round(v, 3) for v in oat], time_limit_s=round(motion.time_limit, 2))
        self.on_sent(motion, oat)
        return motion


class Activities:
    """The activities of one cell, with the calibration in use (loaded, or the last one
    calibrated and saved)."""

    def __init__(self, cfg: CellConfig, *, robot: Robot, mocap: Frames, gate: MotionGate,
                 journal: CycleJournal, calibration: Calibration | None,
                 calibration_path: Path) -> None:
        self.cfg = cfg
        self.robot, self.mocap, self.gate, self.journal = robot, mocap, gate, journal
        self.calibration = calibration
        self.calibration_path = calibration_path

    async def move(self, oat: Oat) -> states.Input:
        await self.gate.send("move", oat).done
        return states.MotionDone()

    async def home(self) -> states.Input:
        await self.gate.send("home", None).done
        return states.HomeDone()

    async def verify_home(self) -> states.Input:
        pose = await self.robot.where()
        off = Transform.from_oat(*pose)
        dist = float(math.dist(off.translation, (0.0, 0.0, 0.0)))
        angle = off.rotation_angle_deg()
        at_home = (dist <= self.cfg.robot.home_tolerance_mm
                   and angle <= self.cfg.robot.home_tolerance_deg)
        detail = f"WHERE {dist:.2f} mm / {angle:.3f} deg from home"
        log.info("robot_where", at_home=at_home, pose=[round(v, 3) for v in pose],
                 distance_mm=round(dist, 3), angle_deg=round(angle, 4))
        return states.HomeChecked(at_home, detail)

    async def calibrate(self) -> states.Input:
        sc = self.cfg.solver
        timeout = sc.measure_timeout * max(1.0, sc.calibration_frames / sc.measure_frames)
        try:
            points = await self._window("calibration", sc.calibration_frames, timeout)
            result = await asyncio.to_thread(calibrate, points, self.cfg)
            await save_or_roll_back(result, self.calibration_path)
        except CellFault as err:  # refused: recorded (a cancel by a fault records nothing)
            self.journal.calibration_result(None, str(err))
            raise
        self.calibration = result
        self.journal.calibration_result(result.to_dict(), None)
        self.journal.set_calibration(result.to_dict())
        log.info("calibration_done", rms_mm=round(result.rms_mm, 4),
                 frames_used=result.frames_used, residuals_mm=result.residuals_mm)
        return states.CalibrationDone()

    async def measure(self, valve_code: int) -> states.Input:
        recipe = self.cfg.recipe(valve_code)
        calibration = self.calibration
        if recipe is None or calibration is None:  # the machine checked both; be sure anyway
            raise CellFault(f"measure without recipe {valve_code} or calibration")
        sc = self.cfg.solver
        points = await self._window("measure", sc.measure_frames, sc.measure_timeout)
        recipe_dict, calibration_dict = recipe.model_dump(mode="json"), calibration.to_dict()
        try:
            solution = await asyncio.to_thread(solve_cycle, points, recipe, calibration, self.cfg)
        except SolutionOutOfLimits as err:
            self.journal.solution(valve_code, recipe_dict, err.solution.to_dict(),
                                  calibration_dict, taken=False)
            raise
        self.journal.solution(valve_code, recipe_dict, solution.to_dict(), calibration_dict,
                              taken=True)
        log.info("solved", oat=[round(v, 3) for v in solution.oat],
                 rms_mm=round(solution.rms_mm, 4), frames_used=solution.frames_used)
        return states.Measured(solution.oat)

    async def _window(self, window: Window, n: int,
                      timeout: float) -> list[Any]:
        """Collect a window; its frames are recorded even when it is cut short."""
        frames = self.journal.open_window(window)
        try:
            await self.mocap.collect(n, timeout, frames)
        finally:
            self.journal.close_window(frames)
        return [f.markers for f in frames]


async def save_or_roll_back(result: Calibration, path: Path) -> None:
    """Save, or leave the previous file: a fault during the save cancels the task but not
    the thread writing the file, so the previous file is put back, and disk and memory
    agree on the calibration in use (a restart loads what RESET returned to)."""
    previous = await asyncio.to_thread(_read_if_any, path)
    save = asyncio.ensure_future(asyncio.to_thread(save_calibration, result, path))
    try:
        await asyncio.shield(save)
    except asyncio.CancelledError:
        with contextlib.suppress(Exception):
            await asyncio.shield(save)  # the thread runs on: let it finish first
        await asyncio.shield(asyncio.to_thread(_put_back, path, previous))
        log.warning("calibration_save_rolled_back", path=str(path))
        raise


def _read_if_any(path: Path) -> bytes | None:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        return None


def _put_back(path: Path, previous: bytes | None) -> None:
    if previous is None:
        path.unlink(missing_ok=True)
    else:
        write_atomic(path, previous)
