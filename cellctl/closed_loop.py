"""The closed loop's math: the plate measured against the casting, the correction, the drift.

Pure numpy, no I/O, no states, no clock (issue 12; docs/solver.md, "The closed loop").
Conventions as cellctl.transform: `T_XY` maps {Y} coordinates to {X}; mm and degrees at
the edges, radians inside. Frames:

- {C} the motion-capture frame; {V} the casting; {R0} the home tool frame of the
  calibration; {R} the tool as its markers show it (the drawn layout, `[tool.markers]`);
- {R*} where the tool should be, `T_VR* = tool_target(recipe, tool)`; {P} the plate,
  `T_RP = plate_in_tool(recipe, tool)`, its origin at the plate centre; {P*} = {R*} {P}.

The relative measurement `T_VR = T_CV^-1 T_CR` uses no calibration at all: both bodies
are seen in {C} in the same frames, so the camera-robot calibration and the robot's
absolute error cancel. The batch functions take rotations `(..., 3, 3)` and
translations `(..., 3)` with any leading shape (the bench runs them over trials); the
Transform functions are their one-pose twins.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike

from cellctl.config import CellConfig, Recipe, ToolConfig, VerifyConfig
from cellctl.faults import CalibrationInvalid, MarkersInvalid, PositionNotReached
from cellctl.labelling import (
    Body,
    Region,
    SecondBody,
    fit_checked,
    label_body,
    second_instance,
)
from cellctl.registration import FloatArray
from cellctl.solver import (
    Calibration,
    CycleSolution,
    Measurement,
    ToolAtHome,
    measure_body,
    solve_cycle,
    tool_target,
)
from cellctl.transform import Transform, rotation_vectors
from cellctl.transform_batch import rotation_angles_deg

#: false-alarm probability of one drift look at the alarm level (issue 12: < 1e-5)
DRIFT_FALSE_ALARM = 1e-5
#: probability that noise alone reaches the warning level in one look
DRIFT_FALSE_WARNING = 1e-3
#: degrees of freedom of the drift statistic: 3 translation + 3 rotation
DRIFT_DOF = 6
#: the tool's origin is looked for within this of its predicted place (mm, each axis of
#: the predicted tool frame): the robot's absolute error and a drift are far smaller
TOOL_SEARCH_MM = 50.0
#: a casting whose mean markers differ between the Measuring and the verification window
#: by more than this many standard deviations of that difference moved (or is mislabelled)
CASTING_MOVED_SIGMAS = 6.0


def plate_in_tool(recipe: Recipe, tool: ToolConfig) -> Transform:
    """T_RP: the plate centre (hp + hf) below the tool origin along tool -z."""
    return Transform.from_translation(0.0, 0.0, -(recipe.plate_thickness + tool.flange_thickness))


# --- the achieved error ---------------------------------------------------------------


def _inv_mul(ra: FloatArray, ta: FloatArray, rb: FloatArray, tb: FloatArray
             ) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    """`T_a^-1 T_b` batched: `(Ra^T Rb, Ra^T (tb - ta))`."""
    rat = np.swapaxes(ra, -1, -2)
    return rat @ rb, np.einsum("...ij,...j->...i", rat, tb - ta)


def tool_errors_batch(
    rotation_CR: ArrayLike, translation_CR: ArrayLike, rotation_CV: ArrayLike,
    translation_CV: ArrayLike, T_VR_target: Transform,
) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    """`T_R*R = T_VR*^-1 T_CV^-1 T_CR`: the measured tool in the target tool frame.

    In: the tool's and the casting's measured poses in {C}, rotations (..., 3, 3) and
    translations (..., 3) in mm. Out: `(R (..., 3, 3), t (..., 3))`, mm in {R*}.
    """
    r_vr, t_vr = _inv_mul(np.asarray(rotation_CV, dtype=float),
                          np.asarray(translation_CV, dtype=float),
                          np.asarray(rotation_CR, dtype=float),
                          np.asarray(translation_CR, dtype=float))  # fmt: skip
    return _inv_mul(T_VR_target.rotation, T_VR_target.translation, r_vr, t_vr)


def plate_errors_batch(
    tool_rotation: ArrayLike, tool_translation: ArrayLike, T_RP: Transform
) -> tuple[FloatArray, FloatArray]:
    """(mm, deg) of tool errors `T_R*R` seen at the plate: `T_P*P = T_RP^-1 T_R*R T_RP`.

    The distance of the plate centre from its target (mm) and the angle between the
    plate's orientation and its target (degrees), each of shape (...).
    """
    r = np.asarray(tool_rotation, dtype=float)
    t = np.asarray(tool_translation, dtype=float)
    r_pp, t_pp = _inv_mul(T_RP.rotation, T_RP.translation,
                          *_compose(r, t, T_RP.rotation, T_RP.translation))  # fmt: skip
    return np.asarray(np.linalg.norm(t_pp, axis=-1)), rotation_angles_deg(r_pp)


def _compose(ra: FloatArray, ta: FloatArray, rb: FloatArray, tb: FloatArray
             ) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    return ra @ rb, np.einsum("...ij,...j->...i", ra, tb) + ta


@dataclass(frozen=True, eq=False)
class PlateError:
    """The plate against its target, measured relative to the casting (both in {C})."""

    #: T_R*R: the measured tool in the target tool frame (mm)
    tool_error: Transform
    #: distance of the plate centre from its target (mm)
    position_mm: float
    #: angle between the plate's orientation and its target (degrees)
    angle_deg: float

    def within(self, tolerance_mm: float, tolerance_deg: float) -> bool:
        """In position: both figures within their tolerance."""
        return self.position_mm <= tolerance_mm and self.angle_deg <= tolerance_deg


def plate_error(T_C_R: Transform, T_C_V: Transform, T_VR_target: Transform,
                T_RP: Transform) -> PlateError:  # fmt: skip
    """The achieved error from the tool's and the casting's poses measured in {C}.

    `T_VR_target` is `tool_target(recipe, tool)`, `T_RP` `plate_in_tool(recipe, tool)`.
    No calibration enters: an error of T_C_R0 or of the robot cancels.
    """
    r, t = tool_errors_batch(T_C_R.rotation, T_C_R.translation, T_C_V.rotation,
                             T_C_V.translation, T_VR_target)  # fmt: skip
    mm, deg = plate_errors_batch(r, t, T_RP)
    return PlateError(Transform(r, t), float(mm), float(deg))


def recipe_plate_error(T_C_R: Transform, T_C_V: Transform, recipe: Recipe,
                       tool: ToolConfig) -> PlateError:  # fmt: skip
    """`plate_error` with the recipe's target and plate."""
    return plate_error(T_C_R, T_C_V, tool_target(recipe, tool), plate_in_tool(recipe, tool))


