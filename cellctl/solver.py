"""The positioning solver: markers in, robot motion out. Pure numpy, no I/O.

The chain (docs/solver.md, corrected from the seed paper):

    T_VR* = T_VP* T_RP^-1        T_RP = [I, (0, 0, -(hp + hf))]
                                 T_VP* = [Rz(yaw), (offset_x, offset_y, H)]
    T_R0R* = T_CR0^-1 T_CV T_VR*   the motion relative to the home tool frame

`calibrate` measures T_C_R0 from the T-rod on the flange at home, `solve_cycle`
measures T_C_V and returns the motion; both label every frame, average the
frames that agree, then register once (`solver.method`). `resolve_batch` re-solves
many already-labelled cycles at once for replay.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from cellctl.config import CellConfig, Limits, MarkerModel, Recipe, SolverConfig, ToolConfig
from cellctl.faults import CalibrationInvalid, CellFault, MarkersInvalid, OutOfLimits
from cellctl.labelling import (
    Averaged,
    Body,
    Labelled,
    Leftovers,
    Region,
    RejectedFrame,
    fit_checked,
    label_bodies,
    label_body,
    label_frame,
    second_instance,
)
from cellctl.registration import FloatArray, Method, register, register_batch
from cellctl.transform import Oat, Rpy, Transform, rot_z
from cellctl.transform_batch import oat_angles, rotation_angles_deg

__all__ = [
    "Averaged",
    "BatchMotion",
    "Calibration",
    "CycleSolution",
    "Labelled",
    "Measurement",
    "RejectedFrame",
    "SolutionOutOfLimits",
    "ToolAtHome",
    "calibrate",
    "check_limits",
    "check_tool_layout",
    "cross_point_errors",
    "label_frame",
    "measure",
    "measure_body",
    "model_hash",
    "motions_batch",
    "register",
    "register_batch",
    "resolve_batch",
    "solve_cycle",
    "solve_cycles",
    "solve_motions",
    "tool_target",
]

#: Version of the `Calibration.to_dict` layout.
CALIBRATION_VERSION = 1
#: |R^T R - I| above this in a stored calibration means it was edited or corrupted.
ORTHONORMAL_TOL = 1e-6
_PAPER_ROLES = (("A", "B", "C"), ("D", "E", "F", "G"))
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


def _role_order(labels: tuple[str, ...], method: Method) -> list[int] | None:
    """Indices putting model-order points in the paper's role order; None for Kabsch."""
    if method == "kabsch":
        return None
    for roles in _PAPER_ROLES:
        if set(labels) == set(roles):
            return [labels.index(r) for r in roles]
    raise MarkersInvalid(
        f"solver.method 'paper' needs markers A, B, C (valve) or D, E, F, G (rod), "
        f"got {', '.join(labels)}"
    )


def model_hash(cfg: CellConfig) -> str:
    """sha256 of the rod model, solver method and tool layout (when the cell has one): a
    calibration names what it was fit with. A cell without tool markers hashes as before."""
    rod = cfg.calibration.rod.markers
    tool = cfg.tool.markers
    return _model_hash(cfg.solver.method, tuple((k, *v) for k, v in rod.items()),
                       None if tool is None else tuple((k, *v) for k, v in tool.markers.items()))


@functools.lru_cache(maxsize=64)
def _model_hash(method: str, markers: tuple[tuple[Any, ...], ...],
                tool: tuple[tuple[Any, ...], ...] | None) -> str:
    doc: dict[str, Any] = {"method": method, "markers": [list(m) for m in markers]}
    if tool is not None:
        doc["tool"] = [list(m) for m in tool]
    return hashlib.sha256(json.dumps(doc, separators=(",", ":")).encode()).hexdigest()


