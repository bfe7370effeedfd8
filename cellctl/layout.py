"""How well a marker layout can be labelled: spread and distance symmetries (docs/solver.md).

Pure numpy, below cellctl.config: it takes anything with `labels` and `points()` (a
MarkerModel), so config can use it in its validators without importing back up.
"""

from __future__ import annotations

import itertools
from typing import Protocol

import numpy as np


class MarkerLayout(Protocol):
    """Labels and their points (N, 3) in the same order: what a MarkerModel offers."""

    @property
    def labels(self) -> tuple[str, ...]: ...

    def points(self) -> np.ndarray: ...


def spread_ratio(points: np.ndarray) -> float:
    """s2/s1 of the centred points: 0 for collinear, ~1 for a well spread layout."""
    centred = points - points.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def min_distance(points: np.ndarray) -> float:
    """The smallest distance between two of the points (inf for fewer than two)."""
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    d[np.diag_indices(len(points))] = np.inf
    return float(d.min()) if len(points) else float("inf")


def layout_symmetries(model: MarkerLayout, tol_mm: float) -> list[dict[str, str]]:
    """Relabellings (label -> label, identity excluded) that some rigid motion realises.

    Every pairwise distance must be kept within `tol_mm`; for a non-planar layout the
    relabelling must also keep handedness (a mirror image is not a rigid motion).
    """
    labels = model.labels
    pts = model.points()
    n = len(labels)
    dist = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    found: list[list[int]] = []

    def extend(perm: list[int]) -> None:
        i = len(perm)
        if i == n:
            if perm != list(range(n)):
                found.append(list(perm))
            return
        for j in range(n):
            if j not in perm and all(
                abs(dist[i, k] - dist[j, perm[k]]) <= tol_mm for k in range(i)
            ):
                extend([*perm, j])

    extend([])
    centred = pts - pts.mean(axis=0)
    normal = np.linalg.svd(centred)[2][-1]
    planar = float(np.max(np.abs(centred @ normal))) <= tol_mm
    if not planar:
        quad = max(itertools.combinations(range(n), 4), key=lambda q: abs(_volume(pts, q)))
        sign = np.sign(_volume(pts, quad))
        found = [p for p in found if np.sign(_volume(pts, tuple(p[i] for i in quad))) == sign]
    return [{labels[i]: labels[j] for i, j in enumerate(p) if i != j} for p in found]


def _volume(pts: np.ndarray, quad: tuple[int, ...]) -> float:
    a, b, c, d = (pts[i] for i in quad)
    return float(np.linalg.det(np.array([b - a, c - a, d - a])))


def relabelling_text(mapping: dict[str, str]) -> str:
    """`{A: B, B: A}` -> "A<->B"; longer cycles as A->B->C->A."""
    parts, done = [], set()
    for start in mapping:
        if start in done:
            continue
        cycle = [start]
        while mapping[cycle[-1]] != start:
            cycle.append(mapping[cycle[-1]])
        done.update(cycle)
        parts.append("<->".join(cycle) if len(cycle) == 2 else "->".join([*cycle, start]))
    return ", ".join(parts)


def turns_over(model: MarkerLayout, mapping: dict[str, str]) -> bool:
    """Does the rigid motion realising a relabelling turn the body over (flip its up side)?

    The up side is the normal of a planar layout, else the model's z axis. A half turn
    about an axis in the marker plane turns it over; a turn about the normal does not.
    """
    labels = model.labels
    pts = model.points()
    perm = [labels.index(mapping.get(k, k)) for k in labels]
    p, q = pts - pts.mean(axis=0), pts[perm] - pts[perm].mean(axis=0)
    u, _, vt = np.linalg.svd(p.T @ q)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    normal = np.linalg.svd(p)[2][-1]
    if np.max(np.abs(p @ normal)) > 1e-6 * max(1.0, float(np.abs(p).max())):
        normal = np.array([0.0, 0.0, 1.0])
    return bool(normal @ rot @ normal < 0.0)


def symmetry_warning(where: str, noun: str, model: MarkerLayout, tol_mm: float) -> str | None:
    """What the cell does with a body of a symmetric layout (config warning), or None."""
    symmetries = layout_symmetries(model, tol_mm)
    if not symmetries:
        return None
    swaps = "; ".join(relabelling_text(s) for s in symmetries)
    text = (f"{where}: marker layout is ambiguous by distances alone ({swaps} keeps every "
            f"distance within {tol_mm:.1f} mm).")  # fmt: skip
    if any(turns_over(model, s) for s in symmetries):
        text += (
            f" A {noun} lying upside down cannot be told from one right way up by geometry: "
            f"the up prior (solver.up_axis) takes the swapped labels, the cell solves it as a "
            f"right-way-up {noun} turned a half turn about an axis through its origin in the "
            "marker plane, and moves there with no fault (a work area cannot catch it: the "
            "origin is the same)."
        )
    if any(not turns_over(model, s) for s in symmetries):
        text += (" A turn about the marker plane's normal keeps the layout too: every window "
                 "is refused as ambiguous (MARKERS_INVALID).")  # fmt: skip
    return text + (" A scalene layout, or a fourth marker off the marker plane, removes it "
                   "(an upside-down body is then refused as MARKERS_INVALID).")  # fmt: skip
