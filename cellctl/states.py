"""Pure state rules of the cell (issue 4): what each PLC command and each event does in each state.

No I/O and no clock. `CellMachine.handle(input)` applies one input and returns the
`Effect`s the runtime must carry out, in the order given: `Stop` and `Cancel` lead
(`split_urgent` checks it at every input), the rest follows as the rules emit it. Every
(trigger, state) pair has an explicit row in `ROWS`, so `ignore_invalid_triggers` is
False: a missing row is a bug that raises `MachineError`, never a silently dropped command.
`python -m cellctl.states --mermaid` / `--table` print the diagram and the state table
of docs/operation.md from the same rows.

Calibration has no state of its own (the PLC register has no value for it): it is an
activity inside Idle or Calibrated, flagged by `calibrating` and shown as BUSY.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from functools import partial
from typing import Any, ClassVar, TypeAlias

from transitions import EventData, Machine

from cellctl.contract import SAFETY_NONE, Safety, State, StatusBit
from cellctl.faults import FaultCode
from cellctl.transform import Oat


class Home(Enum):
    """What cellctl knows of the robot's position."""

    UNKNOWN = "unknown"  # not confirmed (start-up, after ROBOT_READY dropped, after a fault)
    AT_HOME = "at_home"  # WHERE within tolerance while ROBOT_READY, or HOME finished
    AWAY = "away"  # a MOVE was sent


def safety_fault(safety: Safety) -> FaultCode | None:
    """The fault a missing bit maps to; ESTOP wins over GUARD_OPEN over ROBOT_NOT_READY."""
    if not safety.estop_ok:
        return FaultCode.ESTOP
    if not safety.guard_ok:
        return FaultCode.GUARD_OPEN
    if not safety.robot_ready:
        return FaultCode.ROBOT_NOT_READY
    return None


# --- inputs: what the runtime feeds in -------------------------------------------------


@dataclass(frozen=True)
class StartCmd:
    trigger: ClassVar[str] = "start"
    valve_code: int


@dataclass(frozen=True)
class WeldDoneCmd:
    trigger: ClassVar[str] = "weld_done"


@dataclass(frozen=True)
class ResetCmd:
    trigger: ClassVar[str] = "reset"


@dataclass(frozen=True)
class CalibrateCmd:
    trigger: ClassVar[str] = "calibrate"


@dataclass(frozen=True)
class SafetyInput:
    trigger: ClassVar[str] = "safety_changed"
    safety: Safety


@dataclass(frozen=True)
class FaultInput:
    """Any contract fault seen by the runtime: PLC lost, robot/mocap failure, solver refusal."""

    trigger: ClassVar[str] = "fault"
    code: FaultCode
    reason: str


@dataclass(frozen=True)
class CalibrationDone:
    """The calibration activity solved, checked and saved a calibration."""

    trigger: ClassVar[str] = "calibration_done"


@dataclass(frozen=True)
class Measured:
    """The measuring activity solved a motion within the limits."""

    trigger: ClassVar[str] = "measured"
    oat: Oat


@dataclass(frozen=True)
class MotionDone:
    trigger: ClassVar[str] = "motion_done"


@dataclass(frozen=True)
class HomeDone:
    trigger: ClassVar[str] = "home_done"


@dataclass(frozen=True)
class HomeChecked:
    """Answer of a `VerifyHome`: is the robot's WHERE within the home tolerance."""

    trigger: ClassVar[str] = "home_checked"
    at_home: bool
    detail: str


@dataclass(frozen=True)
class Verified:
    """The verification found the plate within its position tolerance (closed loop)."""

    trigger: ClassVar[str] = "verified"
    position_mm: float
    angle_deg: float


@dataclass(frozen=True)
class CorrectionNeeded:
    """The verification found the plate outside its tolerance: `oat` is the corrected
    TRANS (still relative to home), within `verify.max_correction_*` and the soft limits."""

    trigger: ClassVar[str] = "correction_needed"
    oat: Oat
    position_mm: float
    angle_deg: float


@dataclass(frozen=True)
class HealthChanged:
    """The recorder's health or a link changed (the runtime looks at them, no I/O)."""

    trigger: ClassVar[str] = "health_changed"
    recording_ok: bool  # the recorder writes with free space above the reserve
    robot_link: bool  # the robot link is up and answering
    mocap_link: bool  # marker frames are arriving
    recording_reason: str = ""


