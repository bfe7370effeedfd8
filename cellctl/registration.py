"""Rigid registration of labelled markers to their model: body pose in the camera frame.

Two methods (docs/solver.md, "The chain"):

- `kabsch`: least-squares rigid fit (Kabsch/Umeyama by SVD, reflection fixed so
  det R = +1). The maximum-likelihood pose under isotropic noise; uses every marker.
- `paper`: the seed paper's frame constructions, with eq 11 corrected. Points come
  in role order: 3 points are the valve's A, B, C (x = B-A, z = (A-C) x (B-C),
  origin (A+B)/2); 4 points are the rod's D, E, F, G (x = E-D, z = x x (G-F),
  origin (D+E)/2); y = z x x in both. The same construction is applied to the model
  points, so ball centres above the body origin (the rod's h) or off-axis markers
  are accounted for exactly: `T_C_body = T_C_built T_body_built^-1`.

Everything is batched over a leading axis for replay speed; a pose that cannot be
determined (collinear or coincident points, non-finite input) comes out as NaN in
the batch functions, and as `MarkersInvalid` from `register`.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cellctl.faults import MarkersInvalid
from cellctl.transform import Transform

FloatArray = NDArray[np.float64]
Method = Literal["kabsch", "paper"]

#: A construction axis shorter than this fraction of the marker spread is degenerate.
_DEGENERATE = 1e-9
#: Below this many matrices `_det` uses np.linalg.det.
_SMALL_BATCH = 64


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """Cross product over the last axis; several times faster than np.cross on small arrays."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _unit(v: FloatArray, scale: FloatArray) -> FloatArray:
    """v / |v|, NaN where |v| is negligible against `scale` (degenerate construction)."""
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > _DEGENERATE * scale, v / norm, np.nan)


def _det(m: FloatArray) -> FloatArray:
    """Determinants of (..., 3, 3), for the sign of orthogonal matrices' (+-1, far from 0):
    by cofactors in a large batch (ten times cheaper there than np.linalg.det's LU), by
    np.linalg.det in a small one (its fixed cost is lower)."""
    if m.size < 9 * _SMALL_BATCH:
        return np.asarray(np.linalg.det(m))
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    return np.asarray(a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g))


