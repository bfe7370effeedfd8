"""What each cellctl topic's message holds, as a typed value with one encode and one decode.

The Recorder builds these from the runtime's calls and encodes them; the audit decodes
them; both sides go through a topic's `Codec`, so a field is named and typed in one
place. The JSON schemas in schemas.py describe the same shapes to other tools
(tests/test_payloads.py holds the two equal). The Foxglove topics (/tf, /markers, /log)
carry Foxglove's own shapes, built by foxglove.py, and cellctl never reads them back.

A decode checks every field a reader relies on, so the type it returns is true of the
data: a message that is not what its topic says raises ValueError naming the field.
A file of an older format version (cellctl.record.metadata.FORMAT_VERSIONS) is decoded
with `codecs_for(version)`: the same codecs, each first bringing an older shape to today's
(`_UPGRADES`), so readers only ever see the current types.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Generic, Literal, NotRequired, TypedDict, TypeVar

import numpy as np
import orjson

from cellctl.record import schemas
from cellctl.record.chain import ChainField
from cellctl.record.metadata import FORMAT_VERSION
from cellctl.transform import FloatArray, Oat

#: verify, drift: a closed-loop cell's verification window and second look at home
Window = Literal["calibration", "measure", "verify", "drift"]
ClosedLoopKind = Literal["drift", "verification", "correction"]
Direction = Literal["tx", "rx"]
MotionKind = Literal["move", "home", "stop"]
CycleResult = Literal["ok", "fault", "aborted"]
CalibrationEventKind = Literal["result", "active"]


#: a pose as the robot takes it, keys x y z o a t (mm, degrees; Kawasaki Z-Y-Z, see
#: transform.Oat). A plain dict, not a TypedDict: its readers go through the keys in order
#: (`for k in "xyzoat"`), which a TypedDict cannot type; the decode checks all six.
OatDict = dict[str, float]


class Transition(TypedDict):
    """/cell/transition: the state machine moved."""

    cycle_id: str | None
    source: str
    dest: str
    trigger: str


class PlcValues(TypedDict):
    """/plc/in, /plc/out: what crossed the PLC link; the keys depend on the event (a
    command edge, a safety change, the link lost, the status block written)."""

    values: dict[str, Any]


class MocapFrame(TypedDict):
    """/mocap/frames: one motion-capture frame of a window. `markers` is (N, 3) mm in {C};
    a non-finite coordinate is written as null and read back as NaN."""

    cycle_id: str | None
    window: Window
    frame: int
    t_source: float
    t_receive: float
    markers: FloatArray


class Solution(TypedDict):
    """/solver/solution: the solve of a cycle with everything it used. `recipe` is
    Recipe.model_dump(mode="json"), `solution` CycleSolution.to_dict(), `calibration`
    Calibration.to_dict(): each owned (and validated when read) by its own module. The
    decode checks the JSON type of each field of `solution` and of its `casting` (the
    casting's Measurement.to_dict(), held once), which the audit reads."""

    cycle_id: str | None
    valve_code: int
    recipe: dict[str, Any]
    solution: dict[str, Any]
    calibration: dict[str, Any]


class CalibrationEvent(TypedDict):
    """/calibration: "result", a calibration run ended (the calibration, or the error);
    "active", a calibration is now in force (it goes into the next file's metadata)."""

    cycle_id: str | None
    event: CalibrationEventKind
    calibration: dict[str, Any] | None
    error: str | None


class RobotLine(TypedDict):
    """/robot/lines: one line of the robot protocol, as on the wire."""

    cycle_id: str | None
    direction: Direction
    line: str


class RobotLink(TypedDict):
    """/robot/link: the robot link's keep-alive over a period, instead of every PING and PONG
    line (unless `recording.every_robot_line`): log times in ns, the round trip in s."""

    since_ns: int
    until_ns: int
    pings: int
    pongs: int
    worst_round_trip_s: float | None


class Motion(TypedDict):
    """/robot/motion: a motion sent (`oat` for a move, null for home and stop)."""

    cycle_id: str | None
    kind: MotionKind
    oat: OatDict | None
    seq: int


class Fault(TypedDict):
    """/cell/fault: a fault raised, with the contract's code."""

    cycle_id: str | None
    code: int
    name: str
    reason: str
    state: str


class FaultInfo(TypedDict):
    """The fault that ended a cycle (in its summary; a Fault message is one too). A cycle
    aborted by a shutdown has only a reason; a calibration's error a name and a reason."""

    code: NotRequired[int]
    name: NotRequired[str]
    reason: str


class CycleSummary(TypedDict):
    """/cell/cycle: what a cycle did, written when it ends. `started` and `ended` are
    epoch seconds or ISO 8601 times."""

    cycle_id: str
    result: CycleResult
    valve_code: NotRequired[int | None]
    started: NotRequired[float | str | None]
    ended: NotRequired[float | str | None]
    phases: NotRequired[dict[str, float]]
    fault: NotRequired[FaultInfo | None]
    motion: NotRequired[OatDict | None]
    duration_s: NotRequired[float | None]
    unrecorded_cycles: NotRequired[int]
    chain: NotRequired[ChainField]  #: the hash chain link it seals (cellctl.record.chain)
    #: a cell with tool markers: achieved_mm, achieved_deg, corrections, drift_mm, ...
    closed_loop: NotRequired[dict[str, Any]]


class ClosedLoopCheck(TypedDict):
    """/closed_loop/drift, /closed_loop/verification, /closed_loop/correction (a cell with
    tool markers): `check` is closed_loop.drift_dict(...), Verification.to_dict() or the
    correction, each with the fields docs/audits.md lists (the runtime adds look, frames,
    commanded, corrections, tolerances and `within`)."""

    cycle_id: str | None
    check: dict[str, Any]


class RecipeTable(TypedDict):
    """/cell/recipes: a reloaded recipe table put in force (between runs: no cycle id)."""

    cycle_id: str | None
    recipes_sha256: str
    previous_sha256: str
    source: str | None
    recipes_json: str


T = TypeVar("T", bound=Mapping[str, Any])


@dataclass(frozen=True)
class Codec(Generic[T]):
    """A topic's message type, its one encode and its one decode."""

    topic: str
    check: Callable[[dict[str, Any]], T]  #: the decoded object as T, or ValueError

    def encode(self, message: T) -> bytes:
        return encode(message)

    def decode(self, data: bytes) -> T:
        """The message; ValueError when it is not JSON or not this topic's shape."""
        try:  # `loads`, inlined: this runs for every message a replay reads
            d = orjson.loads(data)
        except orjson.JSONDecodeError:
            d = json.loads(data)
        if type(d) is not dict:
            raise ValueError("not a JSON object")
        return self.check(d)


# -- JSON both ways ------------------------------------------------------------------------


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    if isinstance(obj, tuple):  # a NamedTuple (orjson hands them here): an array, as in json
        return list(obj)
    if hasattr(obj, "_asdict"):
        return obj._asdict()
    if isinstance(obj, set | frozenset):
        return sorted(obj, key=str)
    return str(obj)


def _finite(obj: Any) -> Any:
    """`obj` with every NaN/inf replaced by null: JSON has no NaN (marker dropouts do)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray | np.generic):
        return _finite(obj.tolist())
    return obj


#: numpy arrays natively; dataclasses and datetimes to `_json_default`, as json does
_ORJSON_OPTIONS = (orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS
                   | orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_DATETIME)


def encode(payload: Any) -> bytes:
    """Compact JSON; non-finite numbers become null (orjson does that itself, numpy arrays
    included). What orjson refuses (integers beyond 64 bits...) goes through the stdlib."""
    try:
        return orjson.dumps(payload, default=_json_default, option=_ORJSON_OPTIONS)
    except TypeError:
        pass
    try:
        text = json.dumps(payload, allow_nan=False, default=_json_default, separators=(",", ":"))
    except ValueError:
        text = json.dumps(_finite(payload), allow_nan=False, default=_json_default,
                          separators=(",", ":"))
    return text.encode()


def loads(data: bytes) -> Any:
    """A JSON message decoded by orjson (several times the stdlib's speed on floats); what
    orjson refuses but the stdlib takes (NaN and Infinity literals, which other tools may
    write) goes to the stdlib. ValueError when it is not JSON."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


# -- conversions the writer and the reader share -------------------------------------------


def oat_dict(oat: Oat | Sequence[float] | Mapping[str, float] | None) -> OatDict | None:
    """A pose (an Oat, six numbers x..t, or a mapping of them) as recorded."""
    if oat is None:
        return None
    if isinstance(oat, Mapping):
        values = [float(oat[k]) for k in "xyzoat"]
    else:
        values = [float(v) for v in oat]
        if len(values) != 6:
            raise ValueError(f"a pose has 6 numbers x y z o a t, not {len(values)}")
    return dict(zip("xyzoat", values, strict=True))


def frame_array(markers: Any) -> FloatArray:
    """A recorded `markers` list as (N, 3), null coordinates as NaN; ValueError when it
    is not a list of [x, y, z]."""
    frame = np.array(markers, dtype=float)
    if frame.ndim != 2 or frame.shape[1] != 3:
        if frame.size:
            raise ValueError(f"markers of shape {frame.shape}, not (N, 3)")
        frame = frame.reshape(0, 3)
    return frame


# -- the checks of each decode --------------------------------------------------------------

_ID = (str, type(None))
_NUMBER = (int, float)


class _Absent:
    """The type of a field that is not there: in a rule, the field is optional."""


_MISSING = _Absent()
#: per field, the JSON types it may have (exactly: JSON true is no integer; _Absent: it may
#: be missing), or the strings it may be
Rule = tuple[type, ...] | frozenset[str]
Spec = tuple[tuple[str, Rule], ...]


def _check(d: Mapping[str, Any], spec: Spec, where: str = "") -> None:
    """Every field of `spec` in `d` as its rule says; ValueError naming the first that is not
    (`where`: the path of `d` in the message, "solution." for a nested object)."""
    get = d.get
    for key, rule in spec:
        value = get(key, _MISSING)
        if type(value) in rule or (type(value) is str and value in rule):
            continue
        if type(rule) is frozenset:
            raise ValueError(f"field {where + key!r} is {_found(value)}, not one of "
                             f"{', '.join(sorted(rule))}")
        raise ValueError(f"field {where + key!r} is {_found(value)}, not "
                         + " or ".join(_names(rule)))  # type: ignore[arg-type]


def _found(value: Any) -> str:
    if value is _MISSING:
        return "missing"
    return repr(value) if type(value) is str else f"a {_names((type(value),))[0]}"


def _names(kinds: tuple[type, ...]) -> list[str]:
    json_names = {"NoneType": "null", "dict": "object", "str": "string", "list": "array",
                  "int": "integer", "float": "number", "bool": "boolean"}
    return [json_names.get(k.__name__, k.__name__) for k in kinds if k is not _Absent]


def _terms(spec: Spec, env: dict[str, Any]) -> str:
    """`spec` as one Python expression over `get` (the message's dict.get), its rules put
    in `env` under the names it uses."""
    env["_MISSING"] = _MISSING
    terms = []
    for i, (key, rule) in enumerate(spec):
        env[f"r{i}"] = rule
        if isinstance(rule, frozenset):
            terms.append(f"(type(v := get({key!r}, _MISSING)) is str and v in r{i})")
        elif len(rule) == 1:
            env[f"r{i}"] = rule[0]
            terms.append(f"type(get({key!r}, _MISSING)) is r{i}")
        else:
            terms.append(f"type(get({key!r}, _MISSING)) in r{i}")
    return " and ".join(terms)


def _predicate(spec: Spec) -> Callable[[Mapping[str, Any]], bool]:
    """True when every field of `d` is as `spec` says (`_check` without the wording)."""
    env: dict[str, Any] = {}
    exec(f"def ok(d):\n    get = d.get\n    return {_terms(spec, env)}\n", env)
    return env["ok"]


def _compiled(spec: Spec, where: str = "") -> Callable[[dict[str, Any]], Any]:
    """`_check` of `spec` as one generated expression (as dataclasses writes __init__): it
    runs on every message a replay reads, where a loop over the rules costs a lookup and
    a test per rule more. Returns `d`; when a field fails, `_check` names it."""
    env: dict[str, Any] = {"_check": _check, "spec": spec, "where": where}
    exec(f"def check(d):\n    get = d.get\n    if {_terms(spec, env)}:\n"
         "        return d\n    _check(d, spec, where)\n    return d\n", env)
    return env["check"]


_is_pose = _predicate(tuple((k, _NUMBER) for k in "xyzoat"))


def _pose(value: Any, key: str) -> None:
    """`value` is null or an OatDict."""
    if value is not None and (type(value) is not dict or not _is_pose(value)):
        raise ValueError(f"field {key!r} is not a pose of numbers x y z o a t")


_TRANSITION: Spec = (("cycle_id", _ID), ("source", (str,)), ("dest", (str,)),
                     ("trigger", (str,)))

_transition: Callable[[dict[str, Any]], Transition] = _compiled(_TRANSITION)


_plc: Callable[[dict[str, Any]], PlcValues] = _compiled((("values", (dict,)),))


_MOCAP: Spec = (("cycle_id", _ID),
                ("window", frozenset({"calibration", "measure", "verify", "drift"})),
                ("frame", (int,)), ("t_source", _NUMBER), ("t_receive", _NUMBER))


_mocap_fields = _compiled(_MOCAP)


def _mocap(d: dict[str, Any]) -> MocapFrame:
    _mocap_fields(d)
    d["markers"] = frame_array(d.get("markers"))
    return d  # type: ignore[return-value]


_SOLUTION: Spec = (("cycle_id", _ID), ("valve_code", (int,)), ("recipe", (dict,)),
                   ("solution", (dict,)), ("calibration", (dict,)))


#: CycleSolution.to_dict(): the casting once, the motion (T_R0R*) as a 4x4 list, oat, rpy
_CYCLE_SOLUTION: Spec = (("casting", (dict,)), ("motion", (list,)), ("oat", (dict,)),
                         ("rpy", (dict,)))
#: Measurement.to_dict(); rms_mm null: a non-finite fit written as JSON; used_frames is
#: missing from a version-1 solution whose rejected frames were not the old text
_MEASUREMENT: Spec = (("pose", (list,)), ("labels", (list,)), ("residuals_mm", (dict,)),
                      ("rms_mm", (int, float, type(None))), ("frames_used", (int,)),
                      ("used_frames", (list, _Absent)), ("frames_total", (int,)),
                      ("mean_markers", (dict,)), ("rejected", (list,)))


_solution_fields = _compiled(_SOLUTION)
_cycle_solution_fields = _compiled(_CYCLE_SOLUTION, "solution.")
_measurement_fields = _compiled(_MEASUREMENT, "solution.casting.")


def _solution(d: dict[str, Any]) -> Solution:
    solution = _solution_fields(d)["solution"]
    _cycle_solution_fields(solution)
    _pose(solution["oat"], "solution.oat")
    _measurement_fields(solution["casting"])
    return d  # type: ignore[return-value]


_CALIBRATION: Spec = (("cycle_id", _ID), ("event", frozenset({"result", "active"})),
                      ("calibration", (dict, type(None))), ("error", (str, type(None))))

_calibration: Callable[[dict[str, Any]], CalibrationEvent] = _compiled(_CALIBRATION)


_ROBOT_LINE: Spec = (("cycle_id", _ID), ("direction", frozenset({"tx", "rx"})),
                     ("line", (str,)))

_robot_line: Callable[[dict[str, Any]], RobotLine] = _compiled(_ROBOT_LINE)


_ROBOT_LINK: Spec = (("since_ns", (int,)), ("until_ns", (int,)), ("pings", (int,)),
                    ("pongs", (int,)), ("worst_round_trip_s", (int, float, type(None))))

_robot_link: Callable[[dict[str, Any]], RobotLink] = _compiled(_ROBOT_LINK)


_MOTION: Spec = (("cycle_id", _ID), ("kind", frozenset({"move", "home", "stop"})),
                 ("seq", (int,)))


_motion_fields = _compiled(_MOTION)


def _motion(d: dict[str, Any]) -> Motion:
    _motion_fields(d)
    _pose(d.get("oat", _MISSING), "oat")
    return d  # type: ignore[return-value]


_FAULT: Spec = (("cycle_id", _ID), ("code", (int,)), ("name", (str,)), ("reason", (str,)),
                ("state", (str,)))

_fault: Callable[[dict[str, Any]], Fault] = _compiled(_FAULT)


_OPTIONAL_TIME = (int, float, str, type(None), _Absent)
_SUMMARY: Spec = (("cycle_id", (str,)), ("result", frozenset({"ok", "fault", "aborted"})),
                  ("valve_code", (int, type(None), _Absent)), ("started", _OPTIONAL_TIME),
                  ("ended", _OPTIONAL_TIME), ("phases", (dict, _Absent)),
                  ("fault", (dict, type(None), _Absent)),
                  ("duration_s", (int, float, type(None), _Absent)),
                  ("unrecorded_cycles", (int, _Absent)), ("chain", (dict, _Absent)),
                  ("closed_loop", (dict, _Absent)))
_FAULT_INFO: Spec = (("reason", (str,)), ("name", (str, _Absent)), ("code", (int, _Absent)))


_summary_fields = _compiled(_SUMMARY)
_fault_info_fields = _compiled(_FAULT_INFO)


def _summary(d: dict[str, Any]) -> CycleSummary:
    _summary_fields(d)
    phases = d.get("phases")
    if phases and any(type(v) not in _NUMBER for v in phases.values()):
        raise ValueError("field 'phases' holds a value that is not a number of seconds")
    fault = d.get("fault")
    if fault is not None:
        _fault_info_fields(fault)
    _pose(d.get("motion"), "motion")
    return d  # type: ignore[return-value]


_RECIPES: Spec = (("cycle_id", _ID), ("recipes_sha256", (str,)), ("previous_sha256", (str,)),
                  ("source", (str, type(None))), ("recipes_json", (str,)))

_recipes: Callable[[dict[str, Any]], RecipeTable] = _compiled(_RECIPES)


_CLOSED_LOOP: Spec = (("cycle_id", _ID), ("check", (dict,)))

_closed_loop: Callable[[dict[str, Any]], ClosedLoopCheck] = _compiled(_CLOSED_LOOP)


TRANSITION = Codec(schemas.TRANSITION, _transition)
PLC_IN = Codec(schemas.PLC_IN, _plc)
PLC_OUT = Codec(schemas.PLC_OUT, _plc)
MOCAP = Codec(schemas.MOCAP, _mocap)
SOLUTION = Codec(schemas.SOLUTION, _solution)
CALIBRATION = Codec(schemas.CALIBRATION, _calibration)
ROBOT_LINES = Codec(schemas.ROBOT_LINES, _robot_line)
ROBOT_LINK = Codec(schemas.ROBOT_LINK, _robot_link)
ROBOT_MOTION = Codec(schemas.ROBOT_MOTION, _motion)
FAULT = Codec(schemas.FAULT, _fault)
CYCLE = Codec(schemas.CYCLE, _summary)
RECIPES = Codec(schemas.RECIPES, _recipes)
DRIFT = Codec(schemas.DRIFT, _closed_loop)
VERIFICATION = Codec(schemas.VERIFICATION, _closed_loop)
CORRECTION = Codec(schemas.CORRECTION, _closed_loop)
CLOSED_LOOP: dict[ClosedLoopKind, Codec[ClosedLoopCheck]] = {
    "drift": DRIFT, "verification": VERIFICATION, "correction": CORRECTION}

#: the codec of every cellctl topic (the Foxglove topics have none: see the docstring)
CODECS: dict[str, Codec[Any]] = {c.topic: c for c in (
    TRANSITION, PLC_IN, PLC_OUT, MOCAP, SOLUTION, CALIBRATION, ROBOT_LINES, ROBOT_MOTION,
    FAULT, CYCLE, RECIPES, ROBOT_LINK, DRIFT, VERIFICATION, CORRECTION)}


# -- older format versions -------------------------------------------------------------------

Upgrade = Callable[[dict[str, Any]], dict[str, Any]]


def _solution_from_v1(d: dict[str, Any]) -> dict[str, Any]:
    """A version-1 solution written before issue 10 gives its rejected frames as text
    ("frame 3: reason") and no `used_frames`: every frame not rejected was used. Anything
    else is left as it is (later version-1 files have the version-2 shape already)."""
    solution = d.get("solution")
    if type(solution) is not dict or "used_frames" in solution:
        return d
    total, rejected = solution.get("frames_total"), solution.get("rejected")
    if type(total) is not int or type(rejected) is not list:
        return d
    parsed = []
    for item in rejected:
        head, sep, reason = item.partition(": ") if type(item) is str else ("", "", "")
        word, _, number = head.partition(" ")
        if not sep or word != "frame" or not number.isdigit():
            return d  # not the old shape: the re-solve falls back to the full path
        parsed.append({"frame": int(number), "reason": reason})
    refused = {r["frame"] for r in parsed}
    solution["rejected"] = parsed
    solution["used_frames"] = [i for i in range(total) if i not in refused]
    return d


#: what CycleSolution.to_dict() wrote at its top level up to version 2 beside T_C_V: the
#: casting's Measurement, which version 3 holds once, as `casting`
_MEASUREMENT_FIELDS = ("labels", "residuals_mm", "rms_mm", "frames_used", "used_frames",
                       "frames_total", "mean_markers", "rejected")


def _solution_from_v2(d: dict[str, Any]) -> dict[str, Any]:
    """A solution up to version 2 repeats the casting's measurement at its top level (T_C_V
    and the fit's fields beside the motion): version 3 holds it once, as `casting` (T_C_V
    as its `pose`). A solution that has a `casting` already is left as it is."""
    solution = d.get("solution")
    if type(solution) is not dict or "casting" in solution:
        return d
    casting = {"pose": solution.pop("T_C_V")} if "T_C_V" in solution else {}
    for key in _MEASUREMENT_FIELDS:
        if key in solution:
            casting[key] = solution.pop(key)
    solution["casting"] = casting
    return d


#: per format version, by topic, the step that brings a message of that version to the
#: next version's shape (run before the check); a version whose shapes did not change
#: needs no entry
_UPGRADES: dict[int, dict[str, Upgrade]] = {
    1: {schemas.SOLUTION: _solution_from_v1},
    2: {schemas.SOLUTION: _solution_from_v2},
}


@functools.cache
def codecs_for(version: int) -> dict[str, Codec[Any]]:
    """Every topic's codec for a file of recording format `version`: today's `CODECS`, each
    preceded by the steps that bring that version's messages to today's types."""
    steps: dict[str, list[Upgrade]] = {}
    for older in range(version, FORMAT_VERSION):
        for topic, step in _UPGRADES.get(older, {}).items():
            steps.setdefault(topic, []).append(step)
    return {topic: _upgrading(codec, steps[topic]) if topic in steps else codec
            for topic, codec in CODECS.items()}


def _upgrading(codec: Codec[T], steps: list[Upgrade]) -> Codec[T]:
    check = codec.check

    def upgraded_check(d: dict[str, Any]) -> T:
        for step in steps:
            d = step(d)
        return check(d)

    return replace(codec, check=upgraded_check)