Input = (
    StartCmd | WeldDoneCmd | ResetCmd | CalibrateCmd | SafetyInput | FaultInput
    | CalibrationDone | Measured | MotionDone | HomeDone | HomeChecked | HealthChanged
    | Verified | CorrectionNeeded
)
INPUT_TYPES: tuple[type, ...] = (
    StartCmd, WeldDoneCmd, ResetCmd, CalibrateCmd, SafetyInput, FaultInput,
    CalibrationDone, Measured, MotionDone, HomeDone, HomeChecked, HealthChanged,
    Verified, CorrectionNeeded,
)
TRIGGERS: tuple[str, ...] = tuple(t.trigger for t in INPUT_TYPES)  # type: ignore[attr-defined]


# --- effects: what the machine asks the runtime to do ----------------------------------


@dataclass(frozen=True)
class Stop:
    """Send STOP now, before anything else."""

    reason: str


@dataclass(frozen=True)
class Cancel:
    """Cancel the running activity (a fault interrupts it; nothing is ever resumed)."""


@dataclass(frozen=True)
class VerifyHome:
    """Ask the robot WHERE and answer with `HomeChecked`."""


@dataclass(frozen=True)
class Calibrate:
    """Collect the T-rod window, calibrate, check, save; answer `CalibrationDone` or a fault."""


@dataclass(frozen=True)
class Measure:
    """Collect the casting's window, solve, check limits; answer `Measured` or a fault."""

    valve_code: int


@dataclass(frozen=True)
class Move:
    """Send MOVE (through the runtime's motion gate); answer `MotionDone` or a fault.
    `corrective`: a closed loop's correction, at `verify.speed`."""

    oat: Oat
    corrective: bool = False


@dataclass(frozen=True)
class Verify:
    """Settle, collect the verification window, measure the plate against the casting;
    answer `Verified`, `CorrectionNeeded` or a fault (POSITION_NOT_REACHED once
    `corrections` reached `verify.max_corrections`)."""

    valve_code: int
    commanded: Oat
    corrections: int


@dataclass(frozen=True)
class HomeMove:
    """Send HOME (through the motion gate); answer `HomeDone` or a fault. `check_drift`
    (RESET's HOME in a closed-loop cell): then look at the tool at home (CALIBRATION_DRIFT)."""

    check_drift: bool = False


@dataclass(frozen=True)
class CycleStarted:
    """A new cycle (its number, if it completes) opens its record before its first effect."""

    number: int
    valve_code: int


@dataclass(frozen=True)
class CycleEnded:
    """The cycle ends with this input: the runtime closes its record once the input's other
    effects (its last transition, its fault) are recorded under the cycle's id."""

    ok: bool
    fault: FaultCode = FaultCode.NONE
    reason: str = ""


@dataclass(frozen=True)
class FaultRaised:
    """A fault to record. `latched` False: already in Fault, the first code stays on the PLC."""

    code: FaultCode
    reason: str
    state: State
    latched: bool = True


@dataclass(frozen=True)
class Ignored:
    """A command or result that has no effect in this state (acked by the driver, logged)."""

    trigger: str
    state: State
    why: str


@dataclass(frozen=True)
class Transitioned:
    source: State
    dest: State
    trigger: str


Effect = (
    Stop | Cancel | VerifyHome | Calibrate | Measure | Move | Verify | HomeMove | CycleStarted
    | CycleEnded | FaultRaised | Ignored | Transitioned
)


# --- effect order --------------------------------------------------------------------------


def split_urgent(effects: Sequence[Effect]) -> tuple[list[Effect], list[Effect]]:
    """`(stop and cancel, the rest)`: the machine emits `Stop` and `Cancel` first, so the
    runtime carries them out in the order given, before anything else (a robot hears STOP
    before the status block or the record is written). Raises AssertionError (a bug in the
    rules) when one comes after another kind of effect."""
    lead = 0
    while lead < len(effects) and isinstance(effects[lead], Stop | Cancel):
        lead += 1
    late = [e for e in effects[lead:] if isinstance(e, Stop | Cancel)]
    if late:
        raise AssertionError(f"effect order: {late[0]!r} after {effects[lead]!r}")
    return list(effects[:lead]), list(effects[lead:])


S = State
ALL = tuple(State)
IDLE_ISH = (S.Idle, S.Calibrated)


# --- the machine --------------------------------------------------------------------------


