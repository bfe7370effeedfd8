"""The core of the runtime: start/close, inputs -> machine -> effects, the PLC mirror.

One asyncio loop. Every input (PLC event, activity answer, robot link loss, a dead task)
goes through `_feed`, which runs the pure machine (cellctl.states) and carries out its
effects at once, in the machine's order: STOP and cancel lead (the machine puts them
first, `states.split_urgent` checks it), then the status block, then the records and the
new activities; the journal closes a run the input ended last. Each activity
(activities.py) is one task, cancelled on a fault; its answer is fed back only while it is
still the current activity, so nothing interrupted is ever resumed.

Every part is built whole in `__init__` (no I/O but reading the calibration file);
`start()` opens the recording and the links.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
from collections import deque
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import structlog
from transitions import MachineError

from cellctl import states
from cellctl.calibration_store import CALIBRATION_FILE, load_calibration
from cellctl.config import CellConfig, ConfigError, reload_recipes
from cellctl.contract import SAFETY_NONE, Command, Safety, State
from cellctl.faults import CellFault, FaultCode
from cellctl.io.mocap import MocapSource, open_source
from cellctl.io.plc_modbus import (
    CommandEdge,
    LoopFigures,
    PlcClient,
    PlcEvent,
    PlcLost,
    SafetyChanged,
    StatusBlock,
)
from cellctl.io.robot import Motion, RobotClient, RobotLost
from cellctl.record import RECORDING_KEY_FILE, Recorder, RecorderState, RunMetadata
from cellctl.runtime.activities import Activities, MotionGate
from cellctl.runtime.journal import SEQUENCE_FILE, CycleJournal, IdSequence
from cellctl.runtime.monitoring import Monitoring
from cellctl.runtime.supervisor import Supervisor
from cellctl.solver import Calibration
from cellctl.states import CellMachine, FaultInput
from cellctl.systemd import WatchdogFeeder
from cellctl.transform import Oat

log = structlog.get_logger()

COMMAND_INPUTS: dict[Command, Callable[[CommandEdge], states.Input]] = {
    Command.START: lambda e: states.StartCmd(e.valve_code),
    Command.WELD_DONE: lambda e: states.WeldDoneCmd(),
    Command.RESET: lambda e: states.ResetCmd(),
    Command.CALIBRATE: lambda e: states.CalibrateCmd(),
}
#: how long `close` waits for the ACK of a shutdown STOP
STOP_ACK_WAIT = 0.5
#: how often the recorder's health and the links are looked at (attribute reads, no I/O;
#: a command edge and a robot link change look at once, so this only paces the bits)
HEALTH_PERIOD = 0.25
#: the PLC commands' triggers: an ignored one is logged at info, other inputs at debug
COMMAND_TRIGGERS = frozenset(t.trigger for t in (
    states.StartCmd, states.WeldDoneCmd, states.ResetCmd, states.CalibrateCmd))


def plc_inputs(event: PlcEvent, safety_now: Safety) -> list[states.Input]:
    """A lost PLC is the fault first (STOP, code PLC_LOST), then safety unknown, so that
    no RESET is taken on the bits seen before the loss; a restored PLC shows the machine
    the bits as they are now (the fault stays until RESET)."""
    if isinstance(event, CommandEdge):
        return [COMMAND_INPUTS[event.command](event)]
    if isinstance(event, SafetyChanged):
        return [states.SafetyInput(event.safety)]
    if isinstance(event, PlcLost):
        return [FaultInput(FaultCode.PLC_LOST, event.reason), states.SafetyInput(SAFETY_NONE)]
    return [states.SafetyInput(safety_now)]


class ActivityRunner:
    """The one activity task: a new one replaces (cancels) the old, and an answer is fed
    only while its activity is the current one. `on_over` of an activity runs once it is
    over: just before its answer is fed, or when it is cancelled."""

    def __init__(self, feed: Callable[[states.Input], None]) -> None:
        self._feed = feed
        self._task: asyncio.Task[None] | None = None
        self._name = ""
        self._token = 0
        self._on_over: Callable[[], None] | None = None

    def begin(self, name: str, coro: Coroutine[Any, Any, states.Input],
              on_over: Callable[[], None] | None = None) -> None:
        if self._task is not None and not self._task.done():
            # only a WHERE may be overtaken (by a newer WHERE); anything else is a bug
            level = log.debug if self._name == "verify_home" else log.warning
            level("activity_superseded", running=self._name, new=name)
        self.cancel()
        self._token += 1
        self._name, self._on_over = name, on_over
        self._task = asyncio.get_running_loop().create_task(
            self._run(self._token, name, coro), name=f"cell-{name}")

    def cancel(self) -> None:
        self._token += 1  # whatever answers now is stale
        task, self._task = self._task, None
        if task is not None and not task.done():
            task.cancel()
        self._over()

    def _over(self) -> None:
        on_over, self._on_over = self._on_over, None
        if on_over is not None:
            on_over()

    async def _run(self, token: int, name: str, coro: Coroutine[Any, Any, states.Input]) -> None:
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
        self._task = None
        self._over()
        self._feed(result)


@dataclass(frozen=True)
class RecipeReloadResult:
    """What a reload did: `applied` (in force now), `held` (in force when the run in
    progress ends), `unchanged` (the table in use), `refused` (`problems`; the table in use
    stays). `recipes_sha256` is the table read, or when refused the one kept."""

    outcome: Literal["applied", "held", "unchanged", "refused"]
    recipes_sha256: str
    problems: tuple[str, ...] = ()
    restart_keys: tuple[str, ...] = ()


class CellRuntime:
    """The running cell. `await start()`, then it runs by itself until `await close()`."""

    def __init__(self, cfg: CellConfig, *, state_dir: Path, log_dir: Path,
                 watchdog: WatchdogFeeder | None = None,
                 on_status: Callable[[StatusBlock], object] | None = None) -> None:
        self.cfg = cfg
        self.on_status = on_status
        self.state_dir = state_dir
        self.log_dir = log_dir
        self.plc = PlcClient(cfg.plc)
        self.robot = RobotClient(cfg.robot, on_line=self._robot_line, on_fault=self._robot_fault)
        self.mocap: MocapSource = open_source(cfg.mocap)
        calibration = self._load_calibration(state_dir / CALIBRATION_FILE)
        self.monitoring = Monitoring(cfg)
        rec = cfg.recording
        self.recorder = Recorder(
            log_dir, RunMetadata.for_run(
                cfg.config_text, recipes_json=cfg.recipes_json(),
                calibration=None if calibration is None else calibration.to_dict()),
            split_bytes=rec.split_bytes, split_seconds=rec.split_hours * 3600.0,
            split_chunks=rec.split_chunks, retention_files=rec.keep_files,
            retention_bytes=rec.keep_bytes, reserve_bytes=rec.reserve_bytes,
            every_robot_line=rec.every_robot_line, signing_key=state_dir / RECORDING_KEY_FILE,
            sign_links=rec.sign_links, sign_seconds=rec.sign_seconds,
            on_message=self.monitoring.tap)
        self.journal = CycleJournal(self.recorder, IdSequence(state_dir / SEQUENCE_FILE),
                                    self.monitoring.metrics)
        if calibration is not None:
            self.journal.calibration_in_use(calibration.created)
        self.machine = CellMachine(recipes=frozenset(cfg.recipes),
                                   calibrated=calibration is not None, safety=self.plc.safety,
                                   recording_required=rec.required, recording_ok=False,
                                   robot_link=False, mocap_link=False,  # until looked at
                                   closed_loop=cfg.closed_loop,
                                   max_corrections=cfg.verify.max_corrections)
        self.activities = Activities(
            cfg, robot=self.robot, mocap=self.mocap, journal=self.journal,
            gate=MotionGate(self.plc, self.robot, self.journal, self._motion_sent,
                            recording_required=rec.required),
            calibration=calibration, calibration_path=state_dir / CALIBRATION_FILE)
        self.runner = ActivityRunner(self._feed)
        self.supervisor = Supervisor(
            self.plc, self.robot, watchdog=watchdog, on_dead=self._task_died,
            on_relinked=self._robot_relinked)
        self.last_motion: Oat | None = None
        self._motion: Motion | None = None
        self._status: StatusBlock | None = None
        self._inbox: deque[states.Input] = deque()
        self._feeding = False
        self._closing = False
        #: a reloaded recipe table waiting for the run in progress to end
        self._held_recipes: CellConfig | None = None
        #: what `_check_health` last fed: the recorder's state, the robot and mocap links
        self._health: tuple[RecorderState, bool, bool] | None = None

    def _load_calibration(self, path: Path) -> Calibration | None:
        calibration, why = load_calibration(path, self.cfg)
        if calibration is None:
            log.warning("calibration_not_loaded", reason=why)
        else:
            log.info("calibration_loaded", path=str(path), rms_mm=calibration.rms_mm,
                     created=calibration.created)
        return calibration

    # --- life cycle -----------------------------------------------------------------------

    async def start(self) -> None:
        """Listen for the live view and the metrics (ListenError naming the key), open the
        recording, bring the drivers up, ask the robot WHERE.

        First what the process holds (modules, schemas, this runtime) is collected once and
        frozen out of the garbage collector's way until `close`: a full collection walks
        every object with the GIL held, which stops every thread, the PLC poll and its
        watchdog too (tens of ms on a quiet PC, most of a second on a loaded one: PLC_LOST)."""
        gc.collect()
        gc.freeze()
        try:
            self.monitoring.start(self.machine.state, plc=self.plc, robot=self.robot,
                                  mocap=self.mocap, recorder=self.recorder)
            self.journal.open()
            self._mirror()
            await self.plc.start()
            await self.mocap.start()
            try:
                await self.robot.connect()
            except CellFault as err:  # a fault: the start-up WHERE fails and says so
                log.error("robot_not_connected", reason=err.reason)
                self.supervisor.robot_lost()
            self.supervisor.start({"cell-plc-events": self._pump_plc(),
                                   "cell-health": self._watch_health(),
                                   "cell-idle-markers": self.monitoring.idle_markers(
                                       self.mocap, lambda: self.journal.window_open)})
            log.info("cell_started", state=self.machine.state.name, plc=self.plc.where,
                     robot=self.robot.endpoint, mocap=self.mocap.endpoint,
                     recording=str(self.journal.path))
            self._apply(self.machine.take_effects())
            self._check_health()
            self._mirror()
        except BaseException:  # a failed start leaves the collector as it found it
            gc.unfreeze()
            raise

    async def close(self) -> None:
        """Stop the robot if it moves, close the run and the recording, drop the links."""
        if self._closing:
            return
        self._closing = True
        ack = None
        if self._motion is not None and not self._motion.done.done():
            ack = self._send_stop("cellctl shutting down")
        self.runner.cancel()
        await self.supervisor.stop()
        if ack is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.shield(ack), STOP_ACK_WAIT)
        self.journal.abort("cellctl shut down")
        await self.robot.close()
        await self.mocap.close()
        await self.plc.close()
        try:
            await asyncio.to_thread(self.journal.close)
        finally:  # a recording that fails to close leaves no endpoint listening, no heap frozen
            await asyncio.to_thread(self.monitoring.close)  # the view shows the end of the run
            gc.unfreeze()  # what the cell held may go now (a process may start another runtime)
        log.info("cell_stopped")

    # --- inputs -------------------------------------------------------------------------

    async def _pump_plc(self) -> None:
        while True:
            event = await self.plc.next_event()
            self.journal.plc_in(event)
            if isinstance(event, CommandEdge):
                # logged here, not in the poll thread, which hands the edge on first and
                # could log it after its cycle ended (WELD_DONE): so the line carries the
                # id of the run the machine takes the command in
                log.info("plc_command", command=event.command.name, valve_code=event.valve_code)
                self._check_health()  # a START or a RESET is judged on the links as they are
            for inp in plc_inputs(event, self.plc.safety):
                self._feed(inp)

    def _robot_fault(self, fault: CellFault) -> None:
        """The robot driver lost the link (on its own): a fault in every state."""
        self.supervisor.robot_lost()
        loop = asyncio.get_running_loop()
        loop.call_soon(self._check_health)
        loop.call_soon(self._feed, FaultInput(fault.code, fault.reason))

    def _robot_line(self, direction: Literal["tx", "rx"], line: str) -> None:
        self.journal.robot_line(direction, line)

    def _task_died(self, reason: str) -> None:
        self._feed(FaultInput(FaultCode.INTERNAL, reason))

    def _robot_relinked(self) -> None:
        if self.machine.state == State.Fault:
            # the link may have dropped mid-motion: the robot hears STOP before anything
            self._send_stop("robot link back while in Fault")
        self._check_health()

    async def _watch_health(self) -> None:
        while True:
            await asyncio.sleep(HEALTH_PERIOD)
            self._check_health()

    def _check_health(self) -> None:
        """Show the machine the recorder's health and the links when one changed."""
        recording = self.journal.recording_health
        now = (recording.state, self.robot.connected, self.mocap.connected)
        last, self._health = self._health, now
        if now == last:
            return
        if last is None or last[0] is not recording.state:
            if recording.ok:
                log.info("recording_ok")
            else:
                log.warning("recording_not_ok", reason=recording.reason,
                            state=recording.state.value, required=self.cfg.recording.required)
        self._feed(states.HealthChanged(recording_ok=recording.ok, robot_link=now[1],
                                        mocap_link=now[2], recording_reason=recording.reason))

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
        try:
            effects = self.machine.handle(inp)
        except MachineError as err:  # a hole in the state table: a bug, handled as one
            log.error("state_table_error", input=repr(inp), error=str(err))
            effects = self.machine.handle(FaultInput(FaultCode.INTERNAL, f"state table: {err}"))
        self._apply(effects)

    # --- effects --------------------------------------------------------------------------

    def _apply(self, effects: list[states.Effect]) -> None:
        """In the machine's order: STOP and cancel, the status block, the rest; then the
        journal closes a run this input ended, and the status block is shown again."""
        urgent, rest = states.split_urgent(effects)
        for effect in urgent:
            if isinstance(effect, states.Stop):
                self._send_stop(effect.reason)
            else:
                self.runner.cancel()
        self._mirror()
        for effect in rest:
            try:
                self._do(effect)
            except Exception as err:
                self._effect_failed(repr(effect), err)
        try:
            self.journal.settle()
        except Exception as err:
            self._effect_failed("closing the run", err)
        self._put_held_recipes_in_force()
        self._mirror()

    def _effect_failed(self, what: str, err: Exception) -> None:
        """An effect that fails is a fault (INTERNAL), never a crash of the loop."""
        log.exception("effect_failed", effect=what)
        if self.machine.state != State.Fault:
            self._inbox.append(FaultInput(FaultCode.INTERNAL, f"{what}: {err!r}"))

    def _do(self, effect: states.Effect) -> None:
        act = self.activities
        match effect:
            case states.Transitioned(source, dest, trigger):
                self.journal.transition(source, dest, trigger)
            case states.FaultRaised(code, reason, state, latched):
                self.journal.fault(code, reason, state, latched)
            case states.Ignored(trigger, state, why):
                if trigger in COMMAND_TRIGGERS:
                    log.info("command_ignored", command=trigger, state=state.name, why=why)
                else:
                    log.debug("input_ignored", input=trigger, state=state.name, why=why)
            case states.CycleStarted(number, valve_code):
                self.journal.begin_cycle(number, valve_code)
            case states.CycleEnded(ok, fault, reason):
                self.journal.end_cycle("ok" if ok else "fault", None if ok else {
                    "code": int(fault), "name": fault.name, "reason": reason})
            case states.VerifyHome():
                self.runner.begin("verify_home", act.verify_home())
            case states.Calibrate():
                self.journal.begin_calibration()
                self.runner.begin("calibrate", act.calibrate(),
                                  on_over=self.journal.end_calibration)
            case states.Measure(valve_code):
                self.runner.begin("measure", act.measure(valve_code))
            case states.Move(oat, corrective):
                self.runner.begin("move", act.move(oat, corrective))
            case states.Verify(valve_code, commanded, corrections):
                self.runner.begin("verify", act.verify(valve_code, commanded, corrections))
            case states.HomeMove(check_drift):
                self.runner.begin("home", act.home(check_drift))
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

    def _motion_sent(self, motion: Motion, oat: Oat | None) -> None:
        """The gate sent a MOVE or HOME: `close` stops it; a MOVE shows on the PLC."""
        self._motion = motion
        if oat is not None:
            self.last_motion = oat
        self._mirror()

    def _mirror(self) -> None:
        """Show the machine to the PLC (and the record) when anything in the block changed."""
        m = self.machine
        block = StatusBlock(state=int(m.state), status=int(m.status), fault_code=int(m.fault_code),
                            cycle_count=m.cycle_count & 0xFFFF, last_motion=self.last_motion,
                            loop=self._loop_figures())
        if block == self._status:
            return
        self._status = block
        self.plc.set_status(block)
        if self.on_status is not None:
            self.on_status(block)
        self.journal.plc_out(block)

    def _loop_figures(self) -> LoopFigures | None:
        """Registers 112-115, only in a cell with tool markers (else the block stays 12)."""
        if not self.cfg.closed_loop:
            return None
        act = self.activities
        return LoopFigures(*act.achieved, act.drift_mm, self.machine.corrections)

    # --- recipe reload: a new table between runs, never inside one ---------------------------

    async def reload_recipes(self) -> RecipeReloadResult:
        """Read the recipe table again from the config file (SIGHUP) and put it in force
        between runs: at once when none is open, else when the run in progress ends (a
        cycle keeps the recipe it started with). A table that does not validate is refused
        whole and the one in use stays; other keys that changed are named, not applied."""
        running = self.cfg
        try:
            reload = await asyncio.to_thread(reload_recipes, running)
        except ConfigError as err:
            log.error("recipes_reload_refused", path=err.path, problems=err.problems,
                      kept_sha256=running.recipes_sha256)
            return RecipeReloadResult("refused", running.recipes_sha256, tuple(err.problems))
        path = str(running.source.path) if running.source else None
        if reload.restart_keys:
            log.warning("config_restart_needed", path=path, keys=reload.restart_keys,
                        why="a reload applies only the recipe table")
        for warning in reload.warnings:
            log.warning("config_warning", path=path, warning=warning)
        new = reload.config
        keys = tuple(reload.restart_keys)
        if new.recipes_sha256 == self.cfg.recipes_sha256:
            self._held_recipes = None  # a held table reverted before it was applied
            log.info("recipes_unchanged", recipes_sha256=new.recipes_sha256)
            return RecipeReloadResult("unchanged", new.recipes_sha256, restart_keys=keys)
        self._held_recipes = new
        self._put_held_recipes_in_force()
        if self._held_recipes is not None:
            log.info("recipes_held", recipes_sha256=new.recipes_sha256,
                     why="in force when the run in progress ends")
            return RecipeReloadResult("held", new.recipes_sha256, restart_keys=keys)
        return RecipeReloadResult("applied", new.recipes_sha256, restart_keys=keys)

    def _put_held_recipes_in_force(self) -> None:
        """Swap the held table in for what the machine (START's check) and the activities
        (measure's recipe) read, only while no run is open."""
        new = self._held_recipes
        if new is None or self.journal.run is not None:
            return
        self._held_recipes = None
        previous = self.cfg.recipes_sha256
        self.cfg = self.activities.cfg = new
        self.machine.recipes = frozenset(new.recipes)
        self.journal.recipes_in_force(new, previous)

    # --- views for the CLI, the demo and the tests ------------------------------------------

    @property
    def state(self) -> State:
        return self.machine.state

    @property
    def status(self) -> StatusBlock:
        """The status block as last shown to the PLC."""
        return self._status or StatusBlock()

    @property
    def recording(self) -> Path | None:
        return self.journal.path

    @property
    def calibration(self) -> Calibration | None:
        """The calibration in use."""
        return self.activities.calibration


def _consume(fut: asyncio.Future[None]) -> None:
    """Retrieve a STOP ACK's outcome (a lost ACK is the robot driver's RobotLost)."""
    if not fut.cancelled():
        fut.exception()
