"""Rotations and Euler angles, vectorised over leading axes: the one home of the conventions.

Modelled on pytransform3d's `batch_rotations`: every function takes arrays with any
leading batch shape `...` and states its convention, shapes, units and singularities.
`cellctl.transform` (one pose) and the replay's batch checks both call these, so a
convention is written once: each formula is one function of its inputs and of the
numpy functions it uses (`np`, or `_Floats`, the same on Python floats), and the
`..._one` twins run it on one pose's floats, without numpy's per-call overhead.

Conventions (docs/solver.md): active rotations, right-handed frames,
`R_XY` has {Y}'s axes as columns in {X}. Angles in radians unless a name ends in
`_deg`; O-A-T and roll-pitch-yaw are degrees, as the robot and the operator see them.

- Kawasaki O-A-T: Z-Y-Z Euler, `R = Rz(O) Ry(A) Rz(T)` (intrinsic). Singular at
  `sin A = 0` (A = 0 or 180), where only O +- T is defined.
- Roll-pitch-yaw: Z-Y-X, `R = Rz(yaw) Ry(pitch) Rx(roll)`, rotations about the fixed
  axes x, then y, then z. Singular at `cos pitch = 0`, where only yaw -+ roll is defined.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Below this |sin| of the middle angle an Euler triple is treated as singular. The
#: extractions stay exact on either side of it, so it only has to be above rounding.
SINGULAR_EPS = 1e-12


def _about(angle_rad: ArrayLike, axis: int) -> FloatArray:
    a = np.asarray(angle_rad, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((*a.shape, 3, 3))
    i, j = (axis + 1) % 3, (axis + 2) % 3
    out[..., axis, axis] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., j, i] = s
    out[..., i, j] = -s
    return out


def rotations_x(angle_rad: ArrayLike) -> FloatArray:
    """Active rotations about x, angles (...) in radians -> (..., 3, 3). No singularity."""
    return _about(angle_rad, 0)


def rotations_y(angle_rad: ArrayLike) -> FloatArray:
    """Active rotations about y, angles (...) in radians -> (..., 3, 3). No singularity."""
    return _about(angle_rad, 1)


def rotations_z(angle_rad: ArrayLike) -> FloatArray:
    """Active rotations about z, angles (...) in radians -> (..., 3, 3). No singularity."""
    return _about(angle_rad, 2)


def _zyz(o: Any, a: Any, t: Any, xp: Any) -> tuple[tuple[Any, Any, Any], ...]:
    """The rows of `Rz(o) Ry(a) Rz(t)`, angles in radians, multiplied out."""
    co, so, ca, sa, ct, st = xp.cos(o), xp.sin(o), xp.cos(a), xp.sin(a), xp.cos(t), xp.sin(t)
    return ((co * ca * ct - so * st, -co * ca * st - so * ct, co * sa),
            (so * ca * ct + co * st, -so * ca * st + co * ct, so * sa),
            (-sa * ct, sa * st, ca))  # fmt: skip


def matrices_from_oat(oat_deg: ArrayLike) -> FloatArray:
    """Kawasaki (O, A, T) in degrees (..., 3) -> `Rz(O) Ry(A) Rz(T)` (..., 3, 3).

    Defined everywhere (the singularity is only in the inverse, `oat_angles`).
    """
    o, a, t = np.moveaxis(np.radians(np.asarray(oat_deg, dtype=float)), -1, 0)
    return np.stack([np.stack(row, axis=-1) for row in _zyz(o, a, t, np)], axis=-2)


def matrix_from_oat_one(o_deg: float, a_deg: float, t_deg: float) -> FloatArray:
    """`matrices_from_oat` of one (O, A, T), shape (3, 3) (the same formula, on floats)."""
    return np.array(_zyz(math.radians(o_deg), math.radians(a_deg), math.radians(t_deg), _Floats))


def matrices_from_rpy(rpy_deg: ArrayLike) -> FloatArray:
    """(roll, pitch, yaw) ZYX in degrees (..., 3) -> `Rz(yaw) Ry(pitch) Rx(roll)` (..., 3, 3)."""
    roll, pitch, yaw = np.moveaxis(np.radians(np.asarray(rpy_deg, dtype=float)), -1, 0)
    return rotations_z(yaw) @ rotations_y(pitch) @ rotations_x(roll)


class _Floats:
    """The few numpy functions the extractions use, on Python floats (`math`): one pose
    without numpy's per-call overhead, through the same formulas as a batch."""

    hypot = staticmethod(math.hypot)
    arctan2 = staticmethod(math.atan2)
    cos = staticmethod(math.cos)
    sin = staticmethod(math.sin)
    sqrt = staticmethod(math.sqrt)

    @staticmethod
    def where(condition: bool, a: float, b: float) -> float:
        return a if condition else b