# --- the correction -------------------------------------------------------------------


def corrected_motions_batch(
    motion_rotation: ArrayLike, motion_translation: ArrayLike, tool_rotation: ArrayLike,
    tool_translation: ArrayLike,
) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    """`T_R0R' = T_R0R_cmd T_R*R^-1`: the commanded TRANS composed with the measured error.

    Still relative to home (a corrective MOVE is an ordinary MOVE). Where the robot's
    error E is the same at both commands (it is smooth; the correction is mm), the tool
    lands at `T_R0R_cmd T_R*R^-1 E` = the target: E cancels, and so does any error of
    T_C_R0, because `T_R*R` was measured relative to the casting.
    """
    r_e = np.asarray(tool_rotation, dtype=float)
    r_inv = np.swapaxes(r_e, -1, -2)
    t_inv = -np.einsum("...ij,...j->...i", r_inv, np.asarray(tool_translation, dtype=float))
    return _compose(np.asarray(motion_rotation, dtype=float),
                    np.asarray(motion_translation, dtype=float), r_inv, t_inv)  # fmt: skip


def corrective_motion(commanded: Transform, error: PlateError, verify: VerifyConfig) -> Transform:
    """The next MOVE's TRANS; raises PositionNotReached when the step exceeds the bounds.

    The step moves the plate centre by exactly `error.position_mm` and turns it by
    `error.angle_deg` (it undoes `T_P*P`), so these are compared with
    `verify.max_correction_mm` / `_deg`. The soft limits are the motion gate's, as for
    every MOVE.
    """
    if error.position_mm > verify.max_correction_mm or error.angle_deg > verify.max_correction_deg:
        raise PositionNotReached(
            f"correction of {error.position_mm:.2f} mm / {error.angle_deg:.3f} deg exceeds "
            f"verify.max_correction_mm {verify.max_correction_mm} / max_correction_deg "
            f"{verify.max_correction_deg}"
        )
    r, t = corrected_motions_batch(commanded.rotation, commanded.translation,
                                   error.tool_error.rotation, error.tool_error.translation)
    return Transform(r, t)


