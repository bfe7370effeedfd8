"""Rigid transforms and the two Euler conventions the cell speaks.

Convention (docs/solver.md): `T_XY` maps coordinates in frame {Y} to frame {X},
`p_X = R_XY p_Y + t_XY`; the columns of `R_XY` are {Y}'s axes written in {X}.
Translations in mm, angles in degrees at the edges, radians inside.

- Kawasaki O-A-T: Z-Y-Z Euler, `R = Rz(O) Ry(A) Rz(T)` (intrinsic), the angles of
  `TRANS(x, y, z, o, a, t)` in the AS language.
- Roll-pitch-yaw: Z-Y-X, `R = Rz(yaw) Ry(pitch) Rx(roll)`, i.e. rotations about
  the fixed axes x, then y, then z (seed paper eqs 20-22, read correctly).

The conventions and their singularities are written once, batched, in
`cellctl.transform_batch`; this module is the single-pose face of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from cellctl.transform_batch import (
    FloatArray,
    matrices_from_rpy,
    matrix_from_oat_one,
    oat_angles_one,
    rotation_angle_one_deg,
    rotations_x,
    rotations_y,
    rotations_z,
    rpy_angles_one,
)


class Oat(NamedTuple):
    """A pose as Kawasaki `TRANS(x, y, z, o, a, t)`: mm and degrees."""

    x: float
    y: float
    z: float
    o: float
    a: float
    t: float


class Rpy(NamedTuple):
    """A pose as translation plus roll-pitch-yaw (ZYX): mm and degrees."""

    x: float
    y: float
    z: float
    roll: float
    pitch: float
    yaw: float


def rot_x(angle_rad: float) -> FloatArray:
    """Active rotation about x by `angle_rad`, shape (3, 3)."""
    return rotations_x(angle_rad)


def rot_y(angle_rad: float) -> FloatArray:
    """Active rotation about y by `angle_rad`, shape (3, 3)."""
    return rotations_y(angle_rad)


def rot_z(angle_rad: float) -> FloatArray:
    """Active rotation about z by `angle_rad`, shape (3, 3)."""
    return rotations_z(angle_rad)


def rotation_angle_deg(rotation: ArrayLike) -> float:
    """Angle of one rotation matrix in degrees, [0, 180]."""
    return rotation_angle_one_deg(rotation)


@dataclass(frozen=True, eq=False)
class Transform:
    """A rigid transform `T_XY`: rotation (3, 3) and translation (3,) in mm."""

    rotation: FloatArray
    translation: FloatArray

    def __post_init__(self) -> None:
        r = np.array(self.rotation, dtype=float).reshape(3, 3)
        t = np.array(self.translation, dtype=float).reshape(3)
        r.flags.writeable = False
        t.flags.writeable = False
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @classmethod
    def identity(cls) -> Transform:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: ArrayLike) -> Transform:
        """From a homogeneous (4, 4) matrix; the bottom row is not checked."""
        m = np.asarray(matrix, dtype=float)
        return cls(m[:3, :3], m[:3, 3])

    @classmethod
    def from_translation(cls, x: float, y: float, z: float) -> Transform:
        return cls(np.eye(3), np.array([x, y, z], dtype=float))

    @classmethod
    def from_oat(cls, x: float, y: float, z: float, o: float, a: float, t: float) -> Transform:
        """From Kawasaki `TRANS(x, y, z, o, a, t)` (mm, degrees)."""
        return cls(matrix_from_oat_one(o, a, t), np.array([x, y, z], dtype=float))

    @classmethod
    def from_rpy(
        cls, x: float, y: float, z: float, roll: float, pitch: float, yaw: float
    ) -> Transform:
        """From translation (mm) and roll-pitch-yaw ZYX (degrees)."""
        return cls(matrices_from_rpy((roll, pitch, yaw)), np.array([x, y, z], dtype=float))

    def matrix(self) -> FloatArray:
        """The homogeneous (4, 4) matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def __matmul__(self, other: Transform) -> Transform:
        """`T_XY @ T_YZ = T_XZ`."""
        return Transform(
            self.rotation @ other.rotation, self.rotation @ other.translation + self.translation
        )

    def inverse(self) -> Transform:
        """`T_XY -> T_YX`, using R^T (exact for a rotation)."""
        rt = self.rotation.T
        return Transform(rt, -(rt @ self.translation))

    def apply(self, points: ArrayLike) -> FloatArray:
        """Map points of shape (..., 3) given in {Y} to {X}."""
        p = np.asarray(points, dtype=float)
        return p @ self.rotation.T + self.translation

    def to_oat(self) -> Oat:
        """As Kawasaki `TRANS(x, y, z, o, a, t)`; A in [0, 180], O and T in (-180, 180]."""
        x, y, z = self.translation.tolist()
        return Oat(x, y, z, *oat_angles_one(self.rotation))

    def to_rpy(self) -> Rpy:
        """As roll-pitch-yaw ZYX; pitch in [-90, 90], roll and yaw in (-180, 180]."""
        x, y, z = self.translation.tolist()
        return Rpy(x, y, z, *rpy_angles_one(self.rotation))

    def rotation_angle_deg(self) -> float:
        return rotation_angle_deg(self.rotation)

    def distance_to(self, other: Transform) -> tuple[float, float]:
        """(translation distance in mm, rotation angle between them in degrees)."""
        dt = math.dist(self.translation.tolist(), other.translation.tolist())
        return dt, rotation_angle_deg(self.rotation.T @ other.rotation)

    def to_list(self) -> list[list[float]]:
        """The (4, 4) matrix as nested lists, for JSON and the recording."""
        return [[float(v) for v in row] for row in self.matrix()]

    @classmethod
    def from_list(cls, rows: list[list[float]]) -> Transform:
        return cls.from_matrix(np.array(rows, dtype=float))

    def __repr__(self) -> str:
        x, y, z, o, a, t = self.to_oat()
        return f"Transform(TRANS({x:.3f}, {y:.3f}, {z:.3f}, {o:.3f}, {a:.3f}, {t:.3f}))"