@dataclass(eq=False)
class CellMachine:
    """The model of the state rules: flags plus the `transitions` machine built from `ROWS`."""

    recipes: frozenset[int]
    calibrated: bool = False
    safety: Safety = SAFETY_NONE
    #: `recording.required`: no START while the recorder cannot write (RECORDING_FAILED)
    recording_required: bool = True
    #: the health the runtime saw last (`HealthChanged`); the status bits 5-7 show it
    recording_ok: bool = True
    recording_reason: str = ""
    robot_link: bool = True
    mocap_link: bool = True
    #: a cell with tool markers: after DONE the plate is verified (state 6)
    closed_loop: bool = False
    #: `verify.max_corrections`: corrective moves allowed per cycle
    max_corrections: int = 2
    state: State = field(init=False)
    previous_safety: Safety = field(init=False)
    calibrating: bool = field(default=False, init=False)
    home: Home = field(default=Home.UNKNOWN, init=False)
    fault_code: FaultCode = field(default=FaultCode.NONE, init=False)
    fault_reason: str = field(default="", init=False)
    cycle_count: int = field(default=0, init=False)
    valve_code: int | None = field(default=None, init=False)
    target: Oat | None = field(default=None, init=False)
    #: corrective moves sent in the current (or last) cycle
    corrections: int = field(default=0, init=False)
    cycle_active: bool = field(default=False, init=False)
    completing: bool = field(default=False, init=False)
    _effects: list[Effect] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        self.previous_safety = self.safety
        self.machine = Machine(
            model=self,
            states=list(State),
            transitions=[self._spec(r) for r in ROWS],
            initial=S.Calibrated if self.calibrated else S.Idle,
            auto_transitions=False,
            ignore_invalid_triggers=False,
            send_event=True,
            after_state_change=self._after_change,
        )
        # start-up: nothing moves before the robot's position is known
        self._effects.append(VerifyHome())

    def _spec(self, row: Row) -> dict[str, Any]:
        spec: dict[str, Any] = {
            "trigger": row.trigger,
            "source": list(row.sources),
            "dest": row.dest,
            "before": [partial(self._before, row)],
        }
        if row.guard is not None:
            spec["conditions"] = [partial(row.guard.test, self)]
        return spec

    # public API

    def handle(self, inp: Input) -> list[Effect]:
        """Apply one input; the effects to carry out, in order."""
        if isinstance(inp, SafetyInput):
            self.previous_safety, self.safety = self.safety, inp.safety
        self.trigger(inp.trigger, inp=inp)  # type: ignore[attr-defined]
        return self.take_effects()

    def take_effects(self) -> list[Effect]:
        """Effects queued outside `handle` (the start-up `VerifyHome`), checked in order."""
        effects, self._effects = self._effects, []
        split_urgent(effects)
        return effects

    @property
    def status(self) -> StatusBit:
        bits = StatusBit(0)
        if self.ready:
            bits |= StatusBit.READY
        if self.calibrating or self.state in (S.Measuring, S.Moving, S.Verifying, S.Reset):
            bits |= StatusBit.BUSY
        if self.state == S.AwaitingWeld:
            bits |= StatusBit.IN_POSITION
        if self.state == S.Fault:
            bits |= StatusBit.FAULT
        if self.calibrated:
            bits |= StatusBit.CALIBRATED
        if self.recording_ok:
            bits |= StatusBit.RECORDING_OK
        if self.robot_link:
            bits |= StatusBit.ROBOT_LINK_OK
        if self.mocap_link:
            bits |= StatusBit.MOCAP_LINK_OK
        return bits

    @property
    def ready(self) -> bool:
        """A START now would be accepted (recipe aside)."""
        return (self.state == S.Calibrated and not self.calibrating and self.safety.all_ok
                and self.home == Home.AT_HOME and not self._recording_refuses())

    def _recording_refuses(self) -> bool:
        """A cell that requires its record cannot record now."""
        return self.recording_required and not self.recording_ok

    # guards (transitions calls them with the EventData)

    def _calibrating(self, ev: EventData) -> bool:
        return self.calibrating

    def _safety_ok(self, ev: EventData) -> bool:
        return self.safety.all_ok

    def _safety_lost(self, ev: EventData) -> bool:
        return not self.safety.all_ok

    def _has_calibration(self, ev: EventData) -> bool:
        return self.calibrated

    def _start_refusal(self, valve_code: int) -> tuple[FaultCode, str] | None:
        code = safety_fault(self.safety)
        if code is not None:
            return code, f"START refused: {code.name} ({self._safety_text()})"
        if self.home != Home.AT_HOME:
            return FaultCode.ROBOT_NOT_READY, "START refused: robot not confirmed at home"
        if self._recording_refuses():
            return (FaultCode.RECORDING_FAILED,
                    f"START refused: the recorder cannot write ({self.recording_reason})")
        if valve_code not in self.recipes:
            return FaultCode.UNKNOWN_RECIPE, f"START refused: valve code {valve_code} has no recipe"
        return None

    def _start_refused(self, ev: EventData) -> bool:
        return self._start_refusal(ev.kwargs["inp"].valve_code) is not None

    def _calibrate_refusal(self) -> tuple[FaultCode, str] | None:
        code = safety_fault(self.safety)
        if code is not None:
            return code, f"CALIBRATE refused: {code.name} ({self._safety_text()})"
        if self.home != Home.AT_HOME:
            return FaultCode.ROBOT_NOT_READY, "CALIBRATE refused: robot not confirmed at home"
        return None

    def _calibrate_refused(self, ev: EventData) -> bool:
        return self._calibrate_refusal() is not None

    def _calibration_unsafe(self, ev: EventData) -> bool:
        return self.calibrating and not self.safety.all_ok

    def _weld_unsafe(self, ev: EventData) -> bool:
        return not (self.safety.estop_ok and self.safety.robot_ready)

    def _not_at_home(self, ev: EventData) -> bool:
        return not ev.kwargs["inp"].at_home and self.safety.robot_ready

    def _robot_link_down(self, ev: EventData) -> bool:
        return not self.robot_link

    def _verifies(self, ev: EventData) -> bool:
        return self.closed_loop

    def _drift_fault(self, ev: EventData) -> bool:
        return bool(ev.kwargs["inp"].code == FaultCode.CALIBRATION_DRIFT)

    def _no_correction_left(self, ev: EventData) -> bool:
        return self.corrections >= self.max_corrections

    # actions (run before the state changes)

    def _before(self, row: Row, ev: EventData) -> None:
        if row.fault is not None:
            self._set_fault(row.fault, f"{row.trigger.upper()} refused in {self.state.name}")
        if row.action is not None:
            row.action(self, ev)
        elif row.dest is None:
            self._effects.append(Ignored(row.trigger, self.state, row.note))

    def _set_fault(self, code: FaultCode, reason: str) -> None:
        self.fault_code, self.fault_reason = code, reason

    def _safety_text(self) -> str:
        return ", ".join(f"{k}={int(v)}" for k, v in self.safety._asdict().items())

    def _refuse_start(self, ev: EventData) -> None:
        refusal = self._start_refusal(ev.kwargs["inp"].valve_code)
        assert refusal is not None
        self._set_fault(*refusal)

    def _refuse_calibrate(self, ev: EventData) -> None:
        refusal = self._calibrate_refusal()
        assert refusal is not None
        self._set_fault(*refusal)

    def _safety_fault(self, ev: EventData) -> None:
        code = safety_fault(self.safety)
        if self.state == S.AwaitingWeld and code == FaultCode.GUARD_OPEN:
            code = FaultCode.ROBOT_NOT_READY  # guard open is allowed here: the other bit fell
        assert code is not None
        self._set_fault(code, f"{code.name} in {self.state.name} ({self._safety_text()})")

    def _take_fault(self, ev: EventData) -> None:
        inp: FaultInput = ev.kwargs["inp"]
        self._set_fault(inp.code, inp.reason)

    def _fault_again(self, ev: EventData) -> None:
        inp: FaultInput = ev.kwargs["inp"]
        self._effects.append(Stop(inp.reason))
        self._effects.append(FaultRaised(inp.code, inp.reason, S.Fault, latched=False))

    def _begin_cycle(self, ev: EventData) -> None:
        self.valve_code = ev.kwargs["inp"].valve_code
        self.cycle_active = True
        self.corrections = 0

    def _take_drift(self, ev: EventData) -> None:
        """A confirmed drift: the calibration is no longer trusted (CALIBRATED 0, READY 0)
        until a new CALIBRATE; a RESET clears the fault, not the drift."""
        self._take_fault(ev)
        self.calibrated = False

    def _correct(self, ev: EventData) -> None:
        inp: CorrectionNeeded = ev.kwargs["inp"]
        self.corrections += 1
        self.target = inp.oat
        self._effects.append(Move(inp.oat, corrective=True))

    def _too_many_corrections(self, ev: EventData) -> None:
        inp: CorrectionNeeded = ev.kwargs["inp"]
        self._set_fault(FaultCode.POSITION_NOT_REACHED,
                        f"plate {inp.position_mm:.2f} mm / {inp.angle_deg:.3f} deg off target "
                        f"after {self.corrections} corrections (verify.max_corrections "
                        f"{self.max_corrections})")

    def _verify_again(self, ev: EventData) -> None:
        assert self.valve_code is not None and self.target is not None
        self._effects.append(Verify(self.valve_code, self.target, self.corrections))

    def _take_motion(self, ev: EventData) -> None:
        self.target = ev.kwargs["inp"].oat

    def _finish_weld(self, ev: EventData) -> None:
        self.completing = True

    def _clear_fault(self, ev: EventData) -> None:
        self._set_fault(FaultCode.NONE, "")

    def _home_reached(self, ev: EventData) -> None:
        self.home = Home.AT_HOME
        if self.completing:
            self.cycle_count += 1
            self.completing = self.cycle_active = False
            self._effects.append(CycleEnded(ok=True))

    def _begin_calibration(self, ev: EventData) -> None:
        self.calibrating = True
        self._effects.append(Calibrate())

    def _accept_calibration(self, ev: EventData) -> None:
        self.calibrated, self.calibrating = True, False

    def _stop_on_drop(self, ev: EventData) -> None:
        """In Fault the robot should hold already; a falling bit repeats STOP, in case a
        robot that lost its link mid-motion came back still moving (STOP is no motion)."""
        fell = [name for name, was, now in zip(
            self.safety._fields, self.previous_safety, self.safety, strict=True) if was and not now]
        if fell:
            self._effects.append(Stop(f"{', '.join(fell)} fell in Fault"))

    def _idle_safety(self, ev: EventData) -> None:
        fell = self.previous_safety.robot_ready and not self.safety.robot_ready
        rose = self.safety.robot_ready and not self.previous_safety.robot_ready
        if fell:
            self.home = Home.UNKNOWN  # the robot may be jogged while not in remote
        elif rose and self.home == Home.UNKNOWN:
            self._effects.append(VerifyHome())

    def _take_health(self, ev: EventData) -> None:
        inp: HealthChanged = ev.kwargs["inp"]
        self.recording_ok, self.recording_reason = inp.recording_ok, inp.recording_reason
        self.robot_link, self.mocap_link = inp.robot_link, inp.mocap_link

    def _home_checked(self, ev: EventData) -> None:
        if ev.kwargs["inp"].at_home and self.safety.robot_ready:
            self.home = Home.AT_HOME

    def _not_home_fault(self, ev: EventData) -> None:
        self._set_fault(FaultCode.INTERNAL,
                        f"robot not at home ({ev.kwargs['inp'].detail}); RESET sends it home")

    # state entry (transitions binds on_enter_<State> by name)

    def on_enter_Measuring(self, ev: EventData) -> None:
        assert self.valve_code is not None
        self._effects.append(CycleStarted(self.cycle_count + 1, self.valve_code))
        self._effects.append(Measure(self.valve_code))

    def on_enter_Moving(self, ev: EventData) -> None:
        assert self.target is not None
        self.home = Home.AWAY
        self._effects.append(Move(self.target))

    def on_enter_Verifying(self, ev: EventData) -> None:
        self._verify_again(ev)

    def on_enter_Reset(self, ev: EventData) -> None:
        self.home = Home.UNKNOWN
        after_fault = ev.transition is not None and ev.transition.source == S.Fault.name
        self._effects.append(HomeMove(check_drift=self.closed_loop and after_fault
                                      and self.calibrated))

    def on_enter_Fault(self, ev: EventData) -> None:
        assert ev.transition is not None
        source = State[ev.transition.source]
        code, reason = self.fault_code, self.fault_reason
        self.calibrating = self.completing = False
        if source not in IDLE_ISH:
            self.home = Home.UNKNOWN  # the robot may be anywhere; only HOME confirms it again
        self._effects.append(Stop(reason))
        self._effects.append(Cancel())
        self._effects.append(FaultRaised(code, reason, source))
        if self.cycle_active:
            self.cycle_active = False
            self._effects.append(CycleEnded(ok=False, fault=code, reason=reason))

    def _after_change(self, ev: EventData) -> None:
        tr = ev.transition
        if tr is not None and tr.dest is not None:
            name = ev.event.name if ev.event is not None else "?"
            self._effects.append(Transitioned(State[tr.source], State[tr.dest], name))


