"""The cell's activities: calibrate, measure, move, verify, home, verify home.

Each is a coroutine that drives the drivers and answers with one `states.Input` (or
raises a `CellFault`, which the core turns into a `FaultInput`). They know neither the
machine nor the task that runs them: the core starts one per effect, cancels it on a
fault, and feeds its answer back only while it is still the current one. Drivers come in
as the small protocols below, so a test can run an activity against fakes.

Every MOVE and HOME goes through `MotionGate.send`, the one motion gate, corrective MOVEs
too. A cell with tool markers (closed loop) labels the tool first in every window, checks
the drift at home in the Measuring window (and after RESET's HOME), and verifies the plate
against the casting after the move (docs/solver.md, "The closed loop").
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
from cellctl.closed_loop import (
    CastingSeen,
    DriftCheck,
    DriftLevel,
    corrective_motion,
    drift_dict,
    home_drift,
    measure_tool,
    tool_at_home,
    verify_window,
)
from cellctl.config import CellConfig
from cellctl.contract import Safety
from cellctl.faults import (
    CalibrationDrift,
    CellFault,
    FaultCode,
    PositionNotReached,
)
from cellctl.io.mocap import MarkerFrame
from cellctl.io.robot import Motion
from cellctl.runtime.journal import CycleJournal, Window
from cellctl.solver import (
    Calibration,
    SolutionOutOfLimits,
    ToolAtHome,
    calibrate,
    check_limits,
    solve_cycle,
)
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

    def send(self, kind: Literal["move", "home"], oat: Oat | None,
             speed: float | None = None) -> Motion:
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
            motion = self.robot.move(oat, speed)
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
        #: registers 112-114 of a closed-loop cell: the last verification's plate error
        #: (mm, deg) and the last drift at home (mm); the core adds the corrections
        self.achieved: tuple[float, float] = (0.0, 0.0)
        self.drift_mm = 0.0
        #: the casting as this cycle's Measuring window saw it (closed loop)
        self._casting: CastingSeen | None = None

    async def move(self, oat: Oat, corrective: bool = False) -> states.Input:
        speed = self.cfg.verify.speed if corrective else None
        await self.gate.send("move", oat, speed).done
        return states.MotionDone()

    async def home(self, check_drift: bool = False) -> states.Input:
        await self.gate.send("home", None).done
        if check_drift and self.calibration is not None:
            points = await self._window("drift", *self._verify_window())
            await self._tool_at_home(points, self.calibration)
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
        self._casting = None
        if self.cfg.closed_loop:  # at home, before any motion: the drift, then the casting
            points = await self._tool_at_home(points, calibration)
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
                 rms_mm=round(solution.casting.rms_mm, 4),
                 frames_used=solution.casting.frames_used)
        self._casting = CastingSeen.of(solution)
        return states.Measured(solution.oat)

    # --- the closed loop (a cell with tool markers) ---------------------------------------

    def _verify_window(self) -> tuple[int, float]:
        """Frames and timeout of a verification or drift window."""
        n, sc = self.cfg.verify.frames, self.cfg.solver
        return n, sc.measure_timeout * max(1.0, n / sc.measure_frames)

    async def _tool_at_home(self, points: list[Any], calibration: Calibration) -> list[Any]:
        """The drift check on a window at home; the frames' points without the tool's.

        Above the alarm level a second window looks again; only a drift both windows
        show is CALIBRATION_DRIFT, and the calibration is then no longer in use (a new
        CALIBRATE is needed; a RESET clears the fault, not the drift)."""
        home = tool_at_home(calibration)
        check, rest = await self._drift_look(points, home, 1)
        if check.level is DriftLevel.ALARM:
            again = await self._window("drift", *self._verify_window())
            check, _ = await self._drift_look(again, home, 2)
            if check.level is DriftLevel.ALARM:
                self.calibration = None
                raise CalibrationDrift(
                    f"calibration drift confirmed by a second look: the tool at home is "
                    f"{check.translation_mm:.2f} mm / {check.rotation_deg:.3f} deg off the "
                    f"calibration (statistic {check.statistic:.1f} > alarm): CALIBRATE again")
        return rest

    async def _drift_look(self, points: list[Any], home: ToolAtHome,
                          look: int) -> tuple[DriftCheck, list[Any]]:  # fmt: skip
        tool, rest = await asyncio.to_thread(measure_tool, points, self.cfg, home.home)
        check = home_drift(tool, home, self.cfg)
        self.drift_mm = check.translation_mm
        self.journal.drift(drift_dict(check) | {"look": look, "frames": tool.frames_used})
        level = log.info if check.level is DriftLevel.OK else log.warning
        level("drift_checked", look=look, level=check.level.value,
              drift_mm=round(check.translation_mm, 3), drift_deg=round(check.rotation_deg, 4),
              statistic=round(check.statistic, 2))
        return check, rest

    async def verify(self, valve_code: int, commanded: Oat, corrections: int) -> states.Input:
        """After DONE and `verify.settle_s` (only frames received after it count), one
        window: the plate against the casting, within its tolerance or corrected."""
        recipe, calibration, casting = self.cfg.recipe(valve_code), self.calibration, self._casting
        if recipe is None or calibration is None or casting is None:
            raise CellFault(f"verify without recipe {valve_code}, calibration or measured casting")
        vf = self.cfg.verify
        await asyncio.sleep(vf.settle_s)
        points = await self._window("verify", *self._verify_window())
        command = Transform.from_oat(*commanded)
        seen = await asyncio.to_thread(verify_window, points, recipe, casting,
                                       calibration.T_C_R0 @ command, self.cfg)
        error = seen.error
        self.achieved = (error.position_mm, error.angle_deg)
        tol_mm, tol_deg = vf.tolerance_for(recipe)
        within = error.within(tol_mm, tol_deg)
        record = seen.to_dict() | {"commanded": commanded._asdict(), "corrections": corrections,
                                   "tolerance_mm": tol_mm, "tolerance_deg": tol_deg,
                                   "within": within}  # fmt: skip
        self.journal.verification(record)
        log.info("verified", position_mm=round(error.position_mm, 3),
                 angle_deg=round(error.angle_deg, 4), within=within, corrections=corrections,
                 casting_frames=seen.casting_frames)
        if within:
            return states.Verified(error.position_mm, error.angle_deg)
        if corrections >= vf.max_corrections:
            raise PositionNotReached(
                f"plate {error.position_mm:.2f} mm / {error.angle_deg:.3f} deg off target "
                f"after {corrections} corrections (tolerance {tol_mm} mm / {tol_deg} deg, "
                f"verify.max_corrections {vf.max_corrections})")
        corrected = corrective_motion(command, error, vf)  # PositionNotReached when too large
        oat = corrected.to_oat()
        try:
            check_limits(corrected, self.cfg.limits)
        finally:
            self.journal.correction({"number": corrections + 1, "from": commanded._asdict(),
                                     "to": oat._asdict(), "position_mm": error.position_mm,
                                     "angle_deg": error.angle_deg})
        return states.CorrectionNeeded(oat, error.position_mm, error.angle_deg)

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
