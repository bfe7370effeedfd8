"""The cycle journal: the runs (cycles and calibrations), their ids, and every call to the
recorder.

It holds the id of the run in progress, so no caller passes one by hand: whatever is
recorded while a run is open carries its id, and so does every log line (a structlog
processor). A run opens on the machine's word (`CycleStarted`, `Calibrate`) and is told
when it ends (`CycleEnded`; the calibration activity is over); it then closes at
`settle()`, which the core calls once the input that ended it has had all its effects:
the run's last transition and its fault are part of it, and the flush (fsync) covers them.
What it records it also counts in the metrics (cellctl.metrics): cycles by result and
residual, faults, the state, PLC losses, the calibration in use.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, MutableMapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import structlog

from cellctl.config import CellConfig
from cellctl.contract import State
from cellctl.faults import FaultCode
from cellctl.io.mocap import MarkerFrame
from cellctl.io.plc_modbus import CommandEdge, PlcEvent, PlcLost, SafetyChanged, StatusBlock
from cellctl.logs import add_processor
from cellctl.metrics import Metrics
from cellctl.record import Recorder, RecorderHealth
from cellctl.record.payloads import Window
from cellctl.transform import Oat

log = structlog.get_logger()

#: cycle phases, as the summary names them
PHASES = {State.Measuring: "measure", State.Moving: "move", State.Verifying: "verify",
          State.AwaitingWeld: "weld", State.Reset: "home"}
#: the cycle and calibration numbers, next to the calibration in the state dir
SEQUENCE_FILE = "sequence.json"

RunKind = Literal["cycle", "calibration"]
Result = Literal["ok", "fault", "aborted"]


def stamp(t: float | None = None) -> str:
    """Wall-clock time as the ids and summaries write it: yyyymmddThhmmss (UTC)."""
    return datetime.fromtimestamp(time.time() if t is None else t, UTC).strftime("%Y%m%dT%H%M%S")


@dataclass(frozen=True)
class RunId:
    """The id of a cycle or a calibration; `str()` is the id as recorded and logged
    (`<stamp>-<n>`, a calibration's with a `-calibration` suffix)."""

    kind: RunKind
    number: int
    stamp: str

    def __str__(self) -> str:
        suffix = "-calibration" if self.kind == "calibration" else ""
        return f"{self.stamp}-{self.number}{suffix}"


class IdSequence:
    """Cycle and calibration numbers that only go up, kept in `<state_dir>/sequence.json`.

    With the UTC second of the start they make the ids, unique even when a faulted cycle
    is followed by another within the same second (the cycle count does not advance on a
    fault), and across restarts. The file is replaced at every new number, atomically but
    without fsync: after a power cut the restart is seconds later, so the stamp keeps the
    ids apart. A missing, damaged or unwritable file is logged and never stops the cell.
    """

    KINDS: tuple[RunKind, ...] = ("cycle", "calibration")

    def __init__(self, path: Path) -> None:
        self.path = path
        self.last: dict[str, int] = dict.fromkeys(self.KINDS, 0)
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

    def next(self, kind: RunKind) -> int:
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

    def new_id(self, kind: RunKind) -> RunId:
        return RunId(kind, self.next(kind), stamp())


@dataclass
class OpenCycle:
    """What the cycle in progress did, for its summary (the recorder, the demo, the logs)."""

    run: RunId
    number: int
    valve_code: int
    started: float = field(default_factory=time.time)
    t0: float = field(default_factory=time.monotonic)
    phases: dict[str, float] = field(default_factory=dict)
    phase: str | None = None
    phase_t: float = 0.0
    motion: Oat | None = None
    solution: dict[str, Any] | None = None
    #: a closed-loop cell: the last verification's plate error, corrections, the drift
    closed_loop: dict[str, Any] | None = None
    result: Result | None = None
    fault: dict[str, Any] | None = None
    ended: float | None = None
    duration: float | None = None

    @property
    def cycle_id(self) -> str:
        return str(self.run)

    def enter(self, phase: str | None, now: float) -> None:
        if self.phase is not None:
            self.phases[self.phase] = self.phases.get(self.phase, 0.0) + now - self.phase_t
        self.phase, self.phase_t = phase, now

    def finish(self, result: Result, fault: dict[str, Any] | None) -> None:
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
            **({} if self.closed_loop is None else {"closed_loop": self.closed_loop}),
            "duration_s": None if self.duration is None else round(self.duration, 4),
        }