# --- the state table ---------------------------------------------------------------------

M = CellMachine  # the rows name the machine's methods: M._safety_ok, M._begin_cycle, ...
#: what a row runs before the state changes (a `CellMachine` method, so mypy checks it)
Action: TypeAlias = Callable[[CellMachine, EventData], None]


@dataclass(frozen=True)
class Guard:
    """A row's condition: a `CellMachine` predicate and its words for the docs."""

    test: Callable[[CellMachine, EventData], bool]
    label: str  # the diagram's edge label
    text: str  # the state table's "when" column


CALIBRATING = Guard(M._calibrating, "calibrating", "calibration running")
SAFE = Guard(M._safety_ok, "safety ok", "ESTOP_OK, GUARD_OK and ROBOT_READY are 1")
UNSAFE = Guard(M._safety_lost, "safety lost", "a safety bit is 0")
START_REFUSED = Guard(M._start_refused, "refused",
                      "a safety bit is 0, the robot is not confirmed at home, the recording"
                      " is required and cannot be written, or the recipe is unknown")
CALIBRATE_REFUSED = Guard(M._calibrate_refused, "refused",
                          "a safety bit is 0 or the robot is not confirmed at home")
CALIBRATION_UNSAFE = Guard(M._calibration_unsafe, "calibrating, safety lost",
                           "calibration running and a safety bit is 0")
