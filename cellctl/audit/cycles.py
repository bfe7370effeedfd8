"""Cycles out of the message stream: everything recorded under one cycle id, together.

Messages are decoded to their topic's type (cellctl.record.payloads) and carry their
cycle id; a production cycle ends with its summary
(`/cell/cycle`), a calibration with its result (`/calibration`, event "result").
A cycle is handed out once it has ended and the next one has begun, or the input
ends, so late robot lines of a cycle still land in it, and memory stays bounded
by the cycles in progress whatever the size of the recording.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, ClassVar

from cellctl.config import CellConfig, ConfigError
from cellctl.record import payloads, schemas
from cellctl.record.metadata import FORMAT_VERSION, RunMetadata
from cellctl.record.payloads import (
    CalibrationEvent,
    ClosedLoopCheck,
    CycleSummary,
    Fault,
    FaultInfo,
    Motion,
    Solution,
)
from cellctl.record.reader import RecordedMessage
from cellctl.transform import FloatArray

#: a recorded frame, (N, 3) mm; a null (non-finite) coordinate is NaN
Frame = FloatArray


class FileContext:
    """A file's run metadata, and the config rebuilt from it (once per distinct config)."""

    _configs: ClassVar[dict[tuple[str, str, str], CellConfig | str]] = {}

    def __init__(self, path: Path, metadata: RunMetadata | None, problem: str = "",
                 recovered: str = "") -> None:
        self.path = path
        #: the file is a `cellctl recover` copy: its damage record in words, else ''
        self.recovered = recovered
        self.metadata = metadata
        self.problem = problem or ("" if metadata else "the file has no run metadata")
        #: the recording format its messages are decoded as (today's without metadata)
        self.format_version = metadata.format_version if metadata else FORMAT_VERSION

    def config(self) -> CellConfig:
        """The recorded config; raises ConfigError when it cannot be rebuilt."""
        if self.metadata is None:
            raise ConfigError(self.path, [self.problem])
        m = self.metadata
        key = (m.config_sha256, m.recipes_sha256, m.config_text)
        if key not in self._configs:
            try:
                self._configs[key] = m.config()
            except ConfigError as err:
                self._configs[key] = str(err)
        found = self._configs[key]
        if isinstance(found, str):
            raise ConfigError(self.path, [found])
        return found


@dataclass(slots=True)
class CycleRecord:
    """Everything recorded for one cycle id."""

    cycle_id: str
    context: FileContext
    first_ns: int
    #: the calibration in force when the cycle began (metadata or the last "active" event)
    active_calibration: dict[str, Any] | None
    measure: list[Frame] = field(default_factory=list)
    calibration_frames: list[Frame] = field(default_factory=list)
    solution: Solution | None = None  #: the /solver/solution message
    calibration_result: CalibrationEvent | None = None  #: the /calibration "result" message
    motions: list[Motion] = field(default_factory=list)
    tx: list[str] = field(default_factory=list)
    rx: list[str] = field(default_factory=list)
    faults: list[Fault] = field(default_factory=list)
    summary: CycleSummary | None = None
    #: a closed-loop cell: the verification windows' frames (one after the other, each
    #: `verify.frames` long) and the second looks at home, with the verdicts recorded
    verify_frames: list[Frame] = field(default_factory=list)
    drift_frames: list[Frame] = field(default_factory=list)
    verifications: list[ClosedLoopCheck] = field(default_factory=list)
    drifts: list[ClosedLoopCheck] = field(default_factory=list)

    @property
    def is_calibration(self) -> bool:
        return not self.measure and (self.calibration_result is not None
                                     or bool(self.calibration_frames))

    @property
    def ended(self) -> bool:
        return self.summary is not None or self.calibration_result is not None

    @property
    def started(self) -> float:
        """Start as epoch seconds: the summary's, else the first message's."""
        value = self.summary.get("started") if self.summary is not None else None
        if isinstance(value, int | float):
            return float(value)
        if isinstance(value, str):
            try:
                return datetime.fromisoformat(value).timestamp()
            except ValueError:
                pass
        return self.first_ns / 1e9

    @property
    def valve_code(self) -> int | None:
        code = self.summary.get("valve_code") if self.summary is not None else None
        if code is None and self.solution is not None:
            code = self.solution["valve_code"]
        return code

    @property
    def fault(self) -> FaultInfo | None:
        found = self.summary.get("fault") if self.summary is not None else None
        if found is not None:
            return found
        if self.faults:
            first = self.faults[0]
            return {"code": first["code"], "name": first["name"], "reason": first["reason"]}
        error = self.calibration_result["error"] if self.calibration_result else None
        if error:
            name, _, reason = error.partition(": ")
            return {"name": name, "reason": reason}
        return None

    @property
    def fault_code(self) -> int | None:
        fault = self.fault
        return fault.get("code") if fault else None

    @property
    def fault_name(self) -> str | None:
        fault = self.fault
        return fault.get("name") if fault else None

    @property
    def solved(self) -> dict[str, Any]:
        """The solver's output recorded (CycleSolution.to_dict()); {} without a solution."""
        return self.solution["solution"] if self.solution is not None else {}

    @property
    def casting(self) -> dict[str, Any]:
        """The casting measured, as recorded (Measurement.to_dict(): its pose T_C_V and the
        fit); {} without a solution."""
        return self.solution["solution"]["casting"] if self.solution is not None else {}

    @property
    def result(self) -> str:
        if self.summary is not None:
            return self.summary["result"]
        if self.calibration_result is not None:
            return "fault" if self.calibration_result["error"] else "ok"
        return "incomplete"

    def move(self) -> Motion | None:
        """The MOVE sent (the first: a cycle never resumes a motion)."""
        return next((m for m in self.motions if m["kind"] == "move"), None)