def tool_target(recipe: Recipe, tool: ToolConfig) -> Transform:
    """T_VR*: where the tool origin must be in the valve frame, `T_VP* T_RP^-1`."""
    # T_VP* = [Rz(yaw), (ox, oy, H)] and T_RP^-1 = [I, (0, 0, hp + hf)]; Rz keeps z, so
    # the product is [Rz(yaw), (ox, oy, H + hp + hf)] (a test pins it to the composition)
    lift = recipe.height + recipe.plate_thickness + tool.flange_thickness
    return _tool_target(recipe.yaw_deg, recipe.offset_x, recipe.offset_y, lift)


@functools.lru_cache(maxsize=256)
def _tool_target(yaw_deg: float, offset_x: float, offset_y: float, lift: float) -> Transform:
    """Remembered: a Transform is immutable, and a cell has a few recipes."""
    return Transform(rot_z(math.radians(yaw_deg)), np.array([offset_x, offset_y, lift]))


def check_limits(motion: Transform, limits: Limits) -> None:
    """Raise OutOfLimits naming the first soft limit the motion T_R0R* leaves."""
    translation = motion.translation.tolist()
    for axis, value, (lo, hi) in zip(
        "xyz", translation, (limits.x, limits.y, limits.z), strict=True
    ):
        if not lo <= value <= hi:
            raise OutOfLimits(
                f"motion {axis} = {value:.1f} mm is outside limits.{axis} [{lo}, {hi}]"
            )
    dist = math.hypot(*translation)
    if not dist <= limits.max_translation:
        raise OutOfLimits(
            f"motion translation {dist:.1f} mm exceeds limits.max_translation "
            f"{limits.max_translation}"
        )
    angle = motion.rotation_angle_deg()
    if not angle <= limits.max_rotation_deg:
        raise OutOfLimits(
            f"motion rotation {angle:.2f} deg exceeds limits.max_rotation_deg "
            f"{limits.max_rotation_deg}"
        )
    # tool z of the target written in the home tool frame is the third column of R
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(motion.rotation[2, 2])))))
    if not tilt <= limits.max_tilt_deg:
        raise OutOfLimits(
            f"motion tilt {tilt:.2f} deg (tool z against home z) exceeds "
            f"limits.max_tilt_deg {limits.max_tilt_deg}"
        )


@dataclass(frozen=True, eq=False)
class Measurement:
    """A body measured over a window of frames: its pose and fit quality."""

    pose: Transform
    labels: tuple[str, ...]
    residuals_mm: dict[str, float]
    rms_mm: float
    #: the frames of the window that were averaged
    used: tuple[int, ...]
    frames_total: int
    mean_markers: dict[str, tuple[float, float, float]]
    rejected: tuple[RejectedFrame, ...]

    @property
    def frames_used(self) -> int:
        return len(self.used)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe, for the record: "used_frames" and "rejected" as [{"frame": i,
        "reason": "..."}], so the audit reads which frames were used as data."""
        return {
            "pose": self.pose.to_list(),
            "labels": list(self.labels),
            "residuals_mm": dict(self.residuals_mm),
            "rms_mm": self.rms_mm,
            "frames_used": self.frames_used,
            "used_frames": list(self.used),
            "frames_total": self.frames_total,
            "mean_markers": {k: list(v) for k, v in self.mean_markers.items()},
            "rejected": [{"frame": r.frame, "reason": r.reason} for r in self.rejected],
        }


def _pose(avg: Averaged, body: Body, cfg: SolverConfig) -> tuple[FloatArray, FloatArray,
                                                                  FloatArray]:  # fmt: skip
    """Register a body's averaged markers: `(R_C_body, t_C_body, residuals)`; raises
    MarkersInvalid when they fail the checks.

    The markers are judged by their least-squares fit whatever the method (a check
    of the markers, not of the construction); the pose and residuals are those of
    `cfg.method`.
    """
    rotation, translation, residuals, problem = avg.fit or fit_checked(avg.points, body)
    if problem is not None:
        raise MarkersInvalid(f"averaged markers: {problem}")
    order = _role_order(body.labels, cfg.method)
    if order is None:
        return rotation, translation, residuals
    pose, in_roles = register(body.model[order], avg.points[order], cfg.method)
    residuals = residuals.copy()
    residuals[order] = in_roles
    return pose.rotation, pose.translation, residuals


def _measurement(avg: Averaged, body: Body, rotation: FloatArray, translation: FloatArray,
                 residuals: FloatArray) -> Measurement:  # fmt: skip
    """The Measurement of a body's averaged markers registered as `_pose` gives them."""
    labels = body.labels
    values = residuals.tolist()
    return Measurement(
        pose=Transform(rotation, translation),
        labels=labels,
        residuals_mm=dict(zip(labels, values, strict=True)),
        rms_mm=math.sqrt(sum(v * v for v in values) / len(values)),
        used=avg.used,
        frames_total=avg.frames_total,
        mean_markers={
            k: (p[0], p[1], p[2]) for k, p in zip(labels, avg.points.tolist(), strict=True)
        },
        rejected=avg.rejected,
    )