# --- rotation vectors (axis times angle), batched: the closed loop's small errors ---------


def rotation_vectors(rotation: ArrayLike) -> FloatArray:
    """Rotation vectors (axis * angle, radians) of rotations (..., 3, 3), shape (..., 3).

    The log map; accurate near 0 (atan2 angle, sin-normalised axis). Near 180 degrees
    the axis comes from the symmetric part; closed-loop errors are far from there.
    """
    r = np.asarray(rotation, dtype=float)
    vee = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                    r[..., 1, 0] - r[..., 0, 1]], axis=-1)  # fmt: skip
    sin2 = np.linalg.norm(vee, axis=-1)  # 2 sin(angle)
    angle = np.arctan2(sin2, r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(sin2 > 1e-12, angle / sin2, 0.5)
    out = vee * scale[..., None]
    near_pi = np.pi - angle < 1e-6
    if np.any(near_pi):
        sym = (r + np.eye(3)) / 2.0
        col = np.take_along_axis(sym, np.argmax(np.linalg.norm(sym, axis=-2), axis=-1)[
            ..., None, None].repeat(3, axis=-2), axis=-1)[..., 0]
        axis = col / np.linalg.norm(col, axis=-1, keepdims=True)
        out = np.where(near_pi[..., None], axis * angle[..., None], out)
    return np.asarray(out)


def rotations_from_vectors(vectors: ArrayLike) -> FloatArray:
    """Rotations (..., 3, 3) of rotation vectors (..., 3) in radians (Rodrigues, the exp map)."""
    v = np.asarray(vectors, dtype=float)
    angle = np.linalg.norm(v, axis=-1)
    k = np.zeros((*v.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(angle > 1e-12, np.sin(angle) / angle, 1.0)
        b = np.where(angle > 1e-12, (1.0 - np.cos(angle)) / angle**2, 0.5)
    return np.asarray(np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k))