#: `r(i, j)`: element (i, j) of the rotation(s), an array (...) or a float
Element = Callable[[int, int], Any]


def _batch(rotation: ArrayLike) -> Element:
    r = np.asarray(rotation, dtype=float)
    return lambda i, j: r[..., i, j]


def _one(rotation: ArrayLike) -> Element:
    rows = np.asarray(rotation, dtype=float).reshape(3, 3).tolist()
    return lambda i, j: rows[i][j]


def _oat(r: Element, xp: Any) -> tuple[Any, Any, Any]:
    sin_a = xp.hypot(r(0, 2), r(1, 2))
    a = xp.arctan2(sin_a, r(2, 2))
    o = xp.where(sin_a < SINGULAR_EPS, 0.0, xp.arctan2(r(1, 2), r(0, 2)))
    co, so = xp.cos(o), xp.sin(o)
    t = xp.arctan2(co * r(1, 0) - so * r(0, 0), co * r(1, 1) - so * r(0, 1))
    return o, a, t


def _rpy(r: Element, xp: Any) -> tuple[Any, Any, Any]:
    cos_pitch = xp.hypot(r(0, 0), r(1, 0))
    pitch = xp.arctan2(-r(2, 0), cos_pitch)
    roll = xp.where(cos_pitch < SINGULAR_EPS, 0.0, xp.arctan2(r(2, 1), r(2, 2)))
    cr, sr = xp.cos(roll), xp.sin(roll)
    yaw = xp.arctan2(sr * r(0, 2) - cr * r(0, 1), cr * r(1, 1) - sr * r(1, 2))
    return roll, pitch, yaw


def _angle(r: Element, xp: Any) -> Any:
    axis_sin = xp.sqrt((r(2, 1) - r(1, 2)) ** 2 + (r(0, 2) - r(2, 0)) ** 2
                       + (r(1, 0) - r(0, 1)) ** 2)  # fmt: skip
    return xp.arctan2(axis_sin, r(0, 0) + r(1, 1) + r(2, 2) - 1.0)


def oat_angles(rotation: ArrayLike) -> FloatArray:
    """Kawasaki (O, A, T) in degrees of rotations (..., 3, 3), shape (..., 3).

    A in [0, 180], O and T in (-180, 180]. O and A come from the third column; T
    from row 2 of `Rz(-O) R = Ry(A) Rz(T)`, which is `(sin T, cos T, 0)` for every A.
    So T absorbs the rounding of O near the singularity and the angles rebuild R to
    rounding error even there. At `sin A < SINGULAR_EPS` only O +- T is defined and
    O is set to 0.
    """
    return np.degrees(np.stack(_oat(_batch(rotation), np), axis=-1))


def oat_angles_one(rotation: ArrayLike) -> tuple[float, float, float]:
    """`oat_angles` of one rotation (3, 3), as floats (the same formulas, on floats)."""
    o, a, t = _oat(_one(rotation), _Floats)
    return math.degrees(o), math.degrees(a), math.degrees(t)


def rpy_angles(rotation: ArrayLike) -> FloatArray:
    """(roll, pitch, yaw) ZYX in degrees of rotations (..., 3, 3), shape (..., 3).

    Pitch in [-90, 90], roll and yaw in (-180, 180]. Roll and pitch come from the
    third row; yaw from column 2 of `R Rx(-roll) = Rz(yaw) Ry(pitch)`, which is
    `(-sin yaw, cos yaw, 0)` for every pitch (exact at pitch +-90 too). At
    `cos pitch < SINGULAR_EPS` roll is set to 0.
    """
    return np.degrees(np.stack(_rpy(_batch(rotation), np), axis=-1))


def rpy_angles_one(rotation: ArrayLike) -> tuple[float, float, float]:
    """`rpy_angles` of one rotation (3, 3), as floats (the same formulas, on floats)."""
    roll, pitch, yaw = _rpy(_one(rotation), _Floats)
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def rotation_angles_deg(rotation: ArrayLike) -> FloatArray:
    """Angles of rotations (..., 3, 3) in degrees, [0, 180], shape (...).

    From the axis sine and the trace with atan2, so accurate near 0 and 180 (acos of
    the trace is not). No singularity; the axis is not returned.
    """
    return np.asarray(np.degrees(_angle(_batch(rotation), np)))


def rotation_angle_one_deg(rotation: ArrayLike) -> float:
    """`rotation_angles_deg` of one rotation (3, 3), as a float."""
    return math.degrees(_angle(_one(rotation), _Floats))