# --- drift at home ----------------------------------------------------------------------


class DriftLevel(StrEnum):
    OK = "ok"
    #: logged and recorded, so an audit sees the trend
    WARNING = "warning"
    #: look again; confirmed by the second look it is CALIBRATION_DRIFT
    ALARM = "alarm"


def chi2_survival_even(x: float, dof: int) -> float:
    """P(chi-square with an even `dof` > x): `exp(-x/2) sum_{j < dof/2} (x/2)^j / j!`."""
    if dof <= 0 or dof % 2:
        raise ValueError(f"dof must be even and positive, got {dof}")
    half = x / 2.0
    return math.exp(-half) * sum(half**j / math.factorial(j) for j in range(dof // 2))


def chi2_quantile_even(probability: float, dof: int = DRIFT_DOF) -> float:
    """x with P(chi-square_dof > x) = probability (bisection on the closed form)."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    lo, hi = 0.0, 1.0
    while chi2_survival_even(hi, dof) > probability:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if chi2_survival_even(mid, dof) > probability else (lo, mid)
    return hi


def pose_information(layout: ArrayLike) -> FloatArray:
    """`sum_i J_i^T J_i` (6, 6) of a least-squares fit of markers `layout` (M, 3), mm.

    The pose error is `xi = (dt, dtheta)` in the body frame (mm, rad): a marker m moves
    by `dt + dtheta x m`, so `J_i = [I, -[m_i]x]`. With isotropic noise s per axis on the
    averaged markers, the covariance of xi is `s^2 inverse(this)` (the Cramer-Rao bound,
    which the Kabsch fit attains).
    """
    m = np.asarray(layout, dtype=float)
    info = np.zeros((6, 6))
    for x, y, z in m:
        skew = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        j = np.hstack([np.eye(3), -skew])
        info += j.T @ j
    return info


@dataclass(frozen=True, eq=False)
class DriftModel:
    """The noise of the drift at home and the thresholds derived from it.

    Rule: the drift `xi` (tool origin translation mm, rotation vector rad, in {R0})
    is the difference of two fits of the drawn tool layout at home: the calibration's
    (`reference_frames` frames) and this window's (`frames`). Noise alone makes it
    Gaussian with covariance `sigma^2 (1/frames + 1/reference_frames) inverse(J^T J)`
    plus `2 repeatability^2` on each translation axis (home reached twice); so
    `xi^T cov^-1 xi` is chi-square with 6 degrees of freedom. Alarm above its
    `1 - DRIFT_FALSE_ALARM` quantile (a false alarm in fewer than 1e-5 looks),
    warning above its `1 - DRIFT_FALSE_WARNING` quantile.
    """

    covariance: FloatArray  # (6, 6), mm and rad
    alarm: float  # chi-square level
    warning: float

    @classmethod
    def for_layout(cls, layout: ArrayLike, sigma_mm: float, frames: int, reference_frames: int,
                   repeatability_mm: float = 0.0) -> DriftModel:  # fmt: skip
        if frames < 1 or reference_frames < 1 or sigma_mm <= 0:
            raise ValueError("frames and reference_frames must be >= 1, sigma_mm > 0")
        noise = sigma_mm**2 * (1.0 / frames + 1.0 / reference_frames)
        cov = np.asarray(noise * np.linalg.inv(pose_information(layout)), dtype=np.float64)
        cov[:3, :3] += 2.0 * repeatability_mm**2 * np.eye(3)
        return cls(cov, chi2_quantile_even(DRIFT_FALSE_ALARM), chi2_quantile_even(
            DRIFT_FALSE_WARNING))  # fmt: skip

    def statistics_batch(self, drift_rotation: ArrayLike, drift_translation: ArrayLike
                         ) -> FloatArray:  # fmt: skip
        """`xi^T cov^-1 xi` of drifts `T_ref^-1 T_seen` (R (..., 3, 3), t (..., 3)), shape (...)."""
        xi = np.concatenate([np.asarray(drift_translation, dtype=float),
                             rotation_vectors(drift_rotation)], axis=-1)  # fmt: skip
        return np.asarray(np.einsum("...i,ij,...j->...", xi, np.linalg.inv(self.covariance), xi))

    def level(self, statistic: float) -> DriftLevel:
        if statistic > self.alarm:
            return DriftLevel.ALARM
        return DriftLevel.WARNING if statistic > self.warning else DriftLevel.OK

    def alarm_translation_mm(self) -> float:
        """The pure translation drift (mm) along the worst-seen axis that just reaches the
        alarm: for orientation, what the threshold means in mm."""
        cov_t = self.covariance[:3, :3] - self.covariance[:3, 3:] @ np.linalg.solve(
            self.covariance[3:, 3:], self.covariance[3:, :3])  # fmt: skip
        return float(math.sqrt(self.alarm * np.linalg.eigvalsh(cov_t).max()))


@dataclass(frozen=True, eq=False)
class DriftCheck:
    """One look at the tool at home against the calibration."""

    #: T_ref^-1 T_seen: the drift in the reference tool frame
    drift: Transform
    translation_mm: float
    rotation_deg: float
    #: chi-square statistic, compared with the model's levels
    statistic: float
    level: DriftLevel


def drift_check(seen: Transform, reference: Transform, model: DriftModel) -> DriftCheck:
    """The drift of the tool pose seen at home (`seen`, T_C_R now) from `reference`.

    `reference` is the calibration's tool pose at home (`Calibration.tool.home`, the
    drawn layout fitted in the calibration window), not T_C_R0 itself: the layout's
    accepted offset from the rod (within `tool.layout_tolerance_*`) is no drift.
    """
    d = reference.inverse() @ seen
    stat = float(model.statistics_batch(d.rotation, d.translation))
    return DriftCheck(d, float(np.linalg.norm(d.translation)), d.rotation_angle_deg(), stat,
                      model.level(stat))


# --- the windows of a closed-loop cell: two bodies, the tool first ---------------------


def predicted_region(predicted: Transform, half_width_mm: float = TOOL_SEARCH_MM) -> Region:
    """A box of +/- `half_width_mm` around the predicted origin, in the predicted frame."""
    half = np.full(3, half_width_mm)
    return Region(predicted.rotation, np.array(predicted.translation, dtype=float), -half, half)


def measure_tool(frames: Sequence[ArrayLike], cfg: CellConfig,
                 predicted: Transform) -> tuple[Measurement, list[FloatArray]]:  # fmt: skip
    """Label the tool first (its drawn layout, its origin near `predicted` = T_C_R from
    the calibration and the commanded motion), register it, and hand back each used
    frame's points without the tool's: the casting is labelled among those. Raises
    MarkersInvalid."""
    layout = cfg.tool.markers
    if layout is None:
        raise ValueError("measure_tool needs [tool.markers]")
    body = Body.of(layout, cfg.solver, 0.0, predicted_region(predicted))
    try:
        tool, rest = measure_body(frames, body, cfg.solver)
    except MarkersInvalid as err:
        raise MarkersInvalid(f"tool markers: {err.reason}") from None
    return tool, rest.frame_points()


def home_drift(tool: Measurement, home: ToolAtHome, cfg: CellConfig) -> DriftCheck:
    """The drift of the tool measured at home from the calibration's `home` (DriftModel
    of the drawn layout, this window's and the calibration's frames)."""
    assert cfg.tool.markers is not None
    model = DriftModel.for_layout(cfg.tool.markers.points(), cfg.solver.marker_sigma,
                                  tool.frames_used, home.frames_used,
                                  cfg.verify.repeatability_mm)  # fmt: skip
    return drift_check(tool.pose, home.home, model)


def drift_dict(check: DriftCheck) -> dict[str, object]:
    """JSON-safe, for the record."""
    return {"translation_mm": check.translation_mm, "rotation_deg": check.rotation_deg,
            "statistic": check.statistic, "level": check.level.value,
            "drift": check.drift.to_list()}


def tool_at_home(calibration: Calibration) -> ToolAtHome:
    """The calibration's tool at home; CalibrationInvalid for a file without one."""
    if calibration.tool is None:  # check_matches refuses such a file; be sure anyway
        raise CalibrationInvalid("the calibration has no tool markers at home: calibrate again")
    return calibration.tool