WELD_UNSAFE = Guard(M._weld_unsafe, "ESTOP or ROBOT_READY lost",
                    "ESTOP_OK or ROBOT_READY is 0")
NOT_AT_HOME = Guard(M._not_at_home, "not at home",
                    "robot away from home while ROBOT_READY is 1")
ROBOT_LINK_DOWN = Guard(M._robot_link_down, "robot link down",
                        "the robot link is down (ROBOT_LINK_OK is 0)")
VERIFIES = Guard(M._verifies, "closed loop", "the cell has tool markers (closed loop)")
DRIFT = Guard(M._drift_fault, "CALIBRATION_DRIFT", "the fault is CALIBRATION_DRIFT")
NO_CORRECTION_LEFT = Guard(M._no_correction_left, "no correction left",
                           "`verify.max_corrections` corrective moves were sent already")
HAS_CALIBRATION = Guard(M._has_calibration, "calibrated",
                        "a valid calibration is loaded")


@dataclass(frozen=True)
class Row:
    """One line of the state table; rows of a trigger are tried in order, first match wins.

    `guard` is the row's condition; `action` runs before the state changes; `fault` is the
    code of a fixed refusal. `dest` None means stay in the state (no exit/enter).
    """

    trigger: str
    sources: tuple[State, ...]
    dest: State | None
    note: str
    guard: Guard | None = None
    action: Action | None = None
    fault: FaultCode | None = None


