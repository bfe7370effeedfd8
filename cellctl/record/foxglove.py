"""Cell data as Foxglove messages (JSON): frame transforms, marker spheres and log lines.

Foxglove's 3-D panel works in metres; the cell works in millimetres, so positions
are divided by 1000 here and only here. The frame tree is

    camera -> home (T_C_R0, the calibration)      camera -> valve (T_C_V, solved)
    home -> tool_target (T_R0R*, the motion sent)  valve -> plate_target (T_VP*, the recipe)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from cellctl.config import Recipe, ToolConfig
from cellctl.record.schemas import CALIBRATION, LOG_LEVELS, SOLUTION, VERIFICATION
from cellctl.solver import tool_target
from cellctl.transform import Transform

Json = dict[str, Any]

MM_PER_M = 1000.0
CAMERA = "camera"
HOME = "home"
VALVE = "valve"
TOOL_TARGET = "tool_target"
PLATE_TARGET = "plate_target"
#: a closed-loop cell's verification: the tool as its markers show it, and where it
#: should be (the measured casting and the recipe's target), both in the camera frame
TOOL_MEASURED = "tool_measured"
TOOL_TARGET_MEASURED = "tool_target_measured"

#: marker sphere diameter (m) and colours by mocap window
MARKER_SIZE_M = 0.014
_COLORS = {
    "measure": {"r": 0.1, "g": 0.8, "b": 0.2, "a": 1.0},
    "calibration": {"r": 0.2, "g": 0.5, "b": 1.0, "a": 1.0},
}
_IDENTITY_Q = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_EMPTY_PRIMITIVES = ("arrows", "cubes", "cylinders", "lines", "triangles", "models")


def stamp(t_ns: int) -> Json:
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def quaternion(rotation: ArrayLike) -> Json:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd: stable for every angle)."""
    r = np.asarray(rotation, dtype=float)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        w, x = 0.25 * s, (r[2, 1] - r[1, 2]) / s
        y, z = (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        w, x = (r[2, 1] - r[1, 2]) / s, 0.25 * s
        y, z = (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        w, x = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s
        y, z = 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        w, x = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s
        y, z = (r[1, 2] + r[2, 1]) / s, 0.25 * s
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def frame_transform(t_ns: int, parent: str, child: str, transform: Transform) -> Json:
    """One foxglove.FrameTransform: `transform` is T_parent_child in mm."""
    x, y, z = (float(v) / MM_PER_M for v in transform.translation)
    return {
        "timestamp": stamp(t_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": x, "y": y, "z": z},
        "rotation": quaternion(transform.rotation),
    }


def frame_transforms(t_ns: int, frames: Sequence[tuple[str, str, Transform]]) -> Json:
    """A foxglove.FrameTransforms message from (parent, child, T_parent_child) triples."""
    return {"transforms": [frame_transform(t_ns, p, c, t) for p, c, t in frames]}


def _sphere(point: Sequence[float], color: Json) -> Json:
    return {
        "pose": {
            "position": {"x": point[0] / MM_PER_M, "y": point[1] / MM_PER_M,
                         "z": point[2] / MM_PER_M},
            "orientation": _IDENTITY_Q,
        },
        "size": {"x": MARKER_SIZE_M, "y": MARKER_SIZE_M, "z": MARKER_SIZE_M},
        "color": color,
    }


def _text(point: Sequence[float], text: str) -> Json:
    return {
        "pose": {
            "position": {"x": point[0] / MM_PER_M, "y": point[1] / MM_PER_M,
                         "z": point[2] / MM_PER_M + MARKER_SIZE_M},
            "orientation": _IDENTITY_Q,
        },
        "billboard": True,
        "font_size": 12.0,
        "scale_invariant": True,
        "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
        "text": text,
    }


def scene_update(t_ns: int, entity_id: str, points: Sequence[Sequence[float]], window: str,
                 labels: Sequence[str] = ()) -> Json:
    """A foxglove.SceneUpdate replacing entity `entity_id` with spheres at `points` (mm, {C}).

    Points with a non-finite coordinate are left out (they cannot be drawn); `labels`,
    when given, put a text above each point.
    """
    color = _COLORS.get(window, _COLORS["measure"])
    finite = [(i, p) for i, p in enumerate(points)
              if all(v is not None and math.isfinite(v) for v in p)]
    entity: Json = {
        "timestamp": stamp(t_ns),
        "frame_id": CAMERA,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [{"key": "window", "value": window}],
        "spheres": [_sphere(p, color) for _, p in finite],
        "texts": [_text(p, labels[i]) for i, p in finite if i < len(labels)],
    }
    for name in _EMPTY_PRIMITIVES:
        entity[name] = []
    return {"deletions": [], "entities": [entity]}


def log_level(level: str) -> int:
    """Foxglove LogLevel of a structlog/stdlib level name (warn, warning, critical...)."""
    name = level.strip().upper()
    name = {"WARN": "WARNING", "CRITICAL": "FATAL", "EXCEPTION": "ERROR"}.get(name, name)
    return LOG_LEVELS.index(name) if name in LOG_LEVELS else 0


def log_message(t_ns: int, level: str, message: str, name: str = "cellctl") -> Json:
    """A foxglove.Log message."""
    return {
        "timestamp": stamp(t_ns),
        "level": log_level(level),
        "message": message,
        "name": name,
        "file": "",
        "line": 0,
    }


def plate_target_in_valve(recipe: Json) -> Transform | None:
    """T_VP* of a recorded recipe (Recipe.model_dump()), by the solver's own convention:
    its tool target with no flange, shifted back by the plate thickness."""
    try:
        r = Recipe.model_validate(recipe)
    except ValueError:
        return None
    flangeless = tool_target(r, ToolConfig(flange_thickness=0.0))
    return flangeless @ Transform.from_translation(0.0, 0.0, -r.plate_thickness)


def _transform(value: Any) -> Transform | None:
    """A recorded 4x4 matrix (Transform.to_list()) or None when absent or malformed."""
    try:
        m = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    if m.shape != (4, 4) or not np.isfinite(m).all():
        return None
    return Transform.from_matrix(m)


def calibration_frames(calibration: Json | None) -> list[tuple[str, str, Transform]]:
    """camera -> home from a Calibration.to_dict()."""
    t = _transform((calibration or {}).get("T_C_R0"))
    return [] if t is None else [(CAMERA, HOME, t)]


def solution_frames(payload: Mapping[str, Any]) -> list[tuple[str, str, Transform]]:
    """The frames a recorded solution places: home, valve, tool and plate targets."""
    frames = calibration_frames(payload.get("calibration"))
    solution = payload.get("solution") or {}
    t_c_v = _transform((solution.get("casting") or {}).get("pose"))
    if t_c_v is not None:
        frames.append((CAMERA, VALVE, t_c_v))
        t_v_p = plate_target_in_valve(payload.get("recipe") or {})
        if t_v_p is not None:
            frames.append((VALVE, PLATE_TARGET, t_v_p))
    motion = _transform(solution.get("motion"))
    if motion is not None:
        frames.append((HOME, TOOL_TARGET, motion))
    return frames


def derived_frames(topic: str, payload: Mapping[str, Any]) -> list[tuple[str, str, Transform]]:
    """The frame transforms an event implies, for /tf (none for most topics)."""
    if topic == SOLUTION:
        return solution_frames(payload)
    if topic == CALIBRATION:
        return calibration_frames(payload.get("calibration"))
    if topic == VERIFICATION:
        check = payload.get("check") or {}
        pairs = ((TOOL_MEASURED, "T_C_R"), (TOOL_TARGET_MEASURED, "T_C_R_target"))
        return [(CAMERA, name, t) for name, key in pairs
                if (t := _transform(check.get(key))) is not None]
    return []
