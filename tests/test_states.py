"""The pure state rules: every transition, a fault from each state, and a property test."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl import states
from cellctl.faults import FaultCode
from cellctl.states import (
    Calibrate,
    CalibrateCmd,
    CalibrationDone,
    Cancel,
    CellMachine,
    CorrectionNeeded,
    CycleEnded,
    CycleStarted,
    FaultInput,
    FaultRaised,
    HealthChanged,
    Home,
    HomeChecked,
    HomeDone,
    HomeMove,
    Ignored,
    Measure,
    Measured,
    MotionDone,
    Move,
    ResetCmd,
    Safety,
    SafetyInput,
    StartCmd,
    State,
    StatusBit,
    Stop,
    Transitioned,
    Verified,
    Verify,
    VerifyHome,
    WeldDoneCmd,
)
from cellctl.transform import Oat

RECIPE = 7
UNKNOWN = 8
OK = Safety(True, True, True)
OAT = Oat(10.0, -5.0, -100.0, 1.0, 2.0, 3.0)
DOC = Path(__file__).resolve().parents[1] / "docs" / "operation.md"


#: the recorder and both links healthy: the bits a machine that was told nothing shows
LINKS = StatusBit.RECORDING_OK | StatusBit.ROBOT_LINK_OK | StatusBit.MOCAP_LINK_OK


def at_home(calibrated: bool = True) -> CellMachine:
    """A machine after start-up: safety OK, robot confirmed at home."""
    m = CellMachine(recipes=frozenset({RECIPE}), calibrated=calibrated, safety=OK)
    assert m.take_effects() == [VerifyHome()]
    assert m.handle(HomeChecked(True, "at home")) == []
    return m


def machine_in(state: State) -> CellMachine:
    m = at_home(calibrated=state != State.Idle)
    m.closed_loop = state == State.Verifying
    path: dict[State, list[states.Input]] = {
        State.Idle: [],
        State.Calibrated: [],
        State.Measuring: [StartCmd(RECIPE)],
        State.Moving: [StartCmd(RECIPE), Measured(OAT)],
        State.AwaitingWeld: [StartCmd(RECIPE), Measured(OAT), MotionDone()],
        State.Reset: [StartCmd(RECIPE), Measured(OAT), MotionDone(), WeldDoneCmd()],
        State.Verifying: [StartCmd(RECIPE), Measured(OAT), MotionDone()],
        State.Fault: [FaultInput(FaultCode.MOCAP_LOST, "test")],
    }
    for inp in path[state]:
        m.handle(inp)
    assert m.state == state
    return m


def kinds(effects: list[states.Effect]) -> list[type]:
    return [type(e) for e in effects]


def test_state_register_values_are_the_contracts() -> None:
    assert {s.name: int(s) for s in State} == {
        "Idle": 0, "Calibrated": 1, "Measuring": 2, "Moving": 3, "AwaitingWeld": 4,
        "Reset": 5, "Verifying": 6, "Fault": 9,
    }
    assert [int(b) for b in StatusBit] == [1, 2, 4, 8, 16, 32, 64, 128]


def test_full_cycle_effects_and_status_bits() -> None:
    m = at_home()
    assert m.status == StatusBit.READY | StatusBit.CALIBRATED | LINKS
    eff = m.handle(StartCmd(RECIPE))
    assert eff[:2] == [CycleStarted(1, RECIPE), Measure(RECIPE)]
    assert eff[2] == Transitioned(State.Calibrated, State.Measuring, "start")
    assert m.status == StatusBit.BUSY | StatusBit.CALIBRATED | LINKS
    assert kinds(m.handle(Measured(OAT))) == [Move, Transitioned]
    assert m.state == State.Moving and m.home == Home.AWAY
    assert m.status == StatusBit.BUSY | StatusBit.CALIBRATED | LINKS
    m.handle(MotionDone())
    assert m.state == State.AwaitingWeld
    assert m.status == StatusBit.IN_POSITION | StatusBit.CALIBRATED | LINKS
    assert kinds(m.handle(WeldDoneCmd())) == [HomeMove, Transitioned]
    assert m.state == State.Reset and m.status == StatusBit.BUSY | StatusBit.CALIBRATED | LINKS
    eff = m.handle(HomeDone())
    assert eff[0] == CycleEnded(ok=True)
    assert m.state == State.Calibrated and m.cycle_count == 1 and m.home == Home.AT_HOME
    assert m.status == StatusBit.READY | StatusBit.CALIBRATED | LINKS
    assert m.handle(StartCmd(RECIPE))[0] == CycleStarted(2, RECIPE)


@pytest.mark.parametrize("state", list(State))
def test_a_fault_from_each_state_stops_first(state: State) -> None:
    m = machine_in(state)
    before = m.fault_code
    eff = m.handle(FaultInput(FaultCode.ROBOT_ERROR, "ERR 12 collision"))
    assert m.state == State.Fault
    assert isinstance(eff[0], Stop)
    assert m.status & StatusBit.FAULT and not m.status & (StatusBit.READY | StatusBit.BUSY)
    raised = [e for e in eff if isinstance(e, FaultRaised)]
    assert len(raised) == 1 and raised[0].code == FaultCode.ROBOT_ERROR
    if state == State.Fault:
        # already faulted: recorded, but the first code stays on the PLC
        assert not raised[0].latched and m.fault_code == before
    else:
        assert eff[1] == Cancel() and raised[0].state == state
        assert m.fault_code == FaultCode.ROBOT_ERROR
    in_cycle = state in (State.Measuring, State.Moving, State.Verifying, State.AwaitingWeld,
                         State.Reset)
    ended = [e for e in eff if isinstance(e, CycleEnded)]
    assert ended == ([CycleEnded(False, FaultCode.ROBOT_ERROR, "ERR 12 collision")]
                     if in_cycle else [])


@pytest.mark.parametrize("state", list(State))
def test_reset_from_fault_homes_and_never_resumes(state: State) -> None:
    m = machine_in(state)
    if state != State.Fault:
        m.handle(FaultInput(FaultCode.ROBOT_TIMEOUT, "no DONE"))
    # stale answers of the interrupted activity change nothing
    for stale in (Measured(OAT), MotionDone(), HomeDone(), CalibrationDone()):
        assert kinds(m.handle(stale)) == [Ignored]
    eff = m.handle(ResetCmd())
    assert kinds(eff) == [HomeMove, Transitioned] and m.state == State.Reset
    assert m.fault_code == FaultCode.NONE
    m.handle(HomeDone())
    assert m.state == (State.Idle if state == State.Idle else State.Calibrated)
    assert m.cycle_count == 0
    assert m.ready == (state != State.Idle)


def test_reset_with_safety_not_ok_stays_in_fault() -> None:
    m = machine_in(State.Moving)
    m.handle(SafetyInput(Safety(False, True, True)))
    assert m.fault_code == FaultCode.ESTOP
    assert kinds(m.handle(ResetCmd())) == [Ignored]
    m.handle(SafetyInput(Safety(True, True, False)))
    assert kinds(m.handle(ResetCmd())) == [Ignored]
    assert m.state == State.Fault and m.fault_code == FaultCode.ESTOP
    m.handle(SafetyInput(OK))
    assert kinds(m.handle(ResetCmd()))[0] is HomeMove


SAFETY_CASES = [
    # state, bits after the change, expected fault (None: no fault)
    (State.Measuring, (False, False, False), FaultCode.ESTOP),
    (State.Moving, (True, False, False), FaultCode.GUARD_OPEN),
    (State.Moving, (False, True, True), FaultCode.ESTOP),
    (State.Reset, (True, True, False), FaultCode.ROBOT_NOT_READY),
    (State.Measuring, (True, False, True), FaultCode.GUARD_OPEN),
    (State.AwaitingWeld, (True, False, True), None),
    (State.AwaitingWeld, (False, False, True), FaultCode.ESTOP),
    (State.AwaitingWeld, (True, False, False), FaultCode.ROBOT_NOT_READY),
    (State.Idle, (False, False, False), None),
    (State.Calibrated, (False, True, True), None),
    (State.Calibrated, (True, True, False), None),
]


@pytest.mark.parametrize(("state", "bits", "expected"), SAFETY_CASES)
def test_safety_drop(state: State, bits: tuple[bool, bool, bool], expected: FaultCode) -> None:
    m = machine_in(state)
    code_before = m.fault_code
    eff = m.handle(SafetyInput(Safety(*bits)))
    if expected is None:
        assert m.state == state and m.fault_code == code_before
        assert not any(isinstance(e, Stop | Move | HomeMove) for e in eff)
        assert not m.ready
    else:
        assert m.state == State.Fault and m.fault_code == expected
        assert isinstance(eff[0], Stop)


def test_a_bit_that_falls_in_fault_repeats_stop_and_moves_nothing() -> None:
    """A robot that lost its link mid-motion may come back still moving: STOP again."""
    m = machine_in(State.Fault)
    code_before = m.fault_code
    m.handle(SafetyInput(OK))
    eff = m.handle(SafetyInput(Safety(True, False, True)))
    assert m.state == State.Fault and m.fault_code == code_before
    assert [type(e) for e in eff if isinstance(e, Stop | Move | HomeMove)] == [Stop]
    assert "guard_ok" in next(e for e in eff if isinstance(e, Stop)).reason
    rise = m.handle(SafetyInput(OK))  # a bit coming back is no reason to stop (nor move)
    assert not any(isinstance(e, Stop | Move | HomeMove) for e in rise)


def test_guard_open_while_welding_holds_and_weld_done_waits_for_the_guard() -> None:
    m = machine_in(State.AwaitingWeld)
    m.handle(SafetyInput(Safety(True, False, True)))
    assert kinds(m.handle(WeldDoneCmd())) == [Ignored]
    assert m.state == State.AwaitingWeld and m.status & StatusBit.IN_POSITION
    m.handle(SafetyInput(OK))
    assert m.state == State.AwaitingWeld  # the ignored edge is not remembered
    assert kinds(m.handle(WeldDoneCmd()))[0] is HomeMove


@pytest.mark.parametrize(
    ("machine", "inp", "code"),
    [
        ("idle", StartCmd(RECIPE), FaultCode.NOT_CALIBRATED),
        ("calibrated", StartCmd(UNKNOWN), FaultCode.UNKNOWN_RECIPE),
        ("estop", StartCmd(RECIPE), FaultCode.ESTOP),
        ("guard", StartCmd(UNKNOWN), FaultCode.GUARD_OPEN),
        ("not_ready", StartCmd(RECIPE), FaultCode.ROBOT_NOT_READY),
        ("home_unknown", StartCmd(RECIPE), FaultCode.ROBOT_NOT_READY),
        ("estop", CalibrateCmd(), FaultCode.ESTOP),
        ("home_unknown", CalibrateCmd(), FaultCode.ROBOT_NOT_READY),
    ],
)
def test_refused_commands_fault(machine: str, inp: states.Input, code: FaultCode) -> None:
    m = at_home(calibrated=machine != "idle")
    bits = {"estop": (False, True, True), "guard": (True, False, True),
            "not_ready": (True, True, False)}.get(machine)
    if bits:
        m.handle(SafetyInput(Safety(*bits)))
    if machine == "home_unknown":
        m.handle(SafetyInput(Safety(True, True, False)))
        assert m.handle(SafetyInput(OK)) == [VerifyHome()]  # WHERE asked, no answer yet
        assert not m.ready
    eff = m.handle(inp)
    assert m.state == State.Fault and m.fault_code == code
    assert isinstance(eff[0], Stop)
    assert not any(isinstance(e, Move | HomeMove | Measure | CycleStarted) for e in eff)


@pytest.mark.parametrize("state", [State.Measuring, State.Moving, State.AwaitingWeld,
                                   State.Reset, State.Fault])
def test_commands_outside_their_state_are_ignored(state: State) -> None:
    m = machine_in(state)
    for inp in (StartCmd(RECIPE), CalibrateCmd()):
        assert kinds(m.handle(inp)) == [Ignored]
        assert m.state == state
    if state != State.AwaitingWeld:
        assert kinds(m.handle(WeldDoneCmd())) == [Ignored]
    if state != State.Fault:
        assert kinds(m.handle(ResetCmd())) == [Ignored]
    assert m.state == state


def test_calibration_from_idle_and_recalibration() -> None:
    m = at_home(calibrated=False)
    assert not m.ready and not m.status & StatusBit.CALIBRATED
    assert m.handle(CalibrateCmd()) == [Calibrate()]
    assert m.calibrating and m.status == StatusBit.BUSY | LINKS and m.state == State.Idle
    assert kinds(m.handle(CalibrateCmd())) == [Ignored]
    assert kinds(m.handle(StartCmd(RECIPE))) == [Ignored]  # BUSY: not a NOT_CALIBRATED fault
    eff = m.handle(CalibrationDone())
    assert eff == [Transitioned(State.Idle, State.Calibrated, "calibration_done")]
    assert m.status == StatusBit.READY | StatusBit.CALIBRATED | LINKS
    # recalibrate from Calibrated
    assert m.handle(CalibrateCmd()) == [Calibrate()]
    assert not m.ready
    m.handle(CalibrationDone())
    assert m.state == State.Calibrated and m.ready
    assert kinds(m.handle(CalibrationDone())) == [Ignored]  # no calibration running: stale


def test_calibration_failure_and_safety_drop_while_calibrating() -> None:
    m = at_home(calibrated=False)
    m.handle(CalibrateCmd())
    eff = m.handle(FaultInput(FaultCode.CALIBRATION_INVALID, "rms 3 mm"))
    assert kinds(eff)[:3] == [Stop, Cancel, FaultRaised] and not m.calibrating
    m.handle(ResetCmd())
    m.handle(HomeDone())
    assert m.state == State.Idle
    m.handle(CalibrateCmd())
    eff = m.handle(SafetyInput(Safety(True, True, False)))
    assert m.state == State.Fault and m.fault_code == FaultCode.ROBOT_NOT_READY
    assert kinds(eff)[:2] == [Stop, Cancel]


def test_start_up_not_at_home_is_an_internal_fault_until_reset() -> None:
    m = CellMachine(recipes=frozenset({RECIPE}), calibrated=True, safety=OK)
    assert m.take_effects() == [VerifyHome()]
    assert not m.ready  # nothing starts before WHERE has answered
    eff = m.handle(HomeChecked(False, "12.0 mm / 0.0 deg from home"))
    assert m.state == State.Fault and m.fault_code == FaultCode.INTERNAL
    assert isinstance(eff[0], Stop) and "not at home" in m.fault_reason
    assert kinds(m.handle(ResetCmd()))[0] is HomeMove
    m.handle(HomeDone())
    assert m.ready


def test_robot_ready_drop_forgets_home_and_where_is_asked_again() -> None:
    m = at_home()
    assert m.handle(SafetyInput(Safety(True, True, False))) == []
    assert m.home == Home.UNKNOWN
    # a WHERE answered while ROBOT_READY is 0 is not trusted
    m.handle(HomeChecked(True, "at home"))
    assert m.home == Home.UNKNOWN
    assert m.handle(SafetyInput(OK)) == [VerifyHome()]
    assert not m.ready
    m.handle(HomeChecked(True, "at home"))
    assert m.ready
    # a guard or e-stop blip does not forget the position
    m.handle(SafetyInput(Safety(False, False, True)))
    assert m.handle(SafetyInput(OK)) == [] and m.ready


@pytest.mark.parametrize("trigger_type", states.INPUT_TYPES)
@pytest.mark.parametrize("state", list(State))
def test_every_input_is_defined_in_every_state(state: State, trigger_type: type) -> None:
    samples: dict[type, states.Input] = {
        StartCmd: StartCmd(RECIPE), WeldDoneCmd: WeldDoneCmd(), ResetCmd: ResetCmd(),
        CalibrateCmd: CalibrateCmd(), SafetyInput: SafetyInput(OK),
        FaultInput: FaultInput(FaultCode.PLC_LOST, "x"), CalibrationDone: CalibrationDone(),
        Measured: Measured(OAT), MotionDone: MotionDone(), HomeDone: HomeDone(),
        HomeChecked: HomeChecked(True, "x"),
        HealthChanged: HealthChanged(False, False, False, "x"),
        Verified: Verified(0.1, 0.01), CorrectionNeeded: CorrectionNeeded(OAT, 1.0, 0.1),
    }
    m = machine_in(state)
    m.handle(samples[trigger_type])  # never a MachineError


def test_state_table_rejects_a_missing_row() -> None:
    rows = tuple(r for r in states.ROWS if not (r.trigger == "reset" and r.guard is None))
    with pytest.raises(AssertionError, match="no fallback row for reset"):
        states._check_total(rows)


def test_stop_and_cancel_lead_and_a_late_one_is_a_bug() -> None:
    fault = FaultRaised(FaultCode.ESTOP, "x", State.Moving)
    assert states.split_urgent([Stop("x"), Cancel(), fault]) == ([Stop("x"), Cancel()], [fault])
    assert states.split_urgent([fault]) == ([], [fault])
    with pytest.raises(AssertionError, match="effect order: Stop"):
        states.split_urgent([fault, Stop("x")])


def test_guards_and_actions_are_machine_methods_with_their_doc_words() -> None:
    for row in states.ROWS:
        if row.guard is not None:
            assert getattr(CellMachine, row.guard.test.__name__) is row.guard.test
            assert row.guard.label and row.guard.text
        if row.action is not None:
            assert getattr(CellMachine, row.action.__name__) is row.action


def _doc_block(name: str) -> str:
    text = DOC.read_text(encoding="utf-8")
    match = re.search(rf"<!-- {name}:begin -->\n(.*?)<!-- {name}:end -->", text, re.S)
    assert match, f"docs/operation.md has no {name} block"
    return match.group(1)


def test_doc_diagram_and_table_are_generated_from_the_machine() -> None:
    assert _doc_block("diagram") == f"```mermaid\n{states.mermaid()}\n```\n", (
        "regenerate with: python -m cellctl.states --mermaid")
    assert _doc_block("table") == states.table(), (
        "regenerate with: python -m cellctl.states --table")


def test_cli_prints_the_diagram(capsys: pytest.CaptureFixture[str]) -> None:
    assert states.main(["--mermaid"]) == 0
    out = capsys.readouterr().out
    assert "stateDiagram-v2" in out and "Moving --> AwaitingWeld: motion_done" in out


# --- property: no MOVE or HOME outside the rules ------------------------------------------

bits = st.builds(Safety, st.booleans(), st.booleans(), st.booleans())
inputs = st.one_of(
    st.builds(StartCmd, st.sampled_from([RECIPE, UNKNOWN])),
    st.just(WeldDoneCmd()), st.just(ResetCmd()), st.just(CalibrateCmd()),
    st.builds(SafetyInput, bits),
    st.builds(SafetyInput, st.just(OK)),
    st.builds(FaultInput, st.sampled_from(list(FaultCode)[1:]), st.just("random")),
    st.just(CalibrationDone()), st.just(Measured(OAT)), st.just(MotionDone()),
    st.just(HomeDone()), st.builds(HomeChecked, st.booleans(), st.just("random")),
    st.builds(HealthChanged, st.booleans(), st.booleans(), st.booleans(), st.just("random")),
    st.just(Verified(0.1, 0.01)), st.just(CorrectionNeeded(OAT, 1.0, 0.1)),
)


@settings(max_examples=400, deadline=None)
@given(calibrated=st.booleans(), start_safety=bits, required=st.booleans(),
       closed_loop=st.booleans(), sequence=st.lists(inputs, max_size=60))
def test_random_sequences_never_move_outside_the_rules(
    calibrated: bool, start_safety: Safety, required: bool, closed_loop: bool,
    sequence: list[states.Input],
) -> None:
    m = CellMachine(recipes=frozenset({RECIPE}), calibrated=calibrated, safety=start_safety,
                    recording_required=required, closed_loop=closed_loop)
    m.take_effects()
    moves_this_cycle = corrections = 0
    faulted_since_start = False
    for inp in sequence:
        before = m.state
        was_calibrated = m.calibrated
        eff = m.handle(inp)
        for e in eff:
            if isinstance(e, Move | HomeMove):
                assert m.safety.all_ok, f"{e} with safety {m.safety}"
            if isinstance(e, Move) and e.corrective:
                # a correction: only a closed-loop cell's verification asks for one, in 6
                assert closed_loop and isinstance(inp, CorrectionNeeded)
                assert before == m.state == State.Verifying and not faulted_since_start
                corrections += 1
                assert corrections <= m.max_corrections
            elif isinstance(e, Move):
                assert isinstance(inp, Measured) and before == State.Measuring
                assert was_calibrated and not faulted_since_start
                moves_this_cycle += 1
                assert moves_this_cycle == 1, "a motion is never resent or resumed"
            if isinstance(e, HomeMove):
                assert (isinstance(inp, WeldDoneCmd) and before == State.AwaitingWeld) or (
                    isinstance(inp, ResetCmd) and before == State.Fault and m.robot_link)
            if isinstance(e, CycleStarted):
                assert before == State.Calibrated and m.ready is False
                assert m.recording_ok or not required, "no cycle starts unrecorded"
                moves_this_cycle, corrections, faulted_since_start = 0, 0, False
            if isinstance(e, Transitioned) and e.dest == State.Verifying:
                assert closed_loop and before == State.Moving
        if any(isinstance(e, FaultRaised) for e in eff):
            assert isinstance(eff[0], Stop)
            faulted_since_start = True
        # the status block is consistent with the state
        assert (m.state == State.Fault) == (m.fault_code != FaultCode.NONE)
        assert bool(m.status & StatusBit.FAULT) == (m.state == State.Fault)
        assert bool(m.status & StatusBit.IN_POSITION) == (m.state == State.AwaitingWeld)
        assert bool(m.status & StatusBit.CALIBRATED) == m.calibrated
        if m.status & StatusBit.READY:
            assert m.state == State.Calibrated and m.safety.all_ok and m.home == Home.AT_HOME
            assert m.recording_ok or not required
        assert bool(m.status & StatusBit.RECORDING_OK) == m.recording_ok
        assert bool(m.status & StatusBit.ROBOT_LINK_OK) == m.robot_link
        assert bool(m.status & StatusBit.MOCAP_LINK_OK) == m.mocap_link
        if isinstance(inp, HealthChanged):
            assert m.state == before, "a health change alone never changes the state"
        if isinstance(inp, SafetyInput) and before in (State.Measuring, State.Moving, State.Reset):
            assert m.state == State.Fault or inp.safety.all_ok


# --- the recorder's health and the links (issue 11) -------------------------------------

FAILED = HealthChanged(recording_ok=False, robot_link=True, mocap_link=True,
                       recording_reason="OSError: [Errno 28] No space left on device")
HEALTHY = HealthChanged(recording_ok=True, robot_link=True, mocap_link=True)


def test_a_required_recording_that_cannot_be_written_refuses_start() -> None:
    m = at_home()
    assert m.handle(FAILED) == [] and m.state == State.Calibrated
    assert m.status == StatusBit.CALIBRATED | StatusBit.ROBOT_LINK_OK | StatusBit.MOCAP_LINK_OK
    eff = m.handle(StartCmd(RECIPE))
    assert m.state == State.Fault and m.fault_code == FaultCode.RECORDING_FAILED
    assert "No space left" in m.fault_reason
    assert not any(isinstance(e, CycleStarted | Measure) for e in eff)
    m.handle(ResetCmd())  # the robot goes home; READY stays 0 until the recorder writes
    m.handle(HomeDone())
    assert m.state == State.Calibrated and not m.ready
    m.handle(HEALTHY)
    assert m.ready and m.status == StatusBit.READY | StatusBit.CALIBRATED | LINKS


def test_a_recording_not_required_only_shows_on_its_bit() -> None:
    m = at_home()
    m.recording_required = False
    m.handle(FAILED)
    assert m.ready and m.status == (StatusBit.READY | StatusBit.CALIBRATED
                                    | StatusBit.ROBOT_LINK_OK | StatusBit.MOCAP_LINK_OK)
    assert m.handle(StartCmd(RECIPE))[0] == CycleStarted(1, RECIPE)


@pytest.mark.parametrize("state", [State.Measuring, State.Moving, State.AwaitingWeld,
                                   State.Reset])
def test_a_recorder_failure_during_a_cycle_does_not_stop_it(state: State) -> None:
    m = machine_in(state)
    assert m.handle(FAILED) == [] and m.state == state and m.fault_code == FaultCode.NONE
    for inp in [Measured(OAT), MotionDone(), WeldDoneCmd(), HomeDone()][
            [State.Measuring, State.Moving, State.AwaitingWeld, State.Reset].index(state):]:
        m.handle(inp)
    assert m.state == State.Calibrated and m.cycle_count == 1, "the cycle ran to its end"
    m.handle(StartCmd(RECIPE))
    assert m.state == State.Fault and m.fault_code == FaultCode.RECORDING_FAILED


def test_reset_while_the_robot_link_is_down_is_ignored() -> None:
    m = machine_in(State.Fault)
    m.handle(HealthChanged(recording_ok=True, robot_link=False, mocap_link=True))
    assert not m.status & StatusBit.ROBOT_LINK_OK
    eff = m.handle(ResetCmd())
    assert m.state == State.Fault and m.fault_code == FaultCode.MOCAP_LOST
    why = "acknowledged and ignored: the fault stays until the robot link is back"
    assert eff == [Ignored("reset", State.Fault, why)]
    m.handle(HEALTHY)
    assert kinds(m.handle(ResetCmd())) == [HomeMove, Transitioned] and m.state == State.Reset


# --- Verifying (state 6): a cell with tool markers --------------------------------------


def verifying() -> CellMachine:
    m = machine_in(State.Verifying)
    assert m.closed_loop and m.corrections == 0
    return m


def test_an_open_loop_cell_never_verifies() -> None:
    m = machine_in(State.AwaitingWeld)
    assert not m.closed_loop and m.state == State.AwaitingWeld


def test_motion_done_verifies_then_in_position() -> None:
    m = at_home()
    m.closed_loop = True
    m.handle(StartCmd(RECIPE))
    m.handle(Measured(OAT))
    eff = m.handle(MotionDone())
    assert m.state == State.Verifying and Verify(RECIPE, OAT, 0) in eff
    assert m.status & StatusBit.BUSY and not m.status & StatusBit.IN_POSITION
    eff = m.handle(Verified(0.2, 0.05))
    assert m.state == State.AwaitingWeld and m.status & StatusBit.IN_POSITION
    assert not any(isinstance(e, Move | HomeMove) for e in eff)


def test_a_correction_is_a_corrective_move_in_state_6_then_verified_again() -> None:
    m = verifying()
    corrected = Oat(10.5, -5.0, -100.0, 1.0, 2.0, 3.1)
    eff = m.handle(CorrectionNeeded(corrected, 1.2, 0.3))
    assert eff == [Move(corrected, corrective=True)] and m.state == State.Verifying
    assert m.corrections == 1 and m.target == corrected
    assert m.handle(MotionDone()) == [Verify(RECIPE, corrected, 1)]
    m.handle(CorrectionNeeded(OAT, 0.8, 0.1))
    m.handle(MotionDone())
    assert m.corrections == 2
    # no correction left: POSITION_NOT_REACHED, STOP first, nothing moves, no weld
    eff = m.handle(CorrectionNeeded(corrected, 0.7, 0.1))
    assert isinstance(eff[0], Stop) and m.state == State.Fault
    assert m.fault_code == FaultCode.POSITION_NOT_REACHED
    assert not any(isinstance(e, Move) for e in eff)
    ended = next(e for e in eff if isinstance(e, CycleEnded))
    assert ended.fault == FaultCode.POSITION_NOT_REACHED


def test_a_correction_waits_for_no_safety_bit() -> None:
    m = verifying()
    m.safety = Safety(True, False, True)
    eff = m.handle(CorrectionNeeded(OAT, 1.0, 0.1))
    assert m.state == State.Fault and m.fault_code == FaultCode.GUARD_OPEN
    assert not any(isinstance(e, Move) for e in eff)


@pytest.mark.parametrize("bits", [Safety(False, True, True), Safety(True, False, True),
                                  Safety(True, True, False)])
def test_verifying_keeps_every_safety_rule_of_moving(bits: Safety) -> None:
    m = verifying()
    eff = m.handle(SafetyInput(bits))
    assert m.state == State.Fault and isinstance(eff[0], Stop) and eff[1] == Cancel()


@pytest.mark.parametrize("inp", [StartCmd(RECIPE), WeldDoneCmd(), ResetCmd(), CalibrateCmd(),
                                 Measured(OAT), HomeDone(), CalibrationDone(),
                                 HomeChecked(True, "x")])
def test_commands_and_stale_answers_are_ignored_in_verifying(inp: states.Input) -> None:
    m = verifying()
    eff = m.handle(inp)
    assert m.state == State.Verifying and kinds(eff) == [Ignored]


def test_a_confirmed_drift_drops_the_calibration_until_calibrate() -> None:
    m = at_home()
    m.closed_loop = True
    m.handle(StartCmd(RECIPE))
    eff = m.handle(FaultInput(FaultCode.CALIBRATION_DRIFT, "drift"))
    assert isinstance(eff[0], Stop) and not any(isinstance(e, Move) for e in eff)
    assert m.state == State.Fault and not m.calibrated
    assert not m.status & (StatusBit.CALIBRATED | StatusBit.READY)
    eff = m.handle(ResetCmd())  # clears the fault, not the drift
    assert HomeMove(check_drift=False) in eff
    m.handle(HomeDone())
    assert m.state == State.Idle and not m.ready and not m.status & StatusBit.CALIBRATED
    assert kinds(m.handle(StartCmd(RECIPE)))[:2] == [Stop, Cancel]  # NOT_CALIBRATED
    assert m.fault_code == FaultCode.NOT_CALIBRATED


def test_resets_home_checks_the_drift_in_a_closed_loop_cell() -> None:
    m = machine_in(State.Fault)
    m.closed_loop = True
    assert HomeMove(check_drift=True) in m.handle(ResetCmd())
    m = machine_in(State.Fault)
    assert HomeMove(check_drift=False) in m.handle(ResetCmd())