class Assembler:
    """Feed messages in file order (file after file); get the cycles as they complete."""

    def __init__(self) -> None:
        self.open: dict[str, CycleRecord] = {}
        self.done: set[str] = set()
        self.late = 0  #: messages for a cycle already handed out
        self.reused: list[str] = []  #: cycle ids that two cycles carried (renamed id#2...)
        self.continued: set[str] = set()  #: ids whose first message was not their START
        self.active_calibration: dict[str, Any] | None = None
        self.context: FileContext | None = None
        self._shared: list[Any] = []  #: recent distinct recipes and calibrations
        self._codecs = _CODECS

    def start_file(self, context: FileContext) -> None:
        self.context = context
        self._codecs = _codecs(context.format_version)
        if context.metadata is not None and context.metadata.calibration is not None:
            self.active_calibration = context.metadata.calibration

    def feed(self, msg: RecordedMessage) -> Sequence[CycleRecord]:
        """Add one message; returns the cycles it completes (mostly none).

        Raises ValueError on a message that does not decode to its topic's type.
        """
        assert self.context is not None, "start_file first"
        topic = msg.topic
        codec = self._codecs.get(topic)
        if codec is None:
            return _NONE
        d = codec.decode(msg.data)
        if topic == schemas.TRANSITION:
            if d["trigger"] != "start":
                return _NONE  # only a cycle's START transition matters here
        elif topic == schemas.ROBOT_LINES:
            if d["line"].startswith(_KEEPALIVE):
                return _NONE
        elif topic == schemas.SOLUTION:
            d["recipe"] = self._share(d["recipe"])
            d["calibration"] = self._share(d["calibration"])
        elif topic == schemas.CALIBRATION and d["event"] == "active":
            self.active_calibration = d["calibration"]
        cycle_id = d.get("cycle_id")
        if cycle_id is None:
            return _NONE
        begins = topic == schemas.TRANSITION  # a START (the only transitions let through)
        cycle = self.open.get(cycle_id)
        ended: Sequence[CycleRecord] = _NONE
        if cycle is None or (begins and cycle.ended):
            if cycle is None and cycle_id in self.done and not begins:
                self.late += 1
                return _NONE
            ended = self._ended()
            name, n = cycle_id, 1
            while name in self.done:  # the id came back for a new cycle: keep them apart
                n += 1
                name = f"{cycle_id}#{n}"
            if n > 1:
                self.reused.append(cycle_id)
            if not begins:
                self.continued.add(cycle_id)
            cycle = self.open[cycle_id] = CycleRecord(
                name, self.context, msg.log_time, self.active_calibration)
        _add(cycle, topic, d)
        return ended

    def _share(self, value: Any) -> Any:
        """An equal value seen before, else `value`: every solution repeats its recipe and
        calibration, and one object for each keeps memory (and the garbage collector's work)
        proportional to the distinct ones rather than to the cycles waiting for verification."""
        for seen in self._shared:
            if seen == value:
                return seen
        self._shared = [value, *self._shared[: _SHARED - 1]]
        return value

    def _ended(self) -> list[CycleRecord]:
        out = []
        for cycle_id in [c for c, rec in self.open.items() if rec.ended]:
            record = self.open.pop(cycle_id)
            self.done.update((cycle_id, record.cycle_id))
            out.append(record)
        return out

    def finish(self) -> list[CycleRecord]:
        """The input ended: every cycle still open, ended or not."""
        out = list(self.open.values())
        self.done.update(self.open)
        self.open.clear()
        return out


_NONE: tuple[CycleRecord, ...] = ()
_SHARED = 32
#: the audit's topics, decoded; the others are skipped
_CODECS: dict[str, payloads.Codec[Any]] = {c.topic: c for c in (
    payloads.MOCAP, payloads.SOLUTION, payloads.CALIBRATION, payloads.ROBOT_LINES,
    payloads.ROBOT_MOTION, payloads.FAULT, payloads.CYCLE, payloads.TRANSITION,
    payloads.VERIFICATION, payloads.DRIFT)}
#: the topics the assembler reads: a reader can skip the others unread
TOPICS = frozenset(_CODECS)


def _codecs(version: int) -> dict[str, payloads.Codec[Any]]:
    """The audit's codecs for a file of that format version (older shapes brought up)."""
    every = payloads.codecs_for(version)
    return {topic: every[topic] for topic in TOPICS}


#: link keep-alive lines: not part of what a cycle did
_KEEPALIVE = ("PING", "PONG")


_WINDOWS = {"measure": lambda c: c.measure, "calibration": lambda c: c.calibration_frames,
            "verify": lambda c: c.verify_frames, "drift": lambda c: c.drift_frames}


def _add(cycle: CycleRecord, topic: str, d: Any) -> None:
    """Put a decoded message (of `topic`'s type) where its cycle keeps it."""
    if topic == schemas.MOCAP:
        _WINDOWS[d["window"]](cycle).append(d["markers"])
    elif topic == schemas.VERIFICATION:
        cycle.verifications.append(d)
    elif topic == schemas.DRIFT:
        cycle.drifts.append(d)
    elif topic == schemas.SOLUTION:
        cycle.solution = d
    elif topic == schemas.ROBOT_MOTION:
        cycle.motions.append(d)
    elif topic == schemas.ROBOT_LINES:
        (cycle.tx if d["direction"] == "tx" else cycle.rx).append(d["line"])
    elif topic == schemas.FAULT:
        cycle.faults.append(d)
    elif topic == schemas.CYCLE:
        cycle.summary = d
    elif topic == schemas.CALIBRATION and d["event"] == "result":
        cycle.calibration_result = d