def measure(
    frames: Sequence[ArrayLike], model: MarkerModel, cfg: SolverConfig, tolerance_mm: float = 0.0,
    area: Region | None = None,
) -> Measurement:  # fmt: skip
    """Label one body in a window, average and register it; raises MarkersInvalid."""
    return measure_body(frames, Body.of(model, cfg, tolerance_mm, area), cfg)[0]


def measure_body(frames: Sequence[ArrayLike], body: Body,
                 cfg: SolverConfig) -> tuple[Measurement, Leftovers]:  # fmt: skip
    """`measure` of a `Body`, with what it left of the used frames: the next known body
    (the casting, after the tool) is labelled among these. Raises MarkersInvalid."""
    avg = label_body(frames, body)
    return _measurement(avg, body, *_pose(avg, body, cfg)), avg.leftovers


# --- calibration ------------------------------------------------------------------


def _bad(key: str, what: str) -> CalibrationInvalid:
    return CalibrationInvalid(f"calibration {key}: {what}")


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _bad(where, f"expected a finite number, got {value!r}")
    return float(value)


def _transform_from(d: Mapping[str, Any], key: str) -> Transform:
    rows = d[key]
    if not (
        isinstance(rows, list)
        and len(rows) == 4
        and all(isinstance(r, list) and len(r) == 4 for r in rows)
    ):
        raise _bad(key, "expected a 4x4 matrix as nested lists")
    m = np.array([[_number(v, key) for v in r] for r in rows])
    if np.abs(m[3] - [0, 0, 0, 1]).max() > ORTHONORMAL_TOL:
        raise _bad(key, f"bottom row must be [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > ORTHONORMAL_TOL or np.linalg.det(r) < 0:
        raise _bad(key, f"rotation is not orthonormal and right-handed (|R^T R - I| = {err:.2g})")
    return Transform.from_matrix(m)


def _labelled_numbers(d: Mapping[str, Any], key: str, size: int) -> dict[str, Any]:
    v = d[key]
    if not isinstance(v, dict) or not v or not all(isinstance(k, str) for k in v):
        raise _bad(key, "expected a non-empty object keyed by marker label")
    out: dict[str, Any] = {}
    for label, item in v.items():
        if size == 1:
            out[label] = _number(item, f"{key}.{label}")
            if out[label] < 0:
                raise _bad(f"{key}.{label}", "must not be negative")
        elif isinstance(item, list) and len(item) == size:
            out[label] = tuple(_number(x, f"{key}.{label}") for x in item)
        else:
            raise _bad(f"{key}.{label}", f"expected [x, y, z], got {item!r}")
    return out


@dataclass(frozen=True, eq=False)
class Calibration:
    """The camera-robot calibration: the home tool frame in the camera frame, T_C_R0."""

    T_C_R0: Transform
    residuals_mm: dict[str, float]
    rms_mm: float
    frames_used: int
    mean_markers: dict[str, tuple[float, float, float]]
    #: ISO 8601 UTC time the calibration was computed
    created: str
    #: `model_hash(cfg)`: the rod model and solver method (and tool layout) it was fit with
    model_hash: str
    #: the tool markers at home (a cell with `[tool.markers]`), else None
    tool: ToolAtHome | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe; `Calibration.from_dict(c.to_dict())` gives it back exactly.

        `tool` is present only with tool markers, so an open-loop cell's file is as before.
        """
        extra = {} if self.tool is None else {"tool": self.tool.to_dict()}
        return extra | {  # tool first: the rest in the order files always had
            "version": CALIBRATION_VERSION,
            "T_C_R0": self.T_C_R0.to_list(),
            "residuals_mm": dict(self.residuals_mm),
            "rms_mm": self.rms_mm,
            "frames_used": self.frames_used,
            "mean_markers": {k: list(v) for k, v in self.mean_markers.items()},
            "created": self.created,
            "model_hash": self.model_hash,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Calibration:
        """Validate a stored calibration; raises CalibrationInvalid naming the bad key."""
        if not isinstance(d, Mapping):
            raise CalibrationInvalid(f"calibration: expected an object, got {type(d).__name__}")
        keys = set(cls.__dataclass_fields__) | {"version"}
        missing = sorted(keys - set(d) - {"tool"})
        unknown = sorted(set(d) - keys)
        if missing or unknown:
            raise CalibrationInvalid(f"calibration: missing keys {missing}, unknown keys {unknown}")
        if d["version"] != CALIBRATION_VERSION:
            raise _bad("version", f"expected {CALIBRATION_VERSION}, got {d['version']!r}")
        residuals = _labelled_numbers(d, "residuals_mm", 1)
        markers = _labelled_numbers(d, "mean_markers", 3)
        if set(residuals) != set(markers):
            raise _bad("residuals_mm", "labels differ from mean_markers'")
        frames = d["frames_used"]
        if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
            raise _bad("frames_used", f"expected a positive integer, got {frames!r}")
        created = d["created"]
        try:
            datetime.fromisoformat(created)
        except (TypeError, ValueError):
            raise _bad("created", f"expected an ISO 8601 time, got {created!r}") from None
        digest = d["model_hash"]
        if not isinstance(digest, str) or not _HEX64.match(digest):
            raise _bad("model_hash", f"expected 64 hex digits, got {digest!r}")
        rms = _number(d["rms_mm"], "rms_mm")
        if rms < 0:
            raise _bad("rms_mm", "must not be negative")
        return cls(
            T_C_R0=_transform_from(d, "T_C_R0"),
            residuals_mm=residuals,
            rms_mm=rms,
            frames_used=frames,
            mean_markers=markers,
            created=created,
            model_hash=digest,
            tool=ToolAtHome.from_dict(d["tool"]) if "tool" in d else None,
        )

    def check_matches(self, cfg: CellConfig) -> None:
        """Raise CalibrationInvalid when it was taken with another rod model, method or
        tool layout (a file from before the cell had tool markers among them)."""
        expected = model_hash(cfg)
        if self.model_hash != expected or (self.tool is None) != (cfg.tool.markers is None):
            raise CalibrationInvalid(
                "calibration was taken with a different rod model or solver method, or "
                f"without this tool marker layout (model_hash {self.model_hash[:12]}..., "
                f"config gives {expected[:12]}...); "
                "recalibrate"
            )


def calibrate(frames: Sequence[ArrayLike], cfg: CellConfig) -> Calibration:
    """Measure T_C_R0 from frames of the T-rod at home; raises CalibrationInvalid.

    A cell with tool markers also checks their drawn layout at home (`check_tool_layout`).
    """
    try:
        m = measure(frames, cfg.calibration.rod, cfg.solver)
    except MarkersInvalid as err:
        raise CalibrationInvalid(f"calibration markers: {err.reason}") from None
    if m.rms_mm > cfg.calibration.max_rms_mm:
        raise CalibrationInvalid(
            f"calibration RMS residual {m.rms_mm:.3f} mm exceeds calibration.max_rms_mm "
            f"{cfg.calibration.max_rms_mm}"
        )
    tool = None if cfg.tool.markers is None else check_tool_layout(frames, m.pose, cfg)
    return Calibration(
        T_C_R0=m.pose,
        residuals_mm=m.residuals_mm,
        rms_mm=m.rms_mm,
        frames_used=m.frames_used,
        mean_markers=m.mean_markers,
        created=datetime.now(UTC).isoformat(timespec="seconds"),
        model_hash=model_hash(cfg),
        tool=tool,
    )


# --- the tool markers at calibration (closed loop, issue 12) ----------------------------


@dataclass(frozen=True, eq=False)
class ToolAtHome:
    """The drawn tool layout fitted at home in the calibration window.

    `home` is the reference of the drift check at home. The closed loop always uses
    the drawn layout, never one measured here: a layout measured through T_C_R0 would
    carry the calibration's error into every cycle (docs/solver.md).
    """

    #: T_C_R at home as the tool markers show it
    home: Transform
    #: T_C_R0^-1 home: how far the drawn layout disagrees with the rod (mm, degrees)
    offset_mm: float
    offset_deg: float
    residuals_mm: dict[str, float]
    rms_mm: float
    frames_used: int
    mean_markers: dict[str, tuple[float, float, float]]

    def to_dict(self) -> dict[str, Any]:
        return {
            "home": self.home.to_list(),
            "offset_mm": self.offset_mm,
            "offset_deg": self.offset_deg,
            "residuals_mm": dict(self.residuals_mm),
            "rms_mm": self.rms_mm,
            "frames_used": self.frames_used,
            "mean_markers": {k: list(v) for k, v in self.mean_markers.items()},
        }

    @classmethod
    def from_dict(cls, d: Any) -> ToolAtHome:
        """Validate the calibration's `tool` object; raises CalibrationInvalid naming `tool.key`."""
        keys = set(cls.__dataclass_fields__)
        if not isinstance(d, Mapping) or set(d) != keys:
            got = sorted(d) if isinstance(d, Mapping) else type(d).__name__
            raise _bad("tool", f"expected an object with keys {sorted(keys)}, got {got}")
        try:
            numbers = {k: _number(d[k], k) for k in ("offset_mm", "offset_deg", "rms_mm")}
            if min(numbers.values()) < 0:
                raise _bad("offset_mm", "offsets and rms must not be negative")
            frames = d["frames_used"]
            if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
                raise _bad("frames_used", f"expected a positive integer, got {frames!r}")
            return cls(home=_transform_from(d, "home"),
                       residuals_mm=_labelled_numbers(d, "residuals_mm", 1),
                       frames_used=frames, mean_markers=_labelled_numbers(d, "mean_markers", 3),
                       **numbers)  # fmt: skip
        except CalibrationInvalid as err:
            where = err.reason.replace("calibration ", "calibration tool.", 1)
            raise CalibrationInvalid(where) from None


def check_tool_layout(frames: Sequence[ArrayLike], T_C_R0: Transform,
                      cfg: CellConfig) -> ToolAtHome:  # fmt: skip
    """Fit the drawn `[tool.markers]` in the calibration frames and compare with T_C_R0.

    Refuses (CalibrationInvalid) markers that cannot be labelled or fitted, and a
    layout whose pose at home is off the rod's by more than `tool.layout_tolerance_mm`
    (at the tool origin) or `tool.layout_tolerance_deg`: a drawing that does not match
    the tool, a marker bent or moved, a rod not seated.
    """
    layout = cfg.tool.markers
    if layout is None:
        raise ValueError("check_tool_layout needs [tool.markers]")
    try:
        m = measure(frames, layout, cfg.solver)
    except MarkersInvalid as err:
        raise CalibrationInvalid(f"calibration tool markers: {err.reason}") from None
    offset_mm, offset_deg = T_C_R0.distance_to(m.pose)
    tool = cfg.tool
    if offset_mm > tool.layout_tolerance_mm or offset_deg > tool.layout_tolerance_deg:
        raise CalibrationInvalid(
            f"calibration tool markers: the drawn layout at home is {offset_mm:.2f} mm / "
            f"{offset_deg:.3f} deg off the T-rod's frame (tool.layout_tolerance_mm "
            f"{tool.layout_tolerance_mm} / _deg {tool.layout_tolerance_deg}): check the "
            "[tool.markers] drawing against the tool and the rod's seat"
        )
    return ToolAtHome(m.pose, offset_mm, offset_deg, m.residuals_mm, m.rms_mm, m.frames_used,
                      m.mean_markers)  # fmt: skip


# --- cycles -----------------------------------------------------------------------


def work_region(cfg: CellConfig, calibration: Calibration) -> Region | None:
    """`solver.work_area` (a box in {R0}) placed in {C} by the calibration; None if unset."""
    area = cfg.solver.work_area
    if area is None:
        return None
    low, high = np.array([area.x, area.y, area.z], dtype=float).T
    return Region(calibration.T_C_R0.rotation, calibration.T_C_R0.translation, low, high)


@dataclass(frozen=True, eq=False)
class CycleSolution:
    """One cycle's answer: the casting measured and the tool motion relative to home."""

    #: the casting over the window: its pose T_C_V, the fit and the frames it used
    casting: Measurement
    #: T_R0R*, what the robot executes as HOME + TRANS(oat)
    motion: Transform
    oat: Oat
    rpy: Rpy

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe, for the cycle record (recording format 3: the casting once)."""
        return {
            "casting": self.casting.to_dict(),
            "motion": self.motion.to_list(),
            "oat": self.oat._asdict(),
            "rpy": self.rpy._asdict(),
        }


class SolutionOutOfLimits(OutOfLimits):
    """OutOfLimits from `solve_cycle`, carrying the refused solution for the record."""

    def __init__(self, reason: str, solution: CycleSolution) -> None:
        super().__init__(reason)
        self.solution = solution


def solve_cycle(
    frames: Sequence[ArrayLike], recipe: Recipe, calibration: Calibration, cfg: CellConfig
) -> CycleSolution:
    """The motion that puts the plate over the valve seen in `frames`.

    The casting is labelled among the points (its origin in `solver.work_area` when
    one is set), and the window is refused as ambiguous when what is left over could
    be a second casting of the recipe. Raises MarkersInvalid (labelling / fit),
    CalibrationInvalid (calibration from another rod model or method),
    SolutionOutOfLimits (an OutOfLimits).
    """
    calibration.check_matches(cfg)
    body = Body.of(recipe.markers, cfg.solver, recipe.tolerance, work_region(cfg, calibration))
    solved = _Solved.of(label_body(frames, body), body, cfg.solver)
    cal = calibration.T_C_R0
    rotation, translation = motions_batch(cal.rotation, cal.translation, solved.rotation,
                                          solved.translation, tool_target(recipe, cfg.tool))
    return solved.limited(Transform(rotation, translation), cfg).solution()


def solve_cycles(windows: Sequence[Sequence[ArrayLike]], recipe: Recipe,
                 calibration: Calibration, cfg: CellConfig) -> list[CycleSolution | CellFault]:
    """`solve_cycle` of each window, its solution or the fault it raises: the same answers,
    the windows labelled together (`label_bodies`) and chained in one `motions_batch`."""
    return [s if isinstance(s, CellFault) else s.solution()
            for s in _solve_together(windows, recipe, calibration, cfg)]


def solve_motions(windows: Sequence[Sequence[ArrayLike]], recipe: Recipe,
                  calibration: Calibration, cfg: CellConfig) -> list[Transform | CellFault]:
    """The motion `solve_cycle` gives each window, or the fault it raises: `solve_cycles`
    without each solution's record (the measurement, the angles), for replay --full,
    which compares the motion alone."""
    return [s if isinstance(s, CellFault) else s.chained()
            for s in _solve_together(windows, recipe, calibration, cfg)]


@dataclass(frozen=True, eq=False)
class _Solved:
    """A casting labelled and registered (`_pose`), with its motion once chained."""

    avg: Averaged
    body: Body
    rotation: FloatArray
    translation: FloatArray
    residuals: FloatArray
    motion: Transform | None = None

    @classmethod
    def of(cls, avg: Averaged, body: Body, cfg: SolverConfig) -> _Solved:
        """The second-casting check and the registration; raises MarkersInvalid."""
        ambiguous = second_instance(avg.leftovers, body)
        if ambiguous is not None:
            raise MarkersInvalid(ambiguous)
        return cls(avg, body, *_pose(avg, body, cfg))

    def limited(self, motion: Transform, cfg: CellConfig) -> _Solved:
        """With its motion, which must be within the limits: else SolutionOutOfLimits."""
        solved = _Solved(self.avg, self.body, self.rotation, self.translation, self.residuals,
                         motion)  # fmt: skip
        try:
            check_limits(motion, cfg.limits)
        except OutOfLimits as err:
            raise SolutionOutOfLimits(err.reason, solved.solution()) from None
        return solved

    def chained(self) -> Transform:
        """The motion (`limited` gives it)."""
        assert self.motion is not None, "chained by `limited` first"
        return self.motion

    def solution(self) -> CycleSolution:
        motion = self.chained()
        return CycleSolution(casting=_measurement(self.avg, self.body, self.rotation,
                                                  self.translation, self.residuals),
                             motion=motion, oat=motion.to_oat(), rpy=motion.to_rpy())  # fmt: skip


def _solve_together(windows: Sequence[Sequence[ArrayLike]], recipe: Recipe,
                    calibration: Calibration, cfg: CellConfig) -> list[_Solved | CellFault]:
    """`solve_cycle` of each window up to its solution's record: the windows labelled
    together, the poses chained in one `motions_batch` (each row as it alone gives it)."""
    try:
        calibration.check_matches(cfg)
    except CalibrationInvalid as fault:
        return [fault.as_value()] * len(windows)
    body = Body.of(recipe.markers, cfg.solver, recipe.tolerance, work_region(cfg, calibration))
    out: list[_Solved | CellFault] = []
    for avg in label_bodies(windows, body):
        try:
            if isinstance(avg, MarkersInvalid):
                raise avg
            out.append(_Solved.of(avg, body, cfg.solver))
        except CellFault as fault:
            out.append(fault.as_value())
    posed = [(k, s) for k, s in enumerate(out) if isinstance(s, _Solved)]
    if not posed:
        return out
    cal = calibration.T_C_R0
    rotation, translation = motions_batch(cal.rotation, cal.translation,
                                          np.stack([s.rotation for _, s in posed]),
                                          np.stack([s.translation for _, s in posed]),
                                          tool_target(recipe, cfg.tool))  # fmt: skip
    for (k, solved), r, t in zip(posed, rotation, translation, strict=True):
        try:
            out[k] = solved.limited(Transform(r, t), cfg)
        except CellFault as fault:
            out[k] = fault.as_value()
    return out


# --- batch re-solve (replay) ------------------------------------------------------


def motions_batch(
    rotation_CR0: ArrayLike,
    translation_CR0: ArrayLike,
    rotation_CV: ArrayLike,
    translation_CV: ArrayLike,
    T_VR: Transform,
) -> tuple[FloatArray, FloatArray]:
    """`T_CR0^-1 T_CV T_VR*` for many poses at once (arrays broadcast): `(R (B,3,3), t (B,3))`."""
    r0 = np.asarray(rotation_CR0, dtype=float)
    t0 = np.asarray(translation_CR0, dtype=float)
    r_cv = np.asarray(rotation_CV, dtype=float)
    t_cv = np.asarray(translation_CV, dtype=float)
    r0_t = np.swapaxes(r0, -1, -2)
    rotation = r0_t @ r_cv @ T_VR.rotation
    translation = (r0_t @ (r_cv @ T_VR.translation + t_cv - t0)[..., None])[..., 0]
    return rotation, translation


def cross_point_errors(
    true_CR0: Transform,
    rotation_CV: ArrayLike,
    translation_CV: ArrayLike,
    motion_rotation: ArrayLike,
    motion_translation: ArrayLike,
    recipe: Recipe,
    tool: ToolConfig,
) -> tuple[FloatArray, FloatArray]:
    """How far off the plate lands when a perfect robot executes the motions: `(OO', angle)`.

    The seed paper's test (its Fig. 9): a laser cross at the plate origin shines
    along the plate's -z onto the casting. O is where it should hit the valve's top
    plane (the plate on target, `T_C_V T_VP*`), O' where it hits from the plate the
    motion actually reaches (`T_C_R0 T_R0R T_RP`, true home). Also the angle (deg)
    between the actual and the target plate orientation. Poses are the true ones,
    motions the solved ones; arrays broadcast over a leading batch axis.
    """
    t_vp = tool_target(recipe, tool) @ Transform.from_translation(
        0.0, 0.0, -(recipe.plate_thickness + tool.flange_thickness)
    )
    r_cv = np.asarray(rotation_CV, dtype=float)
    r_m = np.asarray(motion_rotation, dtype=float)
    r_target = r_cv @ t_vp.rotation
    t_target = r_cv @ t_vp.translation + np.asarray(translation_CV, dtype=float)
    r_actual = true_CR0.rotation @ r_m
    t_actual = true_CR0.apply(motion_translation) - r_actual[..., :, 2] * (
        recipe.plate_thickness + tool.flange_thickness
    )
    # the actual plate in the target plate frame; the valve top plane is z = -H there
    e_r = np.swapaxes(r_target, -1, -2) @ r_actual
    e_t = np.einsum("...ji,...j->...i", r_target, t_actual - t_target)
    z = e_r[..., :, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        reach = (e_t[..., 2] + recipe.height) / z[..., 2]
    hit = e_t - reach[..., None] * z
    return np.hypot(hit[..., 0], hit[..., 1]), rotation_angles_deg(e_r)


@dataclass(frozen=True, eq=False)
class BatchMotion:
    """Motions of many cycles; rows of NaN where a pose could not be determined."""

    rotation: FloatArray
    translation: FloatArray
    #: (B, 6): x, y, z, o, a, t as the robot is sent them
    oat: FloatArray
    #: (B, M) in model order
    residuals: FloatArray


def resolve_batch(
    measured: ArrayLike, recipe: Recipe, calibration: Calibration, cfg: CellConfig
) -> BatchMotion:
    """Re-solve already-labelled cycles (mean markers (B, M, 3) in model order) at once.

    The same registration and chain as `solve_cycle`, without labelling or limit
    checks: replay compares the result with what was recorded.
    """
    q = np.asarray(measured, dtype=float)
    model_pts = recipe.markers.points()
    order = _role_order(recipe.markers.labels, cfg.solver.method)
    if order is None:
        r_cv, t_cv, residuals = register_batch(model_pts, q, cfg.solver.method)
    else:
        r_cv, t_cv, in_roles = register_batch(model_pts[order], q[:, order], cfg.solver.method)
        residuals = np.empty_like(in_roles)
        residuals[:, order] = in_roles
    t_cr0 = calibration.T_C_R0
    rotation, translation = motions_batch(
        t_cr0.rotation, t_cr0.translation, r_cv, t_cv, tool_target(recipe, cfg.tool)
    )
    oat = np.concatenate([translation, oat_angles(rotation)], axis=-1)
    return BatchMotion(rotation, translation, oat, residuals)
