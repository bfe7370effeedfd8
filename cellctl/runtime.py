"""The cell runtime: the one module that wires PLC events -> state machine -> solver, robot,
motion capture and recorder, and mirrors the machine to the PLC's status block.

One asyncio loop. Every input (PLC event, activity answer, robot link loss) goes through
`_feed`, which runs the pure machine (cellctl.states) and carries out its effects at once:
STOP goes to the wire before anything else, then the status block, then the record. Each
activity (calibrate, measure, move, home, verify home) is one task, cancelled on a fault;
its answer is fed back only while it is still the current activity, so nothing interrupted
is ever resumed. Every MOVE and HOME goes through `_send_motion`, the one motion gate.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import time
from collections import deque
from collections.abc import Callable, Coroutine, MutableMapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import structlog
from transitions import MachineError

from cellctl import states
from cellctl.calibration_store import (
    CALIBRATION_FILE,
    load_calibration,
    save_calibration,
    write_atomic,
)
from cellctl.config import CellConfig
from cellctl.contract import SAFETY_NONE, Command, State
from cellctl.faults import CellFault, FaultCode
from cellctl.io.mocap import MocapSource, open_source
from cellctl.io.plc_modbus import (
    CommandEdge,
    PlcClient,
    PlcEvent,
    PlcLost,
    PlcRestored,
    SafetyChanged,
    StatusBlock,
)
from cellctl.io.robot import Motion, RobotClient, RobotLost
from cellctl.logs import add_processor
from cellctl.record import Recorder, RunMetadata
from cellctl.solver import Calibration, SolutionOutOfLimits, calibrate, solve_cycle
from cellctl.states import CellMachine, FaultInput, safety_fault
from cellctl.systemd import WatchdogFeeder
from cellctl.transform import Oat, Transform

log = structlog.get_logger()

COMMAND_INPUTS: dict[Command, Callable[[CommandEdge], states.Input]] = {
    Command.START: lambda e: states.StartCmd(e.valve_code),
    Command.WELD_DONE: lambda e: states.WeldDoneCmd(),
    Command.RESET: lambda e: states.ResetCmd(),
    Command.CALIBRATE: lambda e: states.CalibrateCmd(),
}
#: cycle phases, as the summary names them
PHASES = {State.Measuring: "measure", State.Moving: "move", State.AwaitingWeld: "weld",
          State.Reset: "home"}
#: how long `close` waits for the ACK of a shutdown STOP
STOP_ACK_WAIT = 0.5
#: the supervision loop's longest period; it looks at the PLC poll loop 4 times per
#: watchdog ping period (WatchdogSec / 2), so that no ping window is missed
SUPERVISE_PERIOD = 0.25
#: the cycle and calibration numbers, next to the calibration in the state dir
SEQUENCE_FILE = "sequence.json"


def stamp(t: float | None = None) -> str:
    """Wall-clock time as the ids and summaries write it: yyyymmddThhmmss (UTC)."""
    return datetime.fromtimestamp(time.time() if t is None else t, UTC).strftime("%Y%m%dT%H%M%S")


class IdSequence:
    """Cycle and calibration numbers that only go up, kept in `<state_dir>/sequence.json`.

    With the UTC second of the start they make the ids, unique even when a faulted cycle
    is followed by another within the same second (the cycle count does not advance on a
    fault), and across restarts. The file is replaced at every new number, atomically but
    without fsync: after a power cut the restart is seconds later, so the stamp keeps the
    ids apart. A missing, damaged or unwritable file is logged and never stops the cell.
    """

    KINDS = ("cycle", "calibration")

    def __init__(self, path: Path) -> None:
        self.path = path
        self.last = dict.fromkeys(self.KINDS, 0)
        self._write_failed = False
        try:
            stored = json.loads(path.read_text(encoding="utf-8"))
            for kind in self.KINDS:
                value = stored[kind]
                if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                    raise ValueError(f"{kind!r} must be a non-negative integer, got {value!r}")
                self.last[kind] = value
        except FileNotFoundError:
            pass
        except (OSError, ValueError, KeyError, TypeError) as err:
            log.warning("id_sequence_reset", path=str(path), reason=f"{type(err).__name__}: {err}")

    def next(self, kind: Literal["cycle", "calibration"]) -> int:
        self.last[kind] += 1
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_name(self.path.name + ".tmp")
            tmp.write_text(json.dumps(self.last), encoding="utf-8")
            os.replace(tmp, self.path)
            self._write_failed = False
        except OSError as err:
            if not self._write_failed:  # once per outage, not at every cycle
                log.warning("id_sequence_not_saved", path=str(self.path), error=str(err))
            self._write_failed = True
        return self.last[kind]


@dataclass
class CycleRecord:
    """What one cycle did, for its summary (the recorder, the demo, the logs)."""

    cycle_id: str
    number: int
    valve_code: int
    started: float = field(default_factory=time.time)
    t0: float = field(default_factory=time.monotonic)
    phases: dict[str, float] = field(default_factory=dict)
    phase: str | None = None
    phase_t: float = 0.0
    motion: Oat | None = None
    solution: dict[str, Any] | None = None
    result: Literal["ok", "fault", "aborted"] | None = None
    fault: dict[str, Any] | None = None
    ended: float | None = None
    duration: float | None = None

    def enter(self, phase: str | None, now: float) -> None:
        if self.phase is not None:
            self.phases[self.phase] = self.phases.get(self.phase, 0.0) + now - self.phase_t
        self.phase, self.phase_t = phase, now

    def finish(self, result: Literal["ok", "fault", "aborted"], fault: dict[str, Any] | None,
               ) -> None:
        now = time.monotonic()
        self.enter(None, now)
        self.result, self.fault = result, fault
        self.ended, self.duration = time.time(), now - self.t0

    def summary(self) -> dict[str, Any]:
        return {
            "cycle_id": self.cycle_id, "valve_code": self.valve_code,
            "started": datetime.fromtimestamp(self.started, UTC).isoformat(),
            "ended": None if self.ended is None else datetime.fromtimestamp(
                self.ended, UTC).isoformat(),
            "phases": {k: round(v, 4) for k, v in self.phases.items()},
            "result": self.result, "fault": self.fault, "motion": self.motion,
            "duration_s": None if self.duration is None else round(self.duration, 4),
        }


class CellRuntime:
    """The running cell. `await start()`, then it runs by itself until `await close()`."""

    def __init__(self, cfg: CellConfig, *, state_dir: Path, log_dir: Path,
                 watchdog: WatchdogFeeder | None = None,
                 on_status: Callable[[StatusBlock], object] | None = None) -> None:
        self.cfg = cfg
        self.on_status = on_status
        self.state_dir = state_dir
        self.log_dir = log_dir
        self.watchdog = watchdog
        self.plc = PlcClient(cfg.plc)
        self.robot = RobotClient(cfg.robot, on_line=self._robot_line, on_fault=self._robot_fault)
        self.mocap: MocapSource = open_source(cfg.mocap)
        self.calibration: Calibration | None = None
        self.recorder: Recorder | None = None
        self.machine: CellMachine | None = None
        self.cycle: CycleRecord | None = None
        self.last_motion: Oat | None = None
        self._cycle_id: str | None = None
        self._ids = IdSequence(state_dir / SEQUENCE_FILE)
        self._untap: list[Callable[[], None]] = []
        self._inbox: deque[states.Input] = deque()
        self._feeding = False
        self._activity: asyncio.Task[None] | None = None
        self._activity_name = ""
        self._token = 0
        self._motion: Motion | None = None
        self._status: StatusBlock | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._robot_down = asyncio.Event()
        self._dead_task: str | None = None
        self._closing = False

    # --- life cycle -----------------------------------------------------------------------

    async def start(self) -> None:
        """Bring the drivers up, load the calibration, ask the robot WHERE."""
        path = self.state_dir / CALIBRATION_FILE
        self.calibration, why = load_calibration(path, self.cfg)
        if self.calibration is None:
            log.warning("calibration_not_loaded", reason=why)
        else:
            log.info("calibration_loaded", path=str(path), rms_mm=self.calibration.rms_mm,
                     created=self.calibration.created)
        metadata = RunMetadata.for_run(
            self.cfg.config_text, recipes_json=self.cfg.recipes_json(),
            calibration=None if self.calibration is None else self.calibration.to_dict())
        rec = self.cfg.recording
        self.recorder = Recorder(
            self.log_dir, metadata, split_bytes=rec.split_bytes,
            split_seconds=rec.split_hours * 3600.0, retention_files=rec.keep_files,
            retention_bytes=rec.keep_bytes)
        self.recorder.start()
        # from now on every log line carries the cycle id (also from drivers' own tasks)
        # and lands in the recording's /log too
        self._untap = [add_processor(self._add_cycle_id),
                       add_processor(self.recorder.structlog_processor)]
        self.machine = CellMachine(recipes=frozenset(self.cfg.recipes),
                                   calibrated=self.calibration is not None,
                                   safety=self.plc.safety)
        self._mirror()
        await self.plc.start()
        await self.mocap.start()
        try:
            await self.robot.connect()
        except CellFault as err:  # a fault: the start-up WHERE fails and says so
            log.error("robot_not_connected", reason=err.reason)
            self._robot_down.set()
        loop = asyncio.get_running_loop()
        self._tasks = [loop.create_task(self._pump_plc(), name="cell-plc-events"),
                       loop.create_task(self._keep_robot_link(), name="cell-robot-link")]
        if self.watchdog is not None and self.watchdog.interval is not None:
            period = min(SUPERVISE_PERIOD, self.watchdog.interval / 8)
            self._tasks.append(loop.create_task(self._supervise(self.watchdog, period),
                                                name="cell-supervise"))
        for task in self._tasks:
            task.add_done_callback(self._task_ended)
        log.info("cell_started", state=self.machine.state.name, plc=self.plc.where,
                 robot=self.robot.endpoint, mocap=self.mocap.endpoint,
                 recording=str(self.recorder.path))
        self._apply(self.machine.take_effects())
        self._mirror()

    async def close(self) -> None:
        """Stop the robot if it moves, close the cycle and the recording, drop the links."""
        if self._closing:
            return
        self._closing = True
        ack = None
        if self._motion is not None and not self._motion.done.done():
            ack = self._send_stop("cellctl shutting down")
        self._cancel_activity()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if ack is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.shield(ack), STOP_ACK_WAIT)
        if self.cycle is not None:
            self._end_cycle("aborted", {"reason": "cellctl shut down"})
        await self.robot.close()
        await self.mocap.close()
        await self.plc.close()
        for untap in self._untap:
            untap()
        if self.recorder is not None:
            await asyncio.to_thread(self.recorder.close)
        log.info("cell_stopped")

    # --- inputs -------------------------------------------------------------------------

    async def _pump_plc(self) -> None:
        while True:
            event = await self.plc.next_event()
            self._record_plc_in(event)
            for inp in self._plc_inputs(event):
                self._feed(inp)

    def _plc_inputs(self, event: PlcEvent) -> list[states.Input]:
        """A lost PLC is the fault first (STOP, code PLC_LOST), then safety unknown, so
        that no RESET is taken on the bits seen before the loss; a restored PLC shows the
        machine the bits as they are now (the fault stays until RESET)."""
        if isinstance(event, CommandEdge):
            return [COMMAND_INPUTS[event.command](event)]
        if isinstance(event, SafetyChanged):
            return [states.SafetyInput(event.safety)]
        if isinstance(event, PlcLost):
            return [FaultInput(FaultCode.PLC_LOST, event.reason), states.SafetyInput(SAFETY_NONE)]
        return [states.SafetyInput(self.plc.safety)]

    def _robot_fault(self, fault: CellFault) -> None:
        """The robot driver lost the link (on its own): a fault in every state."""
        self._robot_down.set()
        asyncio.get_running_loop().call_soon(self._feed, FaultInput(fault.code, fault.reason))

    def _robot_line(self, direction: Literal["tx", "rx"], line: str) -> None:
        if self.recorder is None:
            return
        self.recorder.robot_line(self._cycle_id, direction, line)
        if direction == "tx" and line.startswith("STOP "):
            with contextlib.suppress(ValueError, IndexError):
                self.recorder.motion(self._cycle_id, "stop", None, int(line.split()[1]))

    def _add_cycle_id(self, logger: Any, method: str,
                      event_dict: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
        """structlog processor: the current cycle id on every line, from any task or thread
        (context variables would miss the drivers' tasks, created before the cycle)."""
        cycle_id = self._cycle_id
        if cycle_id is not None:
            event_dict.setdefault("cycle_id", cycle_id)
        return event_dict

    def _feed(self, inp: states.Input) -> None:
        """Apply an input and everything it sets off; re-entrant calls are queued in order."""
        self._inbox.append(inp)
        if self._feeding:
            return
        self._feeding = True
        try:
            while self._inbox:
                self._step(self._inbox.popleft())
        finally:
            self._feeding = False

    def _step(self, inp: states.Input) -> None:
        assert self.machine is not None
        try:
            effects = self.machine.handle(inp)
        except MachineError as err:  # a hole in the state table: a bug, handled as one
            log.error("state_table_error", input=repr(inp), error=str(err))
            effects = self.machine.handle(FaultInput(FaultCode.INTERNAL, f"state table: {err}"))
        self._apply(effects)

    # --- effects --------------------------------------------------------------------------

    def _apply(self, effects: list[states.Effect]) -> None:
        """STOP and cancel first, then the status block, then records and new activities;
        a cycle's end comes last, so the record of its final transition carries its id."""
        for effect in effects:
            if isinstance(effect, states.Stop):
                self._send_stop(effect.reason)
            elif isinstance(effect, states.Cancel):
                self._cancel_activity()
        self._mirror()
        rest = [e for e in effects if not isinstance(e, states.Stop | states.Cancel)]
        rest.sort(key=lambda e: isinstance(e, states.CycleEnded))
        for effect in rest:
            try:
                self._do(effect)
            except Exception as err:
                log.exception("effect_failed", effect=repr(effect))
                assert self.machine is not None
                if self.machine.state != State.Fault:
                    self._inbox.append(FaultInput(FaultCode.INTERNAL, f"{effect!r}: {err!r}"))
        if self.cycle is None and self._cycle_id is not None and not (
                self.machine is not None and self.machine.calibrating):
            self._cycle_id = None  # a calibration ended (done, failed or aborted)
        self._mirror()

    def _do(self, effect: states.Effect) -> None:
        rec = self.recorder
        assert rec is not None and self.machine is not None
        match effect:
            case states.Transitioned(source, dest, trigger):
                log.info("transition", source=source.name, dest=dest.name, trigger=trigger)
                rec.transition(self._cycle_id, source.name, dest.name, trigger)
                if self.cycle is not None:
                    self.cycle.enter(PHASES.get(dest), time.monotonic())
            case states.FaultRaised(code, reason, state, latched):
                log.error("fault", code=int(code), fault=code.name, reason=reason,
                          state=state.name, latched=latched)
                rec.fault(self._cycle_id, int(code), code.name, reason, state.name)
            case states.Ignored(trigger, state, why):
                if trigger in ("start", "weld_done", "reset", "calibrate"):
                    log.info("command_ignored", command=trigger, state=state.name, why=why)
                else:
                    log.debug("input_ignored", input=trigger, state=state.name, why=why)
            case states.CycleStarted(number, valve_code):
                self._begin_cycle(number, valve_code)
            case states.CycleEnded(ok, fault, reason):
                self._end_cycle("ok" if ok else "fault",
                                None if ok else {"code": int(fault), "name": fault.name,
                                                 "reason": reason})
            case states.VerifyHome():
                self._begin("verify_home", self._verify_home())
            case states.Calibrate():
                self._cycle_id = f"{stamp()}-{self._ids.next('calibration')}-calibration"
                self._begin("calibrate", self._calibrate())
            case states.Measure(valve_code):
                self._begin("measure", self._measure(valve_code))
            case states.Move(oat):
                self._begin("move", self._move(oat))
            case states.HomeMove():
                self._begin("home", self._home())
            case _:
                raise AssertionError(f"unhandled effect {effect!r}")

    def _send_stop(self, reason: str) -> asyncio.Future[None] | None:
        """Write STOP now (never awaited here); a robot without link cannot move anyway."""
        try:
            ack = self.robot.stop()
        except RobotLost as err:
            log.warning("stop_not_sent", reason=reason, robot=err.reason)
            return None
        ack.add_done_callback(_consume)
        log.warning("robot_stop_sent", reason=reason)
        return ack

    def _mirror(self) -> None:
        """Show the machine to the PLC (and the record) when anything in the block changed."""
        m = self.machine
        if m is None:
            return
        block = StatusBlock(state=int(m.state), status=int(m.status), fault_code=int(m.fault_code),
                            cycle_count=m.cycle_count & 0xFFFF, last_motion=self.last_motion)
        if block == self._status:
            return
        self._status = block
        self.plc.set_status(block)
        if self.on_status is not None:
            self.on_status(block)
        if self.recorder is not None:
            self.recorder.plc("out", {
                "state": block.state, "status": block.status, "fault_code": block.fault_code,
                "cycle_count": block.cycle_count,
                "last_motion": None if self.last_motion is None else list(self.last_motion)})

    def _record_plc_in(self, event: PlcEvent) -> None:
        if self.recorder is None:
            return
        values: dict[str, Any]
        if isinstance(event, CommandEdge):
            values = {"command": event.command.name, "valve_code": event.valve_code,
                      "safety": event.safety.to_register()}
        elif isinstance(event, SafetyChanged):
            values = {"safety": event.safety.to_register(), "estop_ok": event.safety.estop_ok,
                      "guard_ok": event.safety.guard_ok,
                      "robot_ready": event.safety.robot_ready}
        elif isinstance(event, PlcLost):
            values = {"link": "lost", "reason": event.reason}
        else:
            assert isinstance(event, PlcRestored)
            values = {"link": "restored"}
        self.recorder.plc("in", values)

    # --- cycles ---------------------------------------------------------------------------

    def _begin_cycle(self, number: int, valve_code: int) -> None:
        self._cycle_id = f"{stamp()}-{self._ids.next('cycle')}"
        self.cycle = CycleRecord(self._cycle_id, number, valve_code)
        self.cycle.enter("measure", time.monotonic())
        log.info("cycle_started", valve_code=valve_code, number=number)

    def _end_cycle(self, result: Literal["ok", "fault", "aborted"],
                   fault: dict[str, Any] | None) -> None:
        cycle, self.cycle = self.cycle, None
        if cycle is None:
            return
        cycle.finish(result, fault)
        log.info("cycle_ended", result=result, duration_s=round(cycle.duration or 0.0, 3),
                 phases=cycle.summary()["phases"], fault=fault)
        if self.recorder is not None:
            self.recorder.cycle_summary(cycle.summary())
            self.recorder.end_cycle(cycle.cycle_id)
        self._cycle_id = None

    # --- activities -----------------------------------------------------------------------

    def _begin(self, name: str, coro: Coroutine[Any, Any, states.Input]) -> None:
        if self._activity is not None and not self._activity.done():
            # only a WHERE may be overtaken (by a newer WHERE); anything else is a bug
            level = log.debug if self._activity_name == "verify_home" else log.warning
            level("activity_superseded", running=self._activity_name, new=name)
        self._cancel_activity()
        self._token += 1
        self._activity_name = name
        self._activity = asyncio.get_running_loop().create_task(
            self._run_activity(self._token, name, coro), name=f"cell-{name}")

    def _cancel_activity(self) -> None:
        self._token += 1  # whatever answers now is stale
        task, self._activity = self._activity, None
        if task is not None and not task.done():
            task.cancel()

    async def _run_activity(self, token: int, name: str,
                            coro: Coroutine[Any, Any, states.Input]) -> None:
        try:
            result = await coro
        except CellFault as fault:
            result = FaultInput(fault.code, fault.reason)
        except asyncio.CancelledError:
            raise
        except Exception as err:  # never a crash loop next to a robot: a fault with the reason
            log.exception("activity_failed", activity=name)
            result = FaultInput(FaultCode.INTERNAL, f"{name} failed: {err!r}")
        if token != self._token:
            log.debug("activity_answer_dropped", activity=name, answer=repr(result))
            return
        self._activity = None
        self._feed(result)

    def _send_motion(self, kind: Literal["move", "home"], oat: Oat | None) -> Motion:
        """The motion gate: no MOVE or HOME unless ESTOP_OK, GUARD_OK, ROBOT_READY are 1 now."""
        if not self.plc.connected:
            raise CellFault(f"{kind.upper()} withheld: PLC not connected", FaultCode.PLC_LOST)
        live = self.plc.safety
        code = safety_fault(live)
        if code is not None:
            raise CellFault(f"{kind.upper()} withheld: {code.name} (safety {live})", code)
        if kind == "move":
            assert oat is not None
            motion = self.robot.move(oat)
            self.last_motion = oat
            if self.cycle is not None:
                self.cycle.motion = oat
        else:
            motion = self.robot.home()
        self._motion = motion
        assert self.recorder is not None
        self.recorder.motion(self._cycle_id, kind, oat, motion.seq)
        log.info("motion_sent", kind=kind, seq=motion.seq, oat=None if oat is None else [
            round(v, 3) for v in oat], time_limit_s=round(motion.time_limit, 2))
        self._mirror()
        return motion

    async def _move(self, oat: Oat) -> states.Input:
        motion = self._send_motion("move", oat)
        await motion.done
        return states.MotionDone()

    async def _home(self) -> states.Input:
        motion = self._send_motion("home", None)
        await motion.done
        return states.HomeDone()

    async def _verify_home(self) -> states.Input:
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

    async def _window(self, window: Literal["calibration", "measure"], n: int,
                      timeout: float) -> list[Any]:
        frames = await self.mocap.collect(n, timeout)
        assert self.recorder is not None
        for f in frames:
            self.recorder.mocap_frame(self._cycle_id, window, f.frame, f.t_source, f.t_receive,
                                      f.markers)
        return [f.markers for f in frames]

    async def _calibrate(self) -> states.Input:
        sc = self.cfg.solver
        timeout = sc.measure_timeout * max(1.0, sc.calibration_frames / sc.measure_frames)
        rec, cycle_id = self.recorder, self._cycle_id
        assert rec is not None
        try:
            points = await self._window("calibration", sc.calibration_frames, timeout)
            result = await asyncio.to_thread(calibrate, points, self.cfg)
            await self._save_calibration(result, self.state_dir / CALIBRATION_FILE)
        except BaseException as err:  # refused, cancelled by a fault, or a bug: ended anyway
            if isinstance(err, CellFault):
                rec.calibration_result(cycle_id, None, str(err))
            rec.end_cycle(cycle_id)
            raise
        self.calibration = result
        rec.calibration_result(cycle_id, result.to_dict(), None)
        rec.set_calibration(result.to_dict())
        rec.end_cycle(cycle_id)  # last: the flush (and fsync) covers the result
        log.info("calibration_done", rms_mm=round(result.rms_mm, 4),
                 frames_used=result.frames_used, residuals_mm=result.residuals_mm)
        return states.CalibrationDone()

    @staticmethod
    async def _save_calibration(result: Calibration, path: Path) -> None:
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

    async def _measure(self, valve_code: int) -> states.Input:
        recipe = self.cfg.recipe(valve_code)
        calibration = self.calibration
        if recipe is None or calibration is None:  # the machine checked both; be sure anyway
            raise CellFault(f"measure without recipe {valve_code} or calibration")
        sc = self.cfg.solver
        points = await self._window("measure", sc.measure_frames, sc.measure_timeout)
        assert self.recorder is not None
        try:
            solution = await asyncio.to_thread(solve_cycle, points, recipe, calibration, self.cfg)
        except SolutionOutOfLimits as err:
            self.recorder.solution(self._cycle_id, valve_code, recipe.model_dump(mode="json"),
                                   err.solution.to_dict(), calibration.to_dict())
            raise
        self.recorder.solution(self._cycle_id, valve_code, recipe.model_dump(mode="json"),
                               solution.to_dict(), calibration.to_dict())
        if self.cycle is not None:
            self.cycle.solution = solution.to_dict()
        log.info("solved", oat=[round(v, 3) for v in solution.oat],
                 rms_mm=round(solution.rms_mm, 4), frames_used=solution.frames_used)
        return states.Measured(solution.oat)

    # --- supervision ----------------------------------------------------------------------

    def _task_ended(self, task: asyncio.Task[None]) -> None:
        """A runtime task must run until close: one that ends is a fault (STOP, INTERNAL)
        and starves the watchdog, so that systemd restarts a cell that cannot react."""
        if self._closing or task.cancelled():
            return
        err = task.exception()
        self._dead_task = task.get_name()
        log.error("runtime_task_ended", task=self._dead_task, error=repr(err))
        self._feed(FaultInput(FaultCode.INTERNAL, f"{self._dead_task} ended: {err!r}"))

    async def _supervise(self, watchdog: WatchdogFeeder, period: float) -> None:
        """Feed the watchdog only while the PLC poll loop advances (polls, reconnect
        attempts and backoff all count) and every runtime task lives: a hung loop, a poll
        thread stuck in a request or a dead task starves it."""
        polls = self.plc.polls
        while True:
            await asyncio.sleep(period)
            if self._dead_task is None and self.plc.polls != polls:
                polls = self.plc.polls
                watchdog.progress()

    async def _keep_robot_link(self) -> None:
        """Reconnect a lost robot link with backoff (the fault it caused stays until RESET)."""
        while True:
            await self._robot_down.wait()
            try:
                await self.robot.connect()
            except CellFault as err:
                log.debug("robot_reconnect_failed", reason=err.reason)
                await asyncio.sleep(self.robot.backoff.next_delay())
                continue
            self._robot_down.clear()
            log.info("robot_reconnected", endpoint=self.robot.endpoint)
            if self.machine is not None and self.machine.state == State.Fault:
                # the link may have dropped mid-motion: the robot hears STOP before anything
                self._send_stop("robot link back while in Fault")

    # --- views for the CLI, the demo and the tests ------------------------------------------

    @property
    def state(self) -> State:
        assert self.machine is not None
        return self.machine.state

    @property
    def status(self) -> StatusBlock:
        """The status block as last shown to the PLC."""
        return self._status or StatusBlock()

    @property
    def recording(self) -> Path | None:
        return None if self.recorder is None else self.recorder.path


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


def _consume(fut: asyncio.Future[None]) -> None:
    """Retrieve a STOP ACK's outcome (a lost ACK is the robot driver's RobotLost)."""
    if not fut.cancelled():
        fut.exception()