STALE = "ignored: stale answer of an activity that was cancelled"
ROWS: tuple[Row, ...] = (
    # START
    Row("start", IDLE_ISH, None, "ignored while calibrating (BUSY)", guard=CALIBRATING),
    Row("start", (S.Idle,), S.Fault, "refused: NOT_CALIBRATED", fault=FaultCode.NOT_CALIBRATED),
    Row("start", (S.Calibrated,), S.Fault,
        "refused: ESTOP / GUARD_OPEN / ROBOT_NOT_READY (safety or robot not confirmed at home),"
        " RECORDING_FAILED (`recording.required` and the recorder cannot write),"
        " else UNKNOWN_RECIPE", guard=START_REFUSED, action=M._refuse_start),
    Row("start", (S.Calibrated,), S.Measuring, "new cycle: collect the casting's window",
        action=M._begin_cycle),
    Row("start", (S.Measuring, S.Moving, S.Verifying, S.AwaitingWeld, S.Reset), None,
        "ignored: a cycle is running"),
    Row("start", (S.Fault,), None, "ignored: RESET first"),
    # WELD_DONE
    Row("weld_done", (S.AwaitingWeld,), S.Reset, "robot goes HOME", guard=SAFE,
        action=M._finish_weld),
    Row("weld_done", (S.AwaitingWeld,), None,
        "ignored while GUARD_OK is 0 (send it again once the guard is closed)"),
    Row("weld_done", tuple(s for s in ALL if s != S.AwaitingWeld), None,
        "ignored: not awaiting a weld"),
    # RESET
    Row("reset", (S.Fault,), None,
        "acknowledged and ignored: the fault stays until the robot link is back",
        guard=ROBOT_LINK_DOWN),
    Row("reset", (S.Fault,), S.Reset, "fault cleared, robot goes HOME", guard=SAFE,
        action=M._clear_fault),
    Row("reset", (S.Fault,), None, "ignored: stay in Fault until all safety bits are 1"),
    Row("reset", tuple(s for s in ALL if s != S.Fault), None, "ignored: no fault to reset"),
    # CALIBRATE
    Row("calibrate", IDLE_ISH, None, "ignored: calibration already running", guard=CALIBRATING),
    Row("calibrate", IDLE_ISH, S.Fault, "refused: ESTOP / GUARD_OPEN / ROBOT_NOT_READY",
        guard=CALIBRATE_REFUSED, action=M._refuse_calibrate),
    Row("calibrate", IDLE_ISH, None, "calibration starts (BUSY): collect the T-rod window",
        action=M._begin_calibration),
    Row("calibrate", (S.Measuring, S.Moving, S.Verifying, S.AwaitingWeld, S.Reset, S.Fault), None,
        "ignored: only from Idle or Calibrated"),
    # safety bits changed
    Row("safety_changed", IDLE_ISH, S.Fault,
        "calibration aborted: ESTOP / GUARD_OPEN / ROBOT_NOT_READY",
        guard=CALIBRATION_UNSAFE, action=M._safety_fault),
    Row("safety_changed", IDLE_ISH, None,
        "no fault: READY follows; ROBOT_READY 0 forgets the home position, 1 asks WHERE again",
        action=M._idle_safety),
    Row("safety_changed", (S.Measuring, S.Moving, S.Verifying, S.Reset), S.Fault,
        "ESTOP / GUARD_OPEN / ROBOT_NOT_READY (ESTOP wins)", guard=UNSAFE,
        action=M._safety_fault),
    Row("safety_changed", (S.AwaitingWeld,), S.Fault, "ESTOP / ROBOT_NOT_READY",
        guard=WELD_UNSAFE, action=M._safety_fault),
    Row("safety_changed", (S.Measuring, S.Moving, S.Verifying, S.Reset, S.AwaitingWeld), None,
        "no fault (in AwaitingWeld the guard may open for welding; the robot holds still)"),
    Row("safety_changed", (S.Fault,), None,
        "noted (RESET needs all bits 1); a bit that falls sends STOP again",
        action=M._stop_on_drop),
    # any contract fault
    Row("fault", tuple(s for s in ALL if s != S.Fault), S.Fault,
        "STOP, the fault's code, the record; CALIBRATED 0 until a new CALIBRATE (a RESET"
        " clears the fault, not the drift)", guard=DRIFT, action=M._take_drift),
    Row("fault", tuple(s for s in ALL if s != S.Fault), S.Fault,
        "STOP, the fault's code, the record", action=M._take_fault),
    Row("fault", (S.Fault,), None, "STOP again and recorded; the first fault code stays",
        action=M._fault_again),
    # answers of activities
    Row("calibration_done", IDLE_ISH, S.Calibrated, "calibration saved and in use",
        guard=CALIBRATING, action=M._accept_calibration),
    Row("calibration_done", ALL, None, STALE),
    Row("measured", (S.Measuring,), S.Moving, "MOVE sent", guard=SAFE,
        action=M._take_motion),
    Row("measured", (S.Measuring,), S.Fault, "ESTOP / GUARD_OPEN / ROBOT_NOT_READY",
        action=M._safety_fault),
    Row("measured", tuple(s for s in ALL if s != S.Measuring), None, STALE),
    Row("motion_done", (S.Moving,), S.Verifying,
        "settle, then measure the plate against the casting", guard=VERIFIES),
    Row("motion_done", (S.Moving,), S.AwaitingWeld, "IN_POSITION: the operator may weld"),
    Row("motion_done", (S.Verifying,), None, "the correction is done: verify again",
        action=M._verify_again),
    Row("motion_done", tuple(s for s in ALL if s not in (S.Moving, S.Verifying)), None, STALE),
    Row("verified", (S.Verifying,), S.AwaitingWeld,
        "IN_POSITION: the plate is within its tolerance, the operator may weld"),
    Row("verified", tuple(s for s in ALL if s != S.Verifying), None, STALE),
    Row("correction_needed", (S.Verifying,), S.Fault,
        "POSITION_NOT_REACHED, STOP, nothing welded", guard=NO_CORRECTION_LEFT,
        action=M._too_many_corrections),
    Row("correction_needed", (S.Verifying,), S.Fault, "ESTOP / GUARD_OPEN / ROBOT_NOT_READY",
        guard=UNSAFE, action=M._safety_fault),
    Row("correction_needed", (S.Verifying,), None,
        "corrective MOVE at `verify.speed` (through the motion gate); stays in Verifying",
        action=M._correct),
    Row("correction_needed", tuple(s for s in ALL if s != S.Verifying), None, STALE),
    Row("home_done", (S.Reset,), S.Calibrated, "at home; a finished cycle counts",
        guard=HAS_CALIBRATION, action=M._home_reached),
    Row("home_done", (S.Reset,), S.Idle, "at home, no calibration", action=M._home_reached),
    Row("home_done", tuple(s for s in ALL if s != S.Reset), None, STALE),
    Row("home_checked", IDLE_ISH, S.Fault, "INTERNAL: robot not at home, RESET sends it home",
        guard=NOT_AT_HOME, action=M._not_home_fault),
    Row("home_checked", IDLE_ISH, None,
        "robot confirmed at home (only while ROBOT_READY is 1)", action=M._home_checked),
    Row("home_checked", (S.Measuring, S.Moving, S.Verifying, S.AwaitingWeld, S.Reset, S.Fault),
        None, STALE),
    # the recorder's health and the links
    Row("health_changed", ALL, None,
        "RECORDING_OK, ROBOT_LINK_OK, MOCAP_LINK_OK follow; with `recording.required` READY"
        " and START follow RECORDING_OK, and a cycle under way runs to its end (its MOVE is"
        " withheld by the motion gate)", action=M._take_health),
)


