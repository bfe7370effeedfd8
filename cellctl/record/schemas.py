"""Topics of a cell recording and the JSON schemas their messages follow.

Every channel is JSON (`message_encoding = "json"`) described by a JSON Schema
(`schema encoding = "jsonschema"`), so a recording is readable with nothing but
mcap and a JSON parser, and Foxglove shows every topic. The three Foxglove topics
use the schema names Foxglove looks for (`foxglove.FrameTransforms`,
`foxglove.SceneUpdate`, `foxglove.Log`) with the fields of Foxglove's schemas.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

Json = dict[str, Any]

TRANSITION = "/cell/transition"
PLC_IN = "/plc/in"
PLC_OUT = "/plc/out"
MOCAP = "/mocap/frames"
SOLUTION = "/solver/solution"
CALIBRATION = "/calibration"
ROBOT_LINES = "/robot/lines"
ROBOT_LINK = "/robot/link"
ROBOT_MOTION = "/robot/motion"
FAULT = "/cell/fault"
CYCLE = "/cell/cycle"
RECIPES = "/cell/recipes"
LOG = "/log"
TF = "/tf"
#: a closed-loop cell (issue 12): drift checks at home, verification windows, corrections
DRIFT = "/closed_loop/drift"
VERIFICATION = "/closed_loop/verification"
CORRECTION = "/closed_loop/correction"

MARKERS = "/markers"

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

#: MCAP metadata record names
RUN_METADATA = "cellctl.run"
RECOVERED_METADATA = "cellctl.recovered"


@dataclass(frozen=True)
class Topic:
    name: str
    schema_name: str
    schema: Json

    def schema_bytes(self) -> bytes:
        return json.dumps(self.schema, sort_keys=True).encode()


# -- building blocks -------------------------------------------------------------------------

_NUMBER: Json = {"type": "number"}
_STRING: Json = {"type": "string"}
_INT: Json = {"type": "integer"}
_CYCLE_ID: Json = {"type": ["string", "null"], "description": "cycle id, null outside a cycle"}
_NULLABLE_NUMBER: Json = {"type": ["number", "null"], "description": "null: not a number"}


def _obj(properties: Json, required: tuple[str, ...] = (), title: str = "") -> Json:
    schema: Json = {"type": "object", "properties": properties}
    if required:
        schema["required"] = list(required)
    if title:
        schema["title"] = title
    return schema


def _time(description: str, *, duration: bool = False) -> Json:
    sec: Json = {"type": "integer"} if duration else {"type": "integer", "minimum": 0}
    nsec = {"type": "integer", "minimum": 0, "maximum": 999_999_999}
    schema = _obj({"sec": sec, "nsec": nsec}, title="duration" if duration else "time")
    schema["description"] = description
    return schema


def _xyz(title: str) -> Json:
    return _obj({"x": _NUMBER, "y": _NUMBER, "z": _NUMBER}, title=title)


def _quaternion() -> Json:
    return _obj({k: _NUMBER for k in "xyzw"}, title="foxglove.Quaternion")


def _pose() -> Json:
    return _obj({"position": _xyz("foxglove.Vector3"), "orientation": _quaternion()},
                title="foxglove.Pose")


def _color() -> Json:
    return _obj({"r": _NUMBER, "g": _NUMBER, "b": _NUMBER, "a": _NUMBER}, title="foxglove.Color")


def _enum(title: str, names: tuple[str, ...]) -> Json:
    return {"title": title, "oneOf": [{"title": n, "const": i} for i, n in enumerate(names)]}


def _array(items: Json) -> Json:
    return {"type": "array", "items": items}


# -- Foxglove schemas (field names and types as in Foxglove's message schemas) ---------------

FRAME_TRANSFORM: Json = _obj(
    {
        "timestamp": _time("Timestamp of transform"),
        "parent_frame_id": _STRING,
        "child_frame_id": _STRING,
        "translation": _xyz("foxglove.Vector3"),
        "rotation": _quaternion(),
    },
    title="foxglove.FrameTransform",
)

FRAME_TRANSFORMS: Json = _obj({"transforms": _array(FRAME_TRANSFORM)},
                              title="foxglove.FrameTransforms")

_SPHERE = _obj({"pose": _pose(), "size": _xyz("foxglove.Vector3"), "color": _color()},
               title="foxglove.SpherePrimitive")
_TEXT = _obj(
    {
        "pose": _pose(),
        "billboard": {"type": "boolean"},
        "font_size": _NUMBER,
        "scale_invariant": {"type": "boolean"},
        "color": _color(),
        "text": _STRING,
    },
    title="foxglove.TextPrimitive",
)
#: primitives this recorder never fills: sent as empty arrays
_UNUSED_PRIMITIVE: Json = {"type": "object"}

SCENE_ENTITY: Json = _obj(
    {
        "timestamp": _time("Timestamp of the entity"),
        "frame_id": _STRING,
        "id": _STRING,
        "lifetime": _time("Time after which the entity is removed; 0 = never", duration=True),
        "frame_locked": {"type": "boolean"},
        "metadata": _array(_obj({"key": _STRING, "value": _STRING}, title="foxglove.KeyValuePair")),
        "arrows": _array(_UNUSED_PRIMITIVE),
        "cubes": _array(_UNUSED_PRIMITIVE),
        "spheres": _array(_SPHERE),
        "cylinders": _array(_UNUSED_PRIMITIVE),
        "lines": _array(_UNUSED_PRIMITIVE),
        "triangles": _array(_UNUSED_PRIMITIVE),
        "texts": _array(_TEXT),
        "models": _array(_UNUSED_PRIMITIVE),
    },
    title="foxglove.SceneEntity",
)

SCENE_UPDATE: Json = _obj(
    {
        "deletions": _array(
            _obj(
                {
                    "timestamp": _time("Only matching entities earlier than this are deleted"),
                    "type": _enum("foxglove.SceneEntityDeletionType", ("MATCHING_ID", "ALL")),
                    "id": _STRING,
                },
                title="foxglove.SceneEntityDeletion",
            )
        ),
        "entities": _array(SCENE_ENTITY),
    },
    title="foxglove.SceneUpdate",
)

LOG_LEVELS = ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")

LOG_SCHEMA: Json = _obj(
    {
        "timestamp": _time("Timestamp of log message"),
        "level": _enum("foxglove.LogLevel", LOG_LEVELS),
        "message": _STRING,
        "name": _STRING,
        "file": _STRING,
        "line": {"type": "integer", "minimum": 0},
    },
    title="foxglove.Log",
)

# -- cellctl schemas -------------------------------------------------------------------------

_OAT = _obj({k: _NUMBER for k in "xyzoat"}, required=tuple("xyzoat"), title="Oat")
_MARKER = {"type": "array", "items": _NULLABLE_NUMBER, "minItems": 3, "maxItems": 3}
_MATRIX = _array({"type": "array", "items": _NUMBER, "minItems": 4, "maxItems": 4})
#: solver.Measurement.to_dict(): a body measured over a window, its pose and the fit
_MEASUREMENT = _obj(
    {
        "pose": {**_MATRIX, "description": "the body's pose in {C}, 4x4 (T_C_V: the casting)"},
        "labels": _array(_STRING),
        "residuals_mm": {"type": "object", "additionalProperties": _NULLABLE_NUMBER},
        "rms_mm": _NULLABLE_NUMBER,
        "frames_used": _INT,
        "used_frames": _array(_INT),
        "frames_total": _INT,
        "mean_markers": {"type": "object", "additionalProperties": _MARKER},
        "rejected": _array(_obj({"frame": _INT, "reason": _STRING}, required=("frame", "reason"))),
    },
    required=("pose", "labels", "residuals_mm", "rms_mm", "frames_used", "frames_total",
              "mean_markers", "rejected"),
    title="Measurement")
#: solver.CycleSolution.to_dict() (recording format 3 on: the casting held once)
_CYCLE_SOLUTION = _obj(
    {
        "casting": _MEASUREMENT,
        "motion": {**_MATRIX, "description": "T_R0R*, 4x4: the robot executes HOME + TRANS(oat)"},
        "oat": _OAT,
        "rpy": _obj({k: _NUMBER for k in ("x", "y", "z", "roll", "pitch", "yaw")}, title="Rpy"),
    },
    required=("casting", "motion", "oat", "rpy"), title="CycleSolution")

TOPICS: tuple[Topic, ...] = (
    Topic(TRANSITION, "cellctl.Transition", _obj(
        {"cycle_id": _CYCLE_ID, "source": _STRING, "dest": _STRING, "trigger": _STRING},
        required=("cycle_id", "source", "dest", "trigger"))),
    Topic(PLC_IN, "cellctl.PlcValues", _obj({"values": {"type": "object"}}, required=("values",))),
    Topic(PLC_OUT, "cellctl.PlcValues", _obj({"values": {"type": "object"}}, required=("values",))),
    Topic(MOCAP, "cellctl.MarkerFrame", _obj(
        {
            "cycle_id": _CYCLE_ID,
            "window": {"enum": ["calibration", "measure", "verify", "drift"]},
            "frame": _INT,
            "t_source": _NUMBER,
            "t_receive": _NUMBER,
            "markers": _array(_MARKER),
        },
        required=("cycle_id", "window", "frame", "t_source", "t_receive", "markers"))),
    Topic(SOLUTION, "cellctl.Solution", _obj(
        {
            "cycle_id": _CYCLE_ID,
            "valve_code": _INT,
            "recipe": {"type": "object"},
            "solution": _CYCLE_SOLUTION,
            "calibration": {"type": "object"},
        },
        required=("cycle_id", "valve_code", "recipe", "solution", "calibration"))),
    Topic(CALIBRATION, "cellctl.Calibration", _obj(
        {
            "cycle_id": _CYCLE_ID,
            "event": {"enum": ["result", "active"],
                      "description": "result: a calibration run ended; active: now in use"},
            "calibration": {"type": ["object", "null"]},
            "error": {"type": ["string", "null"]},
        },
        required=("cycle_id", "event", "calibration", "error"))),
    Topic(ROBOT_LINES, "cellctl.RobotLine", _obj(
        {"cycle_id": _CYCLE_ID, "direction": {"enum": ["tx", "rx"]}, "line": _STRING},
        required=("cycle_id", "direction", "line"))),
    Topic(ROBOT_MOTION, "cellctl.Motion", _obj(
        {
            "cycle_id": _CYCLE_ID,
            "kind": {"enum": ["move", "home", "stop"]},
            "oat": {"oneOf": [_OAT, {"type": "null"}]},
            "seq": _INT,
        },
        required=("cycle_id", "kind", "oat", "seq"))),
    Topic(FAULT, "cellctl.Fault", _obj(
        {"cycle_id": _CYCLE_ID, "code": _INT, "name": _STRING, "reason": _STRING, "state": _STRING},
        required=("cycle_id", "code", "name", "reason", "state"))),
    Topic(CYCLE, "cellctl.CycleSummary", _obj(
        {
            "cycle_id": {"type": "string"},
            "valve_code": {"type": ["integer", "null"]},
            "started": {"type": ["number", "string", "null"]},
            "ended": {"type": ["number", "string", "null"]},
            "phases": {"type": "object", "additionalProperties": _NUMBER},
            "result": {"enum": ["ok", "fault", "aborted"]},
            "fault": {"type": ["object", "null"]},
            "motion": {"oneOf": [_OAT, {"type": "null"}]},
            "duration_s": {"type": ["number", "null"]},
            "unrecorded_cycles": {"type": "integer", "minimum": 1,
                                  "description": "cycles before this one the recorder could"
                                                 " not write (recording.required = false)"},
            "chain": _obj({"previous": _STRING, "digest": _STRING, "messages": _INT,
                           "hash": _STRING}, required=("previous", "digest", "messages", "hash"),
                          title="the hash chain link this summary seals (docs/audits.md)"),
            "closed_loop": {"type": "object", "description": "a cell with tool markers: "
                            "achieved_mm, achieved_deg, corrections, drift_mm, drift_level"},
        },
        required=("cycle_id", "result"))),
    Topic(DRIFT, "cellctl.DriftCheck", _obj(
        {"cycle_id": _CYCLE_ID, "check": {"type": "object", "description": "translation_mm, "
                                          "rotation_deg, statistic, level, drift, look, frames"}},
        required=("cycle_id", "check"))),
    Topic(VERIFICATION, "cellctl.Verification", _obj(
        {"cycle_id": _CYCLE_ID, "check": {"type": "object", "description": "T_C_R, T_C_V, "
                                          "position_mm, angle_deg, within, corrections, ..."}},
        required=("cycle_id", "check"))),
    Topic(CORRECTION, "cellctl.Correction", _obj(
        {"cycle_id": _CYCLE_ID, "check": {"type": "object", "description": "number, from, to "
                                          "(O-A-T), position_mm, angle_deg"}},
        required=("cycle_id", "check"))),
    Topic(RECIPES, "cellctl.RecipeTable", _obj(
        {
            "cycle_id": _CYCLE_ID,
            "recipes_sha256": _STRING,
            "previous_sha256": _STRING,
            "source": {"type": ["string", "null"],
                       "description": "the CSV file, or null: the TOML's [[recipes]]"},
            "recipes_json": {"type": "string",
                             "description": "CellConfig.recipes_json(), hashed by recipes_sha256"},
        },
        required=("cycle_id", "recipes_sha256", "previous_sha256", "source", "recipes_json"))),
    Topic(ROBOT_LINK, "cellctl.RobotLink", _obj(
        {
            "since_ns": _INT,
            "until_ns": _INT,
            "pings": {"type": "integer", "minimum": 0, "description": "PING lines sent"},
            "pongs": {"type": "integer", "minimum": 0, "description": "PONG lines received"},
            "worst_round_trip_s": {"type": ["number", "null"],
                                   "description": "slowest PING -> PONG; null: none answered"},
        },
        required=("since_ns", "until_ns", "pings", "pongs", "worst_round_trip_s"))),
    Topic(LOG, "foxglove.Log", LOG_SCHEMA),
    Topic(TF, "foxglove.FrameTransforms", FRAME_TRANSFORMS),
    Topic(MARKERS, "foxglove.SceneUpdate", SCENE_UPDATE),
)

TOPIC_BY_NAME: dict[str, Topic] = {t.name: t for t in TOPICS}