def solve_measuring(frames: Sequence[ArrayLike], recipe: Recipe, calibration: Calibration,
                    cfg: CellConfig) -> tuple[Measurement, CycleSolution]:  # fmt: skip
    """A closed-loop cell's Measuring window: the tool at home first (its measurement, for
    the drift check), then `solve_cycle` on what is left (the second-casting rule applies
    to what remains after both). Raises as `measure_tool` and `solve_cycle`."""
    calibration.check_matches(cfg)
    tool, rest = measure_tool(frames, cfg, tool_at_home(calibration).home)
    return tool, solve_cycle(rest, recipe, calibration, cfg)


@dataclass(frozen=True, eq=False)
class CastingSeen:
    """The casting as the Measuring window saw it: the pose and the mean markers."""

    T_C_V: Transform
    #: (M, 3) mean markers in model order, mm in {C}
    points: FloatArray
    frames: int

    @classmethod
    def of(cls, solution: CycleSolution) -> CastingSeen:
        casting = solution.casting
        points = np.array([casting.mean_markers[k] for k in casting.labels], dtype=float)
        return cls(casting.pose, points, casting.frames_used)


@dataclass(frozen=True, eq=False)
class Verification:
    """One verification window: the tool, the casting (refined), the plate's error."""

    tool: Measurement
    T_C_V: Transform
    #: frames of this window in which the casting was labelled (0: hidden by the plate)
    casting_frames: int
    #: largest distance of a casting marker between the two windows (mm); None: hidden
    casting_shift_mm: float | None
    error: PlateError
    #: T_C_R*: where the tool should be, from the casting seen and the recipe's target
    T_C_R_target: Transform

    def to_dict(self) -> dict[str, object]:
        """JSON-safe, for the record (/tf shows T_C_R and T_C_R_target)."""
        return {"T_C_R": self.tool.pose.to_list(), "T_C_V": self.T_C_V.to_list(),
                "T_C_R_target": self.T_C_R_target.to_list(),
                "tool_rms_mm": self.tool.rms_mm, "tool_frames": self.tool.frames_used,
                "casting_frames": self.casting_frames,
                "casting_shift_mm": self.casting_shift_mm,
                "position_mm": self.error.position_mm, "angle_deg": self.error.angle_deg,
                "tool_error": self.error.tool_error.to_list()}