def _check_total(rows: Sequence[Row]) -> None:
    """Every trigger in every state ends in an unguarded row: the table leaves nothing out."""
    for trigger in TRIGGERS:
        for state in State:
            if not any(r.trigger == trigger and state in r.sources and r.guard is None
                       for r in rows):
                raise AssertionError(f"state table: no fallback row for {trigger} in {state.name}")


_check_total(ROWS)


# --- documentation, generated from ROWS ---------------------------------------------------


def _row_label(row: Row) -> str:
    if row.guard is not None:
        return f"{row.trigger} [{row.guard.label}]"
    return f"{row.trigger} [else]" if _guarded_before(row, row.sources[0]) else row.trigger


def mermaid() -> str:
    """The state diagram (state changes only) as Mermaid, via transitions' mermaid engine."""
    from transitions.extensions import GraphMachine

    class _Model:
        pass

    changes = [
        {"trigger": r.trigger, "source": [s.name for s in r.sources], "dest": r.dest.name,
         "label": _row_label(r)}
        for r in ROWS if r.dest is not None
    ]
    model = _Model()
    GraphMachine(model=model, states=[s.name for s in State], transitions=changes,
                 initial=S.Idle.name, auto_transitions=False, graph_engine="mermaid",
                 title="cellctl states")
    lines = model.get_graph().draw(None).splitlines()  # type: ignore[attr-defined]
    # drop the styling of the "current" state: the diagram is of the rules, not of a run
    return "\n".join(ln.rstrip() for ln in lines if "Class " not in ln and "classDef" not in ln)


def table() -> str:
    """The state table as markdown: for each state, each trigger's rows in order."""
    out: list[str] = []
    for state in State:
        out += [f"#### {state.name} (state {int(state)})", "",
                "| input | when | goes to | what happens |", "|---|---|---|---|"]
        for row in ROWS:
            if state in row.sources:
                when = row.guard.text if row.guard else "otherwise" if _guarded_before(
                    row, state) else "always"
                dest = row.dest.name if row.dest is not None else "(stays)"
                out.append(f"| `{row.trigger}` | {when} | {dest} | {row.note} |")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def _guarded_before(row: Row, state: State) -> bool:
    """Whether a guarded row of the same trigger and state precedes `row`."""
    for other in ROWS:
        if other is row:
            return False
        if other.trigger == row.trigger and state in other.sources and other.guard:
            return True
    return False


def main(argv: Iterable[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cellctl.states", description=__doc__)
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--mermaid", action="store_true", help="print the state diagram")
    group.add_argument("--table", action="store_true", help="print the state table (markdown)")
    args = parser.parse_args(None if argv is None else list(argv))
    sys.stdout.write((mermaid() + "\n") if args.mermaid else table())
    return 0


if __name__ == "__main__":
    sys.exit(main())