def kabsch_batch(
    model: ArrayLike, measured: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Least-squares `(R (..., 3, 3), t (..., 3), s (..., 3))` with `measured ~ R model + t`.

    `model` (M, 3) or (..., M, 3) broadcasts against `measured` (..., M, 3). `s` are
    the singular values of the cross-covariance, descending: how well the rotation
    is determined. For a rigid copy `sqrt(s2 / s1)` is the points' spread ratio.
    """
    p = np.asarray(model, dtype=float)
    q = np.asarray(measured, dtype=float)
    cp = p.sum(axis=-2) * (1.0 / p.shape[-2])
    cq = q.sum(axis=-2) * (1.0 / q.shape[-2])
    h = np.matmul(np.swapaxes(p - cp[..., None, :], -1, -2), q - cq[..., None, :])
    if not np.isfinite(h.sum()):  # rare: find the rows that are not finite
        finite = np.isfinite(h).all(axis=(-2, -1))
        h = np.where(finite[..., None, None], h, 0.0)
    else:
        finite = None
    u, s, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, -1, -2)
    ut = np.swapaxes(u, -1, -2)
    # Reflection fix: flip the least singular direction when det(V U^T) = -1. h is finite
    # (non-finite rows zeroed above), so d is +-1 to rounding, never NaN or 0: copysign is
    # the sign.
    d = _det(v @ ut)
    v[..., :, 2] *= np.copysign(1.0, d)[..., None]
    r = v @ ut
    # Rank < 2 (collinear or coincident points): the rotation is not determined.
    ok = s[..., 1] > _DEGENERATE * np.maximum(s[..., 0], 1e-300)
    if finite is not None:
        ok &= finite
    if not ok.all():
        r = np.where(ok[..., None, None], r, np.nan)
    t = cq - np.matmul(r, cp[..., None])[..., 0]
    return r, t, s


def _paper_frame(points: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The paper's construction on role-ordered points (..., 3 or 4, 3) -> (R, origin)."""
    p0, p1 = points[..., 0, :], points[..., 1, :]
    spread = np.linalg.norm(points - points.mean(axis=-2, keepdims=True), axis=-1).max(
        axis=-1, keepdims=True
    )
    x = _unit(p1 - p0, spread)
    if points.shape[-2] == 3:  # valve A, B, C: eqs 2-5
        c = points[..., 2, :]
        z = _unit(_cross(p0 - c, p1 - c), spread * spread)
    else:  # rod D, E, F, G: eqs 8-11, with eq 11 as x cross y (right-handed)
        z = _unit(_cross(x, points[..., 3, :] - points[..., 2, :]), spread)
    y = _cross(z, x)
    return np.stack([x, y, z], axis=-1), 0.5 * (p0 + p1)


def paper_batch(model: ArrayLike, measured: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """The paper's construction as `(R, t)`; points in role order (A, B, C or D, E, F, G)."""
    p = np.asarray(model, dtype=float)
    q = np.asarray(measured, dtype=float)
    if p.shape[-2] not in (3, 4):
        raise ValueError(f"the paper's construction takes 3 or 4 markers, got {p.shape[-2]}")
    r_built_c, o_c = _paper_frame(q)  # T_C_built
    r_built_m, o_m = _paper_frame(p)  # T_body_built
    # T_C_body = T_C_built @ T_body_built^-1
    r = r_built_c @ np.swapaxes(r_built_m, -1, -2)
    t = o_c - np.einsum("...ij,...j->...i", r, o_m)
    return r, t


def residuals_batch(
    model: ArrayLike, measured: ArrayLike, rotation: FloatArray, translation: FloatArray
) -> FloatArray:
    """|R m + t - q| per marker, shape (..., M)."""
    p = np.asarray(model, dtype=float)
    q = np.asarray(measured, dtype=float)
    diff = np.matmul(p, np.swapaxes(rotation, -1, -2)) + translation[..., None, :] - q
    return np.asarray(np.sqrt((diff * diff).sum(axis=-1)))


def register_batch(
    model: ArrayLike, measured: ArrayLike, method: Method = "kabsch"
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Poses `T_C_body` of many labelled marker sets at once: `(R (B,3,3), t (B,3), res (B,M))`.

    `measured` is (B, M, 3) in model order (role order for `paper`); `model` is (M, 3)
    or (B, M, 3). Undeterminable poses are NaN rows, never an exception.
    """
    q = np.asarray(measured, dtype=float)
    p = np.asarray(model, dtype=float)
    if q.ndim < 2 or q.shape[-1] != 3 or p.shape[-2:] != q.shape[-2:]:
        raise ValueError(f"model {p.shape} and measured {q.shape} must both be (..., M, 3)")
    r, t = kabsch_batch(p, q)[:2] if method == "kabsch" else paper_batch(p, q)
    return r, t, residuals_batch(p, q, r, t)


def register(
    model_points: ArrayLike, measured: ArrayLike, method: Method = "kabsch"
) -> tuple[Transform, FloatArray]:
    """`T_C_body` of one labelled marker set and the residual of each marker (mm).

    Raises MarkersInvalid for shapes that do not match, fewer than 3 markers,
    non-finite coordinates, or a layout whose pose is not determined.
    """
    p = np.asarray(model_points, dtype=float)
    q = np.asarray(measured, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or q.shape != p.shape:
        raise MarkersInvalid(
            f"registration needs model and measured points of the same shape (M, 3), "
            f"got {p.shape} and {q.shape}"
        )
    if p.shape[0] < 3:
        raise MarkersInvalid(f"registration needs at least 3 markers, got {p.shape[0]}")
    if not (np.isfinite(p).all() and np.isfinite(q).all()):
        raise MarkersInvalid("registration: non-finite marker coordinates")
    r, t, res = register_batch(p, q[None], method)
    if not np.isfinite(r).all():
        raise MarkersInvalid("registration: the markers are collinear or coincident")
    return Transform(r[0], t[0]), res[0]