def verify_window(frames: Sequence[ArrayLike], recipe: Recipe, casting: CastingSeen,
                  predicted_tool: Transform, cfg: CellConfig) -> Verification:  # fmt: skip
    """The plate against its target from one window after the move (docs/solver.md).

    The tool first, then the casting among what is left: where visible its markers are
    checked against the Measuring window (a casting that moved, or a label mix-up, is
    MarkersInvalid) and averaged with it, frame-weighted; where the plate hides it the
    Measuring pose stands. The second-casting rule applies to what is left after both.
    """
    tool, rest = measure_tool(frames, cfg, predicted_tool)
    body = Body.of(recipe.markers, cfg.solver, recipe.tolerance)
    try:
        avg = label_body(rest, body)
    except SecondBody as err:  # whole second copies in the frames: never taken for hidden
        raise MarkersInvalid(f"verification: {err.reason}") from err
    except MarkersInvalid:
        avg = None  # hidden (the plate): the Measuring window's pose stands
    T_C_V, shift, seen = casting.T_C_V, None, 0
    if avg is not None:
        ambiguous = second_instance(avg.leftovers, body)
        if ambiguous is not None:
            raise MarkersInvalid(f"verification: {ambiguous}")
        seen = avg.frames_used
        shift = float(np.linalg.norm(avg.points - casting.points, axis=1).max())
        limit = CASTING_MOVED_SIGMAS * cfg.solver.marker_sigma * math.sqrt(
            1.0 / casting.frames + 1.0 / seen)  # fmt: skip
        if shift > limit:
            raise MarkersInvalid(
                f"verification: a casting marker is {shift:.2f} mm from where the Measuring "
                f"window saw it (more than {limit:.2f} mm): the casting moved, or its "
                "labels are mixed up")
        mean = (casting.frames * casting.points + seen * avg.points) / (casting.frames + seen)
        rotation, translation, _, problem = fit_checked(mean, body)
        if problem is not None:
            raise MarkersInvalid(f"verification: casting markers: {problem}")
        T_C_V = Transform(rotation, translation)
    error = recipe_plate_error(tool.pose, T_C_V, recipe, cfg.tool)
    return Verification(tool, T_C_V, seen, shift, error, T_C_V @ tool_target(recipe, cfg.tool))