class CycleJournal:
    """The runs and the one door to the recorder (no other part of the runtime calls it)."""

    def __init__(self, recorder: Recorder, ids: IdSequence,
                 metrics: Metrics | None = None) -> None:
        self.recorder = recorder
        self.metrics = Metrics() if metrics is None else metrics
        self._ids = ids
        #: the run in progress (a cycle or a calibration), None between runs
        self.run: RunId | None = None
        #: the cycle in progress, for its summary; None between cycles and in a calibration
        self.cycle: OpenCycle | None = None
        #: the current input ended the run (it closes at `settle`), and a cycle's outcome
        self._ended = False
        self._outcome: tuple[Result, dict[str, Any] | None] = ("ok", None)
        self._untap: list[Callable[[], None]] = []
        #: the frames of the window being collected: recorded when it closes, or when its run
        #: ends first (a fault cancelled it), so that an aborted window keeps its frames
        self._window: tuple[Window, list[MarkerFrame]] | None = None
        #: the first fault of the run in progress; a calibration's result is recorded; why
        #: a run was aborted without a fault (shutdown)
        self._run_fault: tuple[FaultCode, str] | None = None
        self._result_recorded = False
        self._aborted = ""
        #: the recorder's health when the cycle in progress began
        self._health_at_begin: RecorderHealth | None = None
        #: cycles the recorder could not write since the last cycle summary it could
        self.unrecorded = 0

    # --- the recording ---------------------------------------------------------------------

    def open(self) -> None:
        """Open the recording (OSError on a log dir that cannot be written); from now on
        every log line carries the run id (also from drivers' own tasks) and lands in /log."""
        self.recorder.start()
        self._untap = [add_processor(self._add_run_id),
                       add_processor(self.recorder.structlog_processor)]

    def close(self) -> None:
        """Stop tapping the logs, finish the file (blocks: run it in a thread)."""
        for untap in self._untap:
            untap()
        self._untap = []
        self.recorder.close()

    @property
    def path(self) -> Path | None:
        return self.recorder.path

    @property
    def recording_health(self) -> RecorderHealth:
        """The recorder's health as its writer thread last set it (no I/O)."""
        return self.recorder.health

    @property
    def run_id(self) -> str | None:
        return None if self.run is None else str(self.run)

    def _add_run_id(self, logger: Any, method: str,
                    event_dict: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
        """structlog processor: the current run id on every line, from any task or thread
        (context variables would miss the drivers' tasks, created before the run)."""
        run = self.run
        if run is not None:
            event_dict.setdefault("cycle_id", str(run))
        return event_dict

    # --- runs ------------------------------------------------------------------------------

    def begin_cycle(self, number: int, valve_code: int) -> None:
        self._health_at_begin = self.recorder.health
        self.cycle = OpenCycle(self._begin_run("cycle"), number, valve_code)
        self.cycle.enter(PHASES[State.Measuring], time.monotonic())
        log.info("cycle_started", valve_code=valve_code, number=number)

    def end_cycle(self, result: Result, fault: dict[str, Any] | None = None) -> None:
        """The cycle ends with the current input: it closes at `settle()`."""
        if self.cycle is not None:
            self._ended, self._outcome = True, (result, fault)

    def begin_calibration(self) -> None:
        self._begin_run("calibration")

    def _begin_run(self, kind: RunKind) -> RunId:
        self.run = self._ids.new_id(kind)
        self._run_fault, self._result_recorded, self._aborted = None, False, ""
        return self.run

    def end_calibration(self) -> None:
        """The calibration activity is over (answered or cancelled): closes at `settle()`."""
        if self.run is not None and self.run.kind == "calibration":
            self._ended = True

    def abort(self, reason: str) -> None:
        """Close whatever run is open now (cellctl shuts down)."""
        self._aborted = reason
        if self.cycle is not None:
            self.end_cycle("aborted", {"reason": reason})
        else:
            self.end_calibration()
        self.settle()

    def settle(self) -> None:
        """Close the run that the last input ended: summary, end of cycle (chunk and fsync)."""
        if not self._ended or self.run is None:
            return
        self._ended = False
        self.close_window()
        run, cycle, self.cycle = self.run, self.cycle, None
        if cycle is not None:
            result, fault = self._outcome
            cycle.finish(result, fault)
            summary = cycle.summary()
            log.info("cycle_ended", result=result, duration_s=round(cycle.duration or 0.0, 3),
                     phases=summary["phases"], fault=fault)
            self._count_unrecorded(summary)
            self.recorder.cycle_summary(summary)
            self.metrics.cycle_ended(result, residual_mm=None if cycle.solution is None
                                     else cycle.solution["casting"]["rms_mm"],
                                     error_mm=(cycle.closed_loop or {}).get("achieved_mm"))
        elif not self._result_recorded:  # cut short (a fault, a shutdown): its end, its kind
            cut = self._run_fault
            self.recorder.calibration_result(
                str(run), None, f"aborted: {self._aborted}" if cut is None
                else f"{cut[0].name}: {cut[1]}")
        self.recorder.end_cycle(str(run))  # last: the flush (and fsync) covers the run
        self.run = None

    def _count_unrecorded(self, summary: dict[str, Any]) -> None:
        """A cycle the recorder could not write (failed at its start, its end or between)
        is counted in the log; the next cycle it can write carries the count in its summary."""
        begin, now = self._health_at_begin, self.recorder.health
        lost = not now.writing or (begin is not None and (
            not begin.writing or begin.failures != now.failures))
        if lost:
            self.unrecorded += 1
            log.warning("cycle_not_recorded", unrecorded_cycles=self.unrecorded,
                        recording=now.reason)
        elif self.unrecorded:
            summary["unrecorded_cycles"] = self.unrecorded
            log.warning("recording_caught_up", unrecorded_cycles=self.unrecorded)
            self.unrecorded = 0

    # --- what happens, recorded under the run's id ------------------------------------------

    def transition(self, source: State, dest: State, trigger: str) -> None:
        log.info("transition", source=source.name, dest=dest.name, trigger=trigger)
        self.recorder.transition(self.run_id, source.name, dest.name, trigger)
        self.metrics.set_state(dest)
        if self.cycle is not None:
            self.cycle.enter(PHASES.get(dest), time.monotonic())

    def fault(self, code: FaultCode, reason: str, state: State, latched: bool) -> None:
        log.error("fault", code=int(code), fault=code.name, reason=reason, state=state.name,
                  latched=latched)
        if self.run is not None and self._run_fault is None:
            self._run_fault = (code, reason)
        self.recorder.fault(self.run_id, int(code), code.name, reason, state.name)
        self.metrics.fault(code)

    def plc_in(self, event: PlcEvent) -> None:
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
            self.metrics.plc_lost()
        else:
            values = {"link": "restored"}
        self.recorder.plc("in", values)

    def plc_out(self, block: StatusBlock) -> None:
        self.recorder.plc("out", {
            "state": block.state, "status": block.status, "fault_code": block.fault_code,
            "cycle_count": block.cycle_count,
            "last_motion": None if block.last_motion is None else list(block.last_motion),
            **({} if block.loop is None else {"loop": dataclasses.asdict(block.loop)})})

    def robot_line(self, direction: Literal["tx", "rx"], line: str) -> None:
        self.recorder.robot_line(self.run_id, direction, line)
        if direction == "tx" and line.startswith("STOP "):
            try:
                seq = int(line.split()[1])
            except (ValueError, IndexError):
                return
            self.recorder.motion(self.run_id, "stop", None, seq)

    def motion(self, kind: Literal["move", "home"], oat: Oat | None, seq: int) -> None:
        if kind == "move" and self.cycle is not None:
            self.cycle.motion = oat
        self.recorder.motion(self.run_id, kind, oat, seq)

    @property
    def window_open(self) -> bool:
        """A window collects frames now."""
        return self._window is not None

    def open_window(self, window: Window) -> list[MarkerFrame]:
        """The list a collection of frames fills; its frames are recorded at `close_window`,
        or when the run ends before (the collecting task cancelled by a fault)."""
        frames: list[MarkerFrame] = []
        self._window = (window, frames)
        return frames

    def close_window(self, frames: list[MarkerFrame] | None = None) -> None:
        """Record the open window's frames, once (`frames`: only if that one is still open;
        a cancelled task's late close finds it recorded already)."""
        if self._window is None or (frames is not None and self._window[1] is not frames):
            return
        (window, taken), self._window = self._window, None
        self.mocap_frames(window, taken)

    def mocap_frames(self, window: Window, frames: Sequence[MarkerFrame]) -> None:
        for f in frames:
            self.recorder.mocap_frame(self.run_id, window, f.frame, f.t_source, f.t_receive,
                                      f.markers)

    def solution(self, valve_code: int, recipe: dict[str, Any], solution: dict[str, Any],
                 calibration: dict[str, Any], *, taken: bool) -> None:
        """A solved cycle; `taken` False: refused (out of limits), recorded all the same."""
        self.recorder.solution(self.run_id, valve_code, recipe, solution, calibration)
        if taken and self.cycle is not None:
            self.cycle.solution = solution

    def drift(self, check: dict[str, Any]) -> None:
        """A drift check at home (closed loop): on /closed_loop/drift and in the cycle."""
        self.recorder.closed_loop(self.run_id, "drift", check)
        self._loop_figures(drift_mm=check["translation_mm"], drift_level=check["level"])
        self.metrics.drift(check["translation_mm"])

    def verification(self, result: dict[str, Any]) -> None:
        """A verification window's verdict: on /closed_loop/verification and in the cycle."""
        self.recorder.closed_loop(self.run_id, "verification", result)
        self._loop_figures(achieved_mm=result["position_mm"], achieved_deg=result["angle_deg"],
                           corrections=result["corrections"])

    def correction(self, correction: dict[str, Any]) -> None:
        """A corrective MOVE about to go through the motion gate: /closed_loop/correction."""
        self.recorder.closed_loop(self.run_id, "correction", correction)
        self._loop_figures(corrections=correction["number"])

    def _loop_figures(self, **figures: Any) -> None:
        if self.cycle is not None:
            self.cycle.closed_loop = (self.cycle.closed_loop or {}) | figures

    def calibration_result(self, result: dict[str, Any] | None, error: str | None) -> None:
        self._result_recorded = True
        self.recorder.calibration_result(self.run_id, result, error)

    def recipes_in_force(self, cfg: CellConfig, previous_sha256: str) -> None:
        """A reloaded recipe table is in force (between runs): logged, recorded on
        /cell/recipes, and in the metadata of the next recording file."""
        source = cfg.source
        csv = None if source is None or source.recipes_path is None else str(source.recipes_path)
        log.info("recipes_applied", recipes_sha256=cfg.recipes_sha256,
                 previous_sha256=previous_sha256, codes=sorted(cfg.recipes), source=csv)
        self.recorder.set_recipes(cfg.recipes_json(), cfg.recipes_sha256, previous_sha256, csv)

    def set_calibration(self, calibration: dict[str, Any]) -> None:
        """The calibration now in use (the recording's metadata follows it)."""
        self.recorder.set_calibration(calibration)
        self.calibration_in_use(calibration["created"])

    def calibration_in_use(self, created: str) -> None:
        """The metrics' calibration age: when the calibration in use was made (ISO 8601)."""
        self.metrics.calibrated(datetime.fromisoformat(created).timestamp())
