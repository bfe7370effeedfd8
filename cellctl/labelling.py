"""Labelling: which unlabelled, unordered mocap point is which model marker.

One frame (`label_frames`): an interpretation tree (docs/solver.md, "Marker
labelling") extends a partial assignment only by a point whose distances to every
point already assigned match the model within the labelling tolerance `tol`
(`SolverConfig.labelling_tolerance`), so strays drop out. Every complete
assignment is fitted (Kabsch, one batched call) and kept only if

- the labelled points are not near-collinear (s2/s1 >= solver.collinear_ratio),
- no marker residual exceeds `tol`, and the residual sum of squares is within the
  chi-square bound for the number of markers (`rms_limit`: a true frame is dropped
  with probability FALSE_DROP_RATE),
- the body z axis is within solver.max_tilt_deg of solver.up_axis (the up prior:
  it resolves mirror layouts such as A/B or D/E swapped, which flip z),
- the body origin lies in the work area, when one is given.

More than one physically different pose surviving is "ambiguous". Two points closer
than `2 tol` refuse the frame: either could be taken for the same ball (a ghost,
a duplicate or a merged marker).

A window of frames (`label_body`) labels one known body: one frame fully, then the
others by carrying its labels to the nearest points (checked like a full labelling),
falling back to the tree for a frame where that fails. The frames that agree are
averaged; what the body consumed in each frame is returned as indices, so the next
body (the tool markers, then the casting) is labelled among what is left
(`leftover_points`), and `second_instance` refuses a window whose leftovers could be
a second copy of the body. Every refusal is a MarkersInvalid whose reason says what
was wrong; no numpy error escapes.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cellctl.config import MarkerModel, SolverConfig
from cellctl.faults import MarkersInvalid
from cellctl.layout import spread_ratio
from cellctl.registration import FloatArray, kabsch_batch, residuals_batch

BoolArray = NDArray[np.bool_]
_A = TypeVar("_A", bound=NDArray[Any])
IntArray = NDArray[np.intp]
#: a Kabsch fit checked: R_C_body (3, 3), t_C_body (3,), residuals (M,), why refused or None
Fit = tuple[FloatArray, FloatArray, FloatArray, str | None]

#: Probability that the residual test drops a true frame (chi-square bound, per frame).
FALSE_DROP_RATE = 1e-6
#: Give up on a frame whose points allow more complete labellings than this.
MAX_CANDIDATES = 64
#: ... or whose interpretation tree grows beyond this many nodes (many strays).
MAX_TREE_NODES = 20000
#: A frame with more points than this is refused before any O(N^2) work.
MAX_POINTS = 256
#: Two points closer than this many labelling tolerances could both pass for one ball.
GHOST_TOLERANCES = 2.0
#: Up to this many points a frame's masks are int64 bitsets (beyond, Python ints).
INT_MASK_POINTS = 62
#: `label_bodies` carries at most this many marker-to-point distances in one array.
BATCH_DISTANCES = 1 << 18


class SecondBody(MarkersInvalid):
    """A frame holds two complete, disjoint copies of the body: two castings of one recipe
    are in view, so whichever is labelled may be the wrong one."""


@dataclass(frozen=True)
class RejectedFrame:
    """A frame of a window left out of the average, and why."""

    frame: int
    reason: str

    def __str__(self) -> str:
        return f"frame {self.frame}: {self.reason}"


@dataclass(frozen=True)
class Region:
    """An axis-aligned box of a frame {W} (e.g. the home tool frame {R0}), given in {C}:
    where a body's origin must lie. `rotation`, `translation` are T_C_W; bounds in mm."""

    rotation: FloatArray
    translation: FloatArray
    low: FloatArray
    high: FloatArray

    def contains(self, points_c: FloatArray) -> BoolArray:
        """Points (..., 3) in {C} -> (...) bool, inside the box."""
        w = (points_c - self.translation) @ self.rotation
        return np.asarray(((w >= self.low) & (w <= self.high)).all(axis=-1))

    def distance(self, points_c: FloatArray) -> FloatArray:
        """Points (..., 3) in {C} -> (...) distance (mm) to the box, 0 inside."""
        w = (points_c - self.translation) @ self.rotation
        gap = np.maximum(np.maximum(self.low - w, w - self.high), 0.0)
        return np.asarray(np.sqrt((gap * gap).sum(axis=-1)))


@dataclass(frozen=True, eq=False)
class Labelled:
    """One frame's points matched to a model: `points[i]` is marker `labels[i]`."""

    labels: tuple[str, ...]
    #: (M, 3) in model order, mm in {C}
    points: FloatArray
    #: index in the frame of each labelled point
    indices: tuple[int, ...]
    #: Kabsch fit of this frame alone: R_C_body, its z axis is what the up prior checked
    rotation: FloatArray
    residuals: FloatArray
    strays: int


@dataclass(frozen=True, eq=False)
class Leftovers:
    """The points of a window's used frames that no known body consumed."""

    #: the window's frame index of each row
    frames: tuple[int, ...]
    #: (U, N, 3), NaN where there is no point left
    points: FloatArray
    #: frames (not used) refused because they held two complete copies of the body
    second_bodies: tuple[int, ...] = ()

    def frame_points(self) -> list[FloatArray]:
        """Each row's points: label the next known body among these (the tool first, then
        the casting); what that labels indexes these arrays."""
        return [p[~np.isnan(p[:, 0])] for p in self.points]


@dataclass(frozen=True, eq=False)
class Averaged:
    """One body labelled over a window: its points averaged over the frames that agree."""

    labels: tuple[str, ...]
    #: (M, 3) mean of the used frames, model order
    points: FloatArray
    #: the frames averaged, ascending
    used: tuple[int, ...]
    frames_total: int
    #: the frames left out, ascending, with why
    rejected: tuple[RejectedFrame, ...]
    #: per frame, the indices of the points labelled as this body (() when none)
    consumed: tuple[tuple[int, ...], ...]
    #: the used frames' points this body did not consume
    leftovers: Leftovers = field(default_factory=lambda: Leftovers((), np.zeros((0, 0, 3))))
    #: the fit of `points` (R, t, residuals, problem) when the labelling made it already
    fit: Fit | None = None
    #: frames refused because they held two complete copies of the body (SecondBody)
    second_bodies: tuple[int, ...] = ()

    @property
    def frames_used(self) -> int:
        return len(self.used)


@dataclass(frozen=True)
class Body:
    """A known body to label: its model and the numbers its checks use, derived once."""

    labels: tuple[str, ...]
    model: FloatArray
    tol: float
    rms_limit: float
    up: FloatArray
    max_tilt_deg: float
    collinear_ratio: float
    area: Region | None

    #: the model's distinct pairwise distances (P,), upper triangle order
    pair_distances: FloatArray
    #: the largest distance of a marker from the model origin (mm)
    radius: float

    #: the model's pairwise distances (M, M)
    distances: FloatArray
    min_cos_tilt: float
    #: `up` times the sign of the z of the first three markers' normal in the model
    up_facing: tuple[float, float, float]

    @classmethod
    def of(cls, model: MarkerModel, cfg: SolverConfig, tolerance_mm: float = 0.0,
           area: Region | None = None) -> Body:  # fmt: skip
        """`tolerance_mm`: the casting tolerance (0 for the rod); `area`: where the body's
        origin must lie (None: anywhere)."""
        body = _body(tuple(model.markers.items()), cfg.labelling_tolerance(tolerance_mm),
                     rms_limit(len(model.markers), cfg.marker_sigma, tolerance_mm),
                     cfg.up_axis, cfg.max_tilt_deg, cfg.collinear_ratio)  # fmt: skip
        return body if area is None else replace(body, area=area)


@functools.lru_cache(maxsize=256)
def _body(markers: tuple[tuple[str, tuple[float, float, float]], ...], tol: float,
          limit: float, up_axis: tuple[float, float, float], max_tilt_deg: float,
          collinear_ratio: float) -> Body:  # fmt: skip
    """A Body without a work area, remembered: a cell solves the same few bodies every
    cycle, and the arrays are never written (Body is frozen, its arrays read only)."""
    labels = tuple(k for k, _ in markers)
    coords = [c for _, c in markers]
    n = len(coords)
    model = np.array(coords, dtype=float)
    distances = _distances(model)
    pairs = distances[_pairs(n)]
    norm = math.hypot(*up_axis)
    up = np.array([v / norm for v in up_axis])
    for array in (model, distances, pairs, up):
        array.flags.writeable = False
    (x0, y0, _), (x1, y1, _), (x2, y2, _) = coords[:3]
    facing = math.copysign(1.0, (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0))
    return Body(labels, model, tol, limit, up, max_tilt_deg, collinear_ratio, None, pairs,
                max(math.hypot(*c) for c in coords), distances,
                math.cos(math.radians(max_tilt_deg)),
                (facing * up_axis[0] / norm, facing * up_axis[1] / norm,
                 facing * up_axis[2] / norm))  # fmt: skip


@functools.cache
def _pairs(n: int) -> tuple[IntArray, IntArray]:
    """Index pairs i < j of n points (np.triu_indices, remembered)."""
    i, j = np.triu_indices(n, k=1)
    return i, j


def _stack(arrays: list[_A]) -> _A:
    """np.stack, without its cost for the one array of a single window."""
    return arrays[0][None] if len(arrays) == 1 else np.stack(arrays)  # type: ignore[return-value]


def _mean(points: FloatArray) -> FloatArray:
    """Mean over the first axis (one reduction; np.mean's wrapper costs more here)."""
    return np.asarray(points.sum(axis=0) * (1.0 / len(points)))


# --- the chi-square bound of the residual -------------------------------------------


def chi2_sf(x: float, dof: int) -> float:
    """P(X > x) for X chi-square with `dof` degrees of freedom (closed form, dof >= 1)."""
    h = x / 2.0
    if dof % 2 == 0:
        term = total = 1.0
        for i in range(1, dof // 2):
            term *= h / i
            total += term
        return math.exp(-h) * total
    total = math.erfc(math.sqrt(h))
    term = math.sqrt(h) * math.exp(-h) / math.gamma(1.5)
    for i in range(1, (dof - 1) // 2 + 1):
        total += term
        term *= h / (i + 0.5)
    return total


@functools.cache
def chi2_quantile(p_exceed: float, dof: int) -> float:
    """The x with P(X > x) = p_exceed, X chi-square with `dof` degrees of freedom."""
    lo, hi = 0.0, 10.0 * dof + 200.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if chi2_sf(mid, dof) > p_exceed else (lo, mid)
    return hi


def rms_limit(markers: int, sigma: float, tolerance_mm: float = 0.0) -> float:
    """The RMS residual a fit of `markers` markers may have (mm).

    Under isotropic noise sigma the residual sum of squares of a rigid fit is
    sigma^2 chi-square with 3M - 6 degrees of freedom; the bound is its quantile at
    FALSE_DROP_RATE, as an RMS, plus the casting tolerance (which is not noise).
    """
    dof = max(1, 3 * markers - 6)
    return sigma * math.sqrt(chi2_quantile(FALSE_DROP_RATE, dof) / markers) + tolerance_mm


# --- one frame: the interpretation tree -----------------------------------------------


@dataclass
class _Frame:
    """Work in progress for one frame: its points and complete candidate assignments."""

    points: FloatArray
    candidates: list[tuple[int, ...]]
    error: MarkersInvalid | None = None


def _as_points(frame: ArrayLike) -> FloatArray:
    try:
        pts = np.asarray(frame, dtype=float)
    except (TypeError, ValueError) as err:
        raise MarkersInvalid(f"points are not a list of [x, y, z] numbers ({err})") from None
    if pts.size == 0:
        return np.zeros((0, 3))
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise MarkersInvalid(f"points must be a list of [x, y, z], got shape {pts.shape}")
    if len(pts) > MAX_POINTS:
        raise MarkersInvalid(f"{len(pts)} points in one frame, more than {MAX_POINTS}")
    if not np.isfinite(pts.sum()):
        bad = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise MarkersInvalid(f"point {bad} has a non-finite coordinate {pts[bad]}")
    return pts


def _distances(points: FloatArray) -> FloatArray:
    """Pairwise distances of points (..., N, 3) -> (..., N, N)."""
    diff = points[..., :, None, :] - points[..., None, :, :]
    return np.asarray(np.sqrt(np.einsum("...ijk,...ijk->...ij", diff, diff)))


def _ghost_problem(d: FloatArray, tol: float) -> str | None:
    """Two points closer than GHOST_TOLERANCES tol: either could pass for the same ball."""
    radius = GHOST_TOLERANCES * tol
    if np.count_nonzero(d < radius) <= len(d):  # only the diagonal
        return None
    close = np.triu(d < radius, k=1)
    i, j = (int(v) for v in np.argwhere(close)[0])
    return (
        f"points {i} and {j} are {d[i, j]:.2f} mm apart, within {GHOST_TOLERANCES:g}x the "
        f"labelling tolerance ({radius:.2f} mm): a ghost, duplicate or merged marker"
    )


@functools.cache
def _bit_weights(n: int) -> NDArray[np.int64]:
    """2**i for points i < n (n <= INT_MASK_POINTS): a boolean row `@` it is its bitset."""
    weights = np.left_shift(1, np.arange(n, dtype=np.int64))
    weights.flags.writeable = False
    return weights


def _masks(d: FloatArray, dm: FloatArray, tol: float) -> list[list[list[int]]]:
    """`masks[k][i][a]`: bitset of the points whose distance to point a matches model
    distance |m_k - m_i| within tol."""
    n = len(d)
    ok = np.abs(d[None, None] - dm[:, :, None, None]) <= tol
    if n <= INT_MASK_POINTS:
        masks: list[list[list[int]]] = (ok @ _bit_weights(n)).tolist()
        return masks
    packed = np.packbits(ok, axis=-1, bitorder="little")  # Python ints of any width
    return [[[int.from_bytes(row.tobytes(), "little") for row in rows] for rows in pair]
            for pair in packed]  # fmt: skip


def _tree(
    masks: list[list[list[int]]], n: int, m: int, allow_missing: bool = False
) -> tuple[list[tuple[int, ...]], tuple[int, ...]]:
    """Depth-first interpretation tree over bitsets of compatible points.

    Returns the complete assignments (point index per model marker) and the partial
    one matching the most markers. With `allow_missing` a marker may also stay
    unassigned (-1): that search is only run to say which markers are missing.
    """
    complete: list[tuple[int, ...]] = []
    best: tuple[int, ...] = ()
    best_count = 0
    stack: list[tuple[tuple[int, ...], int]] = [((), 0)]
    nodes = 0
    while stack and len(complete) <= MAX_CANDIDATES:
        partial, used = stack.pop()
        k = len(partial)
        count = used.bit_count()
        if count > best_count:
            best, best_count = partial, count
        if k == m:
            if count == m:
                complete.append(partial)
            continue
        allowed = ((1 << n) - 1) & ~used
        for i, a in enumerate(partial):
            if a >= 0:
                allowed &= masks[k][i][a]
        if allow_missing:
            stack.append(((*partial, -1), used))
        while allowed:
            low = allowed & -allowed
            stack.append(((*partial, low.bit_length() - 1), used | low))
            allowed ^= low
        nodes += 1
        if nodes > MAX_TREE_NODES:
            raise MarkersInvalid(
                f"{n} points: too many ways to match them to the model (strays?); "
                f"gave up after {MAX_TREE_NODES} tree nodes"
            )
    if len(complete) > MAX_CANDIDATES:
        raise MarkersInvalid(
            f"{n} points allow more than {MAX_CANDIDATES} labellings (strays or a "
            "highly symmetric layout)"
        )
    return complete, best


def _no_match_reason(
    points: FloatArray, labels: tuple[str, ...], masks: list[list[list[int]]],
    collinear_ratio: float,
) -> str:  # fmt: skip
    """Why no complete labelling exists: which markers are missing (and a degenerate cloud).

    Of a mirror pair (A/B, D/E) the missing one cannot be told by distances: either
    may be named.
    """
    _, best = _tree(masks, len(points), len(labels), allow_missing=True)
    found = [lab for lab, i in zip(labels, best, strict=False) if i >= 0]
    if len(found) <= 1:
        reason = f"no two of the {len(points)} points are at a model distance (wrong body?)"
    else:
        missing = [lab for lab in labels if lab not in found]
        reason = (
            f"marker(s) {', '.join(missing)} not found among {len(points)} points "
            f"(matched {', '.join(found)} only)"
        )
    if len(points) == len(labels) and spread_ratio(points) < collinear_ratio:
        reason += f"; the {len(points)} points are near-collinear"
    return reason


def _prepare(frame: ArrayLike, body: Body, dm: FloatArray) -> _Frame:
    """Validate one frame and run its interpretation tree."""
    try:
        pts = _as_points(frame)
        labels, m = body.labels, len(body.labels)
        if len(pts) < m:
            raise MarkersInvalid(
                f"{len(pts)} points, the model needs {m} ({', '.join(labels)}): marker(s) missing"
            )
        d = _distances(pts)
        ghost = _ghost_problem(d, body.tol)
        if ghost is not None:
            raise MarkersInvalid(ghost)
        masks = _masks(d, dm, body.tol)
        candidates, _ = _tree(masks, len(pts), m)
        if not candidates:
            raise MarkersInvalid(_no_match_reason(pts, labels, masks, body.collinear_ratio))
    except MarkersInvalid as err:
        return _Frame(np.zeros((0, 3)), [], err.as_value())
    return _Frame(pts, candidates)


def _fit(body: Body, measured: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray,
                                                   _Problems]:  # fmt: skip
    """Kabsch fits of labelled sets (B, M, 3) and why each is refused (None: passes)."""
    rot, trans, spread = kabsch_batch(body.model, measured)
    res = residuals_batch(body.model, measured, rot, trans)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.sqrt(spread[:, 1] / spread[:, 0])  # NaN counts as degenerate
    return rot, trans, res, _Problems(body, rot, trans, res, ratio)


class _Problems(Sequence[str | None]):
    """Why each fit of a batch is refused (None: it passes), worded only when asked."""

    def __init__(self, body: Body, rotation: FloatArray, translation: FloatArray,
                 residuals: FloatArray, ratio: FloatArray) -> None:  # fmt: skip
        self.body, self.rotation, self.residuals, self.ratio = body, rotation, residuals, ratio
        self.rms = np.sqrt((residuals * residuals).sum(axis=-1) * (1.0 / residuals.shape[-1]))
        self.cos_tilt = rotation[..., :, 2] @ body.up
        self.worst = residuals.max(axis=-1)
        # NaN (an undetermined pose) fails every comparison, so it is refused
        passed = (ratio >= body.collinear_ratio) & (self.worst <= body.tol)
        passed &= (self.rms <= body.rms_limit) & (self.cos_tilt >= body.min_cos_tilt)
        if body.area is not None:
            passed &= body.area.contains(translation)
        self.passed: BoolArray = passed

    def __len__(self) -> int:
        return len(self.passed)

    @overload
    def __getitem__(self, b: int) -> str | None: ...
    @overload
    def __getitem__(self, b: slice) -> list[str | None]: ...
    def __getitem__(self, b: int | slice) -> str | list[str | None] | None:
        if isinstance(b, slice):
            return [self[i] for i in range(*b.indices(len(self)))]
        return None if self.passed[b] else self._reason(b)

    def _reason(self, b: int) -> str:
        body = self.body
        if not (self.ratio[b] >= body.collinear_ratio and np.isfinite(self.rotation[b]).all()):
            return (f"the markers are near-collinear (spread ratio {self.ratio[b]:.3f} < "
                    f"{body.collinear_ratio})")  # fmt: skip
        if not self.worst[b] <= body.tol:
            label = body.labels[int(np.argmax(self.residuals[b]))]
            return (f"marker {label} is {self.worst[b]:.2f} mm off the model "
                    f"(tolerance {body.tol:.2f} mm)")  # fmt: skip
        if not self.rms[b] <= body.rms_limit:
            return f"RMS residual {self.rms[b]:.2f} mm exceeds {body.rms_limit:.2f} mm"
        if not self.cos_tilt[b] >= body.min_cos_tilt:
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(self.cos_tilt[b])))))
            return (f"body z is {tilt:.1f} deg from up (solver.max_tilt_deg "
                    f"{body.max_tilt_deg}): upside down or mirror-labelled")  # fmt: skip
        return "the body's origin is outside solver.work_area"


def fit_checked(points: ArrayLike, body: Body) -> tuple[FloatArray, FloatArray, FloatArray,
                                                         str | None]:  # fmt: skip
    """Kabsch fit of labelled points (M, 3), model order: `(R_C_body, t_C_body, residuals,
    problem)`, the problem being why the labelling's checks refuse it (None: passes)."""
    rot, trans, res, problems = _fit(body, np.asarray(points, dtype=float)[None])
    return rot[0], trans[0], res[0], problems[0]


def _decide(frame: _Frame, body: Body, fit: tuple[FloatArray, FloatArray, FloatArray, _Problems],
            rows: list[int]) -> Labelled:  # fmt: skip
    """Pick the one surviving candidate of a frame, or say why there is none or several.

    `fit` is a batch of fits, `rows` the rows of this frame's candidates in it (in order);
    a refusal is worded only when it is the frame's answer.
    """
    rot, trans, res, problems = fit
    passed = problems.passed[rows].tolist()
    alive = [i for i, ok in enumerate(passed) if ok]
    if not alive:
        rms = np.nan_to_num(np.mean(res[rows] ** 2, axis=-1), nan=np.inf)
        reason = problems[rows[int(np.argmin(rms))]]
        raise MarkersInvalid(f"no labelling passes the checks: {reason}")
    chosen = alive[0]
    if len(alive) > 1:
        sq = (res[rows] ** 2).sum(axis=-1).tolist()
        order = sorted(alive, key=lambda i: sq[i])
        chosen = order[0]
        _check_one_pose(frame, body, order, (rot[rows], trans[rows], res[rows]))
    idx = frame.candidates[chosen]
    return Labelled(
        labels=body.labels,
        points=frame.points[list(idx)],
        indices=idx,
        rotation=rot[rows[chosen]],
        residuals=res[rows[chosen]],
        strays=len(frame.points) - len(body.labels),
    )


def _check_one_pose(
    frame: _Frame,
    body: Body,
    order: list[int],
    poses: tuple[FloatArray, FloatArray, FloatArray],
) -> None:
    """Several labellings survive: fine if they place the body alike, else ambiguous."""
    rot, trans, _ = poses
    chosen = order[0]
    placed = np.einsum("sij,mj->smi", rot[order], body.model) + trans[order][:, None, :]
    apart = np.linalg.norm(placed - placed[0], axis=-1).max(axis=-1)
    if (apart > body.tol).any():
        far = [o for o, a in zip(order, apart, strict=True) if a > body.tol]
        used = set(frame.candidates[chosen])
        # any disjoint copy among those placed apart, not only the first of them: one that
        # shares a point with the chosen labelling may come before a whole second casting
        other = next((o for o in far if not used & set(frame.candidates[o])), far[0])
        if not used & set(frame.candidates[other]):
            raise SecondBody(
                f"ambiguous: two complete copies of the body in one frame "
                f"({_describe(body.labels, frame.candidates[chosen])} and "
                f"{_describe(body.labels, frame.candidates[other])}, {apart.max():.0f} mm apart)"
            )
        raise MarkersInvalid(
            f"ambiguous: {_describe(body.labels, frame.candidates[chosen])} and "
            f"{_describe(body.labels, frame.candidates[other])} both fit, placing the body up "
            f"to {apart.max():.0f} mm apart; use a scalene layout or a fourth marker"
        )


def _describe(labels: tuple[str, ...], idx: tuple[int, ...]) -> str:
    return "{" + ", ".join(f"{lab}=p{i}" for lab, i in zip(labels, idx, strict=True)) + "}"


def _label_full(frames: Sequence[ArrayLike], body: Body) -> list[Labelled | MarkersInvalid]:
    """The interpretation tree on each frame; every candidate of every frame in one fit."""
    dm = body.distances
    work = [_prepare(f, body, dm) for f in frames]
    refused = [w.error for w in work if w.error is not None]
    if len(refused) == len(work):  # every frame refused by `_prepare`: nothing to fit
        return list(refused)
    pool = np.concatenate([np.zeros((0, 3)), *(w.points for w in work)])
    offsets = np.cumsum([0, *(len(w.points) for w in work)])
    index = [
        off + np.asarray(c) for w, off in zip(work, offsets, strict=False) for c in w.candidates
    ]
    measured = pool[np.array(index, dtype=int).reshape(-1, len(body.labels))]
    fit = _fit(body, measured)
    out: list[Labelled | MarkersInvalid] = []
    start = 0
    for w in work:
        if w.error is not None:
            out.append(w.error)
            continue
        rows = list(range(start, start + len(w.candidates)))
        start += len(w.candidates)
        try:
            out.append(_decide(w, body, fit, rows))
        except MarkersInvalid as err:
            out.append(err.as_value())
    return out


def label_frames(
    frames: Sequence[ArrayLike],
    model: MarkerModel,
    cfg: SolverConfig,
    tolerance_mm: float = 0.0,
    area: Region | None = None,
) -> list[Labelled | MarkersInvalid]:
    """Label each frame on its own (the full tree); a frame that fails yields its refusal."""
    return _label_full(frames, Body.of(model, cfg, tolerance_mm, area))


def label_frame(
    points: ArrayLike, model: MarkerModel, cfg: SolverConfig, tolerance_mm: float = 0.0,
    area: Region | None = None,
) -> Labelled:  # fmt: skip
    """Label one frame; raises MarkersInvalid (missing, ambiguous, degenerate, NaN, too few)."""
    result = label_frames([points], model, cfg, tolerance_mm, area)[0]
    if isinstance(result, MarkersInvalid):
        raise result
    return result


# --- a window: one body ---------------------------------------------------------------


def min_good_frames(total: int) -> int:
    """Frames that must label and agree out of `total`: a majority, ceil(K/2)."""
    return max(1, math.ceil(total / 2))


def _summary(failures: list[RejectedFrame]) -> str:
    counts = Counter(f.reason for f in failures)
    parts = [f"{n}x {reason}" if n > 1 else reason for reason, n in counts.most_common(3)]
    more = len(counts) - 3
    return "; ".join(parts) + (f"; and {more} other reason(s)" if more > 0 else "")


def _stacked(frames: Sequence[ArrayLike]) -> tuple[FloatArray, BoolArray] | None:
    """The window as one (K, N, 3) array of finite points and a (K, N) mask of real points
    (NaN-padded where frames differ in size); None when any frame is malformed, so that
    the per-frame path names what is wrong."""
    try:
        arr = np.asarray(frames, dtype=float)
    except ValueError:  # frames of different sizes (or not numbers)
        arr = np.zeros(0)
    except TypeError:
        return None
    if arr.ndim == 3 and arr.shape[-1] == 3:
        if arr.shape[1] > MAX_POINTS or not np.isfinite(arr.sum()):
            return None  # the per-frame path names what is wrong
        return arr, np.ones(arr.shape[:2], dtype=bool)
    try:
        parts = [np.asarray(f, dtype=float) for f in frames]
    except (TypeError, ValueError):
        return None
    if any(p.ndim != 2 or p.shape[1] != 3 or len(p) > MAX_POINTS for p in parts if p.size):
        return None
    arr = np.full((len(parts), max(len(p) for p in parts), 3), np.nan)
    for k, p in enumerate(parts):
        arr[k, : len(p)] = p.reshape(-1, 3)
    real = ~np.isnan(arr).all(axis=-1)
    if not np.isfinite(arr[real]).all():
        return None
    return arr, real


def _carry(reference: FloatArray, cloud: FloatArray,
           body: Body) -> tuple[IntArray, BoolArray]:  # fmt: skip
    """Labels of a reference frame carried to every frame by nearest neighbour.

    `cloud` is (..., K, N, 3), padded with inf, `reference` (..., M, 3). Returns per frame
    the point index of each marker (..., K, M) and whether the carry holds (..., K):
    each marker's nearest point is
    within tol of the reference, and no other point is within 3 tol of it (a ghost
    within 2 tol of the ball itself would be; the full labelling then decides).
    """
    diff = cloud[..., :, None, :, :] - reference[..., None, :, None, :]
    d2 = np.einsum("...j,...j->...", diff, diff)
    nearest = d2.argmin(axis=-1)
    within = d2.min(axis=-1) <= body.tol**2
    crowded = (d2 < (3.0 * GHOST_TOLERANCES / 2.0 * body.tol) ** 2).sum(axis=-1) > 1
    return nearest, (within & ~crowded).all(axis=-1)


@dataclass
class _Window:
    """Per frame of a window: the labelled points and their indices, or why not."""

    points: FloatArray  #: (K, M, 3)
    indices: IntArray  #: (K, M)
    labelled: BoolArray  #: (K,)
    failures: dict[int, str]
    #: frames refused because they hold two complete copies of the body (SecondBody)
    second_bodies: set[int] = field(default_factory=set)

    @classmethod
    def empty(cls, total: int, m: int) -> _Window:
        return cls(np.zeros((total, m, 3)), np.zeros((total, m), dtype=np.intp),
                   np.zeros(total, dtype=bool), {})  # fmt: skip

    def open(self) -> list[int]:
        """Frames neither labelled nor refused yet."""
        if self.labelled.all():
            return []
        return [k for k in np.flatnonzero(~self.labelled).tolist() if k not in self.failures]

    def put(self, k: int, outcome: Labelled | MarkersInvalid) -> None:
        if isinstance(outcome, MarkersInvalid):
            self.failures[k] = outcome.reason
            if isinstance(outcome, SecondBody):
                self.second_bodies.add(k)
        else:
            self.points[k], self.indices[k] = outcome.points, outcome.indices
            self.labelled[k] = True


def label_body(frames: Sequence[ArrayLike], body: Body) -> Averaged:
    """Label one known body in a window of frames and average the frames that agree.

    The first frame that labels fully is the reference; every frame takes its labels
    by nearest neighbour when that passes the same checks as a full labelling, and
    is labelled fully otherwise. A frame is used when it labels and each of its
    markers lies within the labelling tolerance of the per-marker median over the
    labelled frames (a frame with flipped labels, or taken while the body moved,
    drops out). At least `min_good_frames(K)` frames must be used, else
    MarkersInvalid. `Averaged.consumed` says which points of each frame are the body,
    `Averaged.leftovers` what is left.
    """
    found = label_bodies([frames], body)[0]
    if isinstance(found, MarkersInvalid):
        raise found
    return found


def label_bodies(windows: Sequence[Sequence[ArrayLike]],
                 body: Body) -> list[Averaged | MarkersInvalid]:  # fmt: skip
    """`label_body` of each window (its result or its refusal), the same answers; the
    windows of one shape share the carry's arrays and one batched fit (replay --full)."""
    stacks = [_stacked(frames) if len(frames) else None for frames in windows]
    shapes: dict[tuple[int, ...], list[tuple[int, tuple[FloatArray, BoolArray]]]] = {}
    for i, stacked in enumerate(stacks):
        if stacked is not None:
            shapes.setdefault(stacked[0].shape, []).append((i, stacked))
    carried: dict[int, Averaged | _Carried] = {}
    for (k, n, _), same in shapes.items():
        size = max(1, BATCH_DISTANCES // max(1, k * n * len(body.labels)))
        for start in range(0, len(same), size):
            group = same[start:start + size]
            found = _carry_from_first([windows[i] for i, _ in group], [st for _, st in group],
                                      body)  # fmt: skip
            carried.update(zip((i for i, _ in group), found, strict=True))
    out: list[Averaged | MarkersInvalid] = []
    for i, frames in enumerate(windows):
        first = carried.get(i)
        if isinstance(first, Averaged):
            out.append(first)
            continue
        try:
            out.append(_label_window(frames, stacks[i], body, first))
        except MarkersInvalid as err:
            out.append(err.as_value())
    return out


def _label_window(frames: Sequence[ArrayLike], stacked: tuple[FloatArray, BoolArray] | None,
                  body: Body, first: _Carried) -> Averaged:  # fmt: skip
    """`label_body` of one window, given what the carry from frame 0 made of it (`first`)."""
    total = len(frames)
    if total == 0:
        raise MarkersInvalid("no marker frames to measure")
    window, fit, included = first or (_Window.empty(total, len(body.labels)), None, ())
    if stacked is not None and first is None:  # the first frames need the full tree
        window = _Window.empty(total, len(body.labels))
        for k in range(total):
            labelled = _label_full([frames[k]], body)[0]
            window.put(k, labelled)
            if isinstance(labelled, Labelled):
                _carry_labels(labelled.points, stacked, body, window)
                break
    rest = window.open()
    if rest:
        for k, o in zip(rest, _label_full([frames[k] for k in rest], body), strict=True):
            window.put(k, o)
    points, used, rejected, consumed = _average(window, body, min_good_frames(total))
    if used != included:
        fit = None  # the mean fitted is not of the frames used
    second = tuple(sorted(window.second_bodies))
    return Averaged(body.labels, points, used, total, rejected, consumed,
                    _leftovers(frames, stacked, used, window.indices, second), fit,
                    second)  # fmt: skip


def _carried(reference: FloatArray, stacked: tuple[FloatArray, BoolArray],
             body: Body) -> tuple[IntArray, BoolArray, FloatArray]:  # fmt: skip
    """Carry (`reference` (..., M, 3) into windows (..., K, N, 3)): point index per marker
    (..., K, M), whether it holds (..., K), the points (..., K, M, 3)."""
    cloud, real = stacked
    far = cloud if real.all() else np.where(real[..., None], cloud, np.inf)  # padding: no match
    nearest, ok = _carry(reference, far, body)
    return nearest, ok, _gather(far, nearest)


def _gather(points: FloatArray, index: IntArray) -> FloatArray:
    """`points` (..., K, N, 3) at `index` (..., K, M): the indexed points of every frame,
    (..., K, M, 3); one window's frames (K or 1, K) by plain indexing (the cheap case)."""
    if points.ndim == 4 and len(points) == 1:
        return _gather(points[0], index[0])[None]
    if points.ndim == 3:
        return points[np.arange(len(points))[:, None], index]
    return np.take_along_axis(points, index[..., None], axis=-2)


def _carry_labels(reference: FloatArray, stacked: tuple[FloatArray, BoolArray], body: Body,
                  window: _Window) -> None:  # fmt: skip
    """Label the open frames the reference's labels carry to and that pass."""
    nearest, ok, carried = _carried(reference, stacked, body)
    passed = ok & _fit(body, carried)[3].passed & ~window.labelled
    passed[list(window.failures)] = False
    window.points[passed], window.indices[passed] = carried[passed], nearest[passed]
    window.labelled |= passed


def _up_score(points: list[list[float]], candidate: tuple[int, ...], body: Body) -> float:
    """How far up the body's z would point with this labelling, from its first three
    markers' normal (a cheap guess to put the likely winner first; the fit decides)."""
    q0, q1, q2 = (points[i] for i in candidate[:3])
    a, b = [q1[k] - q0[k] for k in range(3)], [q2[k] - q0[k] for k in range(3)]
    n = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    up = body.up_facing
    return n[0] * up[0] + n[1] * up[1] + n[2] * up[2]


def _prepare_first(windows: list[Sequence[ArrayLike]],
                   stacks: list[tuple[FloatArray, BoolArray]], body: Body) -> list[_Frame]:
    """`_prepare` of each window's frame 0. Windows whose frame 0 is whole (no padding) and
    small enough for int bitsets share one array of distances, of ghost counts and of
    masks, and one tree per distinct mask pattern (a recipe's clean frames repeat a few);
    the others, and every refusal, go through `_prepare` itself, so the reasons are its."""
    out: list[_Frame | None] = [None] * len(windows)
    m = len(body.labels)
    lane = [b for b, (cloud, real) in enumerate(stacks)
            if m <= cloud.shape[1] <= INT_MASK_POINTS and real[0].all()]  # fmt: skip
    if lane:
        points = _stack([stacks[b][0][0] for b in lane])  # (B, N, 3), finite (`_stacked`)
        d = _distances(points)
        n = points.shape[1]
        ghostly = (d < GHOST_TOLERANCES * body.tol).sum(axis=(1, 2)) > n  # beyond the diagonal
        ok = np.abs(d[:, None, None] - body.distances[:, :, None, None]) <= body.tol
        masks = ok @ _bit_weights(n)
        trees: dict[bytes, list[tuple[int, ...]] | None] = {}
        for row, b in enumerate(lane):
            if ghostly[row]:
                continue
            key = masks[row].tobytes()
            if key not in trees:
                try:
                    trees[key] = _tree(masks[row].tolist(), n, m)[0]
                except MarkersInvalid:
                    trees[key] = None  # too many labellings: `_prepare` says so
            candidates = trees[key]
            if candidates:
                out[b] = _Frame(points[row], candidates)
    return [f if f is not None else _prepare(windows[b][0], body, body.distances)
            for b, f in enumerate(out)]


#: A window carried from frame 0 (its frames, the fit of their mean, the frames in it),
#: or None: the general path labels it
_Carried = tuple[_Window, Fit, tuple[int, ...]] | None


def _carry_from_first(windows: list[Sequence[ArrayLike]],
                      stacks: list[tuple[FloatArray, BoolArray]],
                      body: Body) -> list[Averaged | _Carried]:
    """The common case in one batched fit, for windows of one shape (K, N): in each, the
    labelling of frame 0 most likely to win (`_up_score`) is carried to every frame; the
    carried frames, their mean and frame 0's other candidate labellings of every window
    are fitted together, and frame 0's rows decide exactly as its full labelling would.

    Per window: its Averaged when every frame carried, passed and agrees (`_settled`);
    else its frames labelled so, the fit of the mean and the frames in it (valid when
    those are the frames used); or None when frame 0 does not settle it that simply.
    """
    m = len(body.labels)
    out: list[Averaged | _Carried] = [None] * len(windows)
    live: list[tuple[int, _Frame, tuple[int, ...], list[tuple[int, ...]]]] = []
    for b, first in enumerate(_prepare_first(windows, stacks, body)):
        if first.error is not None or not first.candidates:
            continue
        candidates = first.candidates
        if len(candidates) > 1:
            listed = first.points.tolist()
            candidates = sorted(candidates, key=lambda c: -_up_score(listed, c, body))
        live.append((b, first, candidates[0], candidates[1:]))
    if not live:
        return out
    references = _stack([first.points[list(base)] for _, first, base, _ in live])
    clouds = _stack([stacks[b][0] for b, *_ in live]), _stack([stacks[b][1] for b, *_ in live])
    nearest, ok, carried = _carried(references, clouds, body)
    lane = np.flatnonzero(ok[:, 0]).tolist()  # frame 0 carried to itself: its base labelling
    if not lane:
        return out
    total = carried.shape[1]
    whole = ok[lane].all(axis=1)
    means = np.empty((len(lane), m, 3))
    means[whole] = carried[lane][whole].sum(axis=1) * (1.0 / total)  # `_mean` of each
    for i in np.flatnonzero(~whole).tolist():
        means[i] = _mean(carried[lane[i]][ok[lane[i]]])
    others = [live[j][3] for j in lane]
    rows = len(lane) * total  # then the means, then the other labellings of each frame 0
    starts = list(itertools.accumulate([rows + len(lane), *(len(o) for o in others)]))
    fit = _fit(body, np.concatenate(
        [carried[lane].reshape(rows, m, 3), means,
         *(live[j][1].points[np.array(o, dtype=np.intp).reshape(-1, m)] for j, o in
           zip(lane, others, strict=True))]))  # fmt: skip
    passed = fit[3].passed
    frames_passed = np.asarray(passed[:rows].reshape(len(lane), total) & ok[lane])
    settled: list[int] = []
    for i, j in enumerate(lane):
        b, first, base, other = live[j]
        row = i * total  # frame 0's row of the base labelling
        if other and passed[starts[i]:starts[i + 1]].any():
            try:
                chosen = _decide(_Frame(first.points, [*other, base]), body, fit,
                                 [*range(starts[i], starts[i + 1]), row]).indices  # fmt: skip
            except MarkersInvalid:
                continue
            if chosen != base:
                continue  # another labelling won: the general path
        elif not passed[row]:
            continue  # no labelling of frame 0 passes: the general path says why
        if frames_passed[i].all():
            settled.append(i)
        else:
            out[b] = _carried_window(carried[j], nearest[j], frames_passed[i], ok[j],
                                     _row(fit, rows + i))  # fmt: skip
    found = _settled(body, [lane[i] for i in settled], carried, nearest, clouds[0],
                     means[settled], [_row(fit, rows + i) for i in settled])  # fmt: skip
    for i, averaged in zip(settled, found, strict=True):
        j = lane[i]
        out[live[j][0]] = averaged or _carried_window(carried[j], nearest[j], frames_passed[i],
                                                      ok[j], _row(fit, rows + i))  # fmt: skip
    return out


def _row(fit: tuple[FloatArray, FloatArray, FloatArray, _Problems], row: int) -> Fit:
    rot, trans, res, problems = fit
    return rot[row], trans[row], res[row], problems[row]


def _carried_window(carried: FloatArray, nearest: IntArray, passed: BoolArray, ok: BoolArray,
                    fit: Fit) -> _Carried:  # fmt: skip
    """One window's carry (frames (K, M, 3), indices (K, M), which passed, which carried)
    as `_label_window` continues it."""
    total, m = nearest.shape
    window = _Window.empty(total, m)
    window.points[passed], window.indices[passed] = carried[passed], nearest[passed]
    window.labelled |= passed
    included = tuple(range(total)) if ok.all() else tuple(np.flatnonzero(ok).tolist())
    return window, fit, included


def _settled(body: Body, windows: list[int], carried: FloatArray, nearest: IntArray,
             clouds: FloatArray, means: FloatArray, fits: list[Fit]) -> list[Averaged | None]:
    """Windows (rows of `carried` (L, K, M, 3), `nearest` (L, K, M), `clouds` (L, K, N, 3))
    whose every frame carried and passed, averaged together: `_average` and `_leftovers`
    of each, the same numbers (one window's are its own rows of the batch). Each one's
    Averaged, or None when its frames do not all agree (`_label_window` says what then)."""
    if not windows:
        return []
    pts = carried[windows]
    total = pts.shape[1]
    ordered = np.sort(pts, axis=1)
    median = 0.5 * (ordered[:, total // 2] + ordered[:, (total - 1) // 2])
    off = np.sqrt(((pts - median[:, None]) ** 2).sum(axis=-1)).max(axis=-1)
    agree = (off <= body.tol).all(axis=1).tolist()
    index = nearest[windows]
    left = clouds[windows]  # a copy (NaN padding)
    left[np.arange(len(windows))[:, None, None], np.arange(total)[:, None], index] = np.nan
    used = tuple(range(total))
    return [Averaged(body.labels, means[i], used, total, (), tuple(map(tuple, consumed)),
                     Leftovers(used, left[i]), fits[i]) if agree[i] else None
            for i, consumed in enumerate(index.tolist())]  # fmt: skip


def _average(window: _Window, body: Body, need: int) -> tuple[
        FloatArray, tuple[int, ...], tuple[RejectedFrame, ...], tuple[tuple[int, ...], ...]]:
    """The mean of the frames that agree: `(points, used, rejected, consumed)` as in
    `Averaged`; raises MarkersInvalid when too few label or agree."""
    total = len(window.labelled)
    failures = [RejectedFrame(k, r) for k, r in sorted(window.failures.items())]
    good = np.flatnonzero(window.labelled)
    if len(good) < need:
        # frames refused as two copies of the body: a second casting, not a hidden one
        refusal = SecondBody if window.second_bodies else MarkersInvalid
        raise refusal(
            f"only {len(good)} of {total} frames could be labelled (need {need}): "
            + _summary(failures)
        )
    pts = window.points[good]
    ordered = np.sort(pts, axis=0)  # the median, without np.median's overhead
    median = 0.5 * (ordered[len(pts) // 2] + ordered[(len(pts) - 1) // 2])
    off = np.sqrt(((pts - median) ** 2).sum(axis=-1)).max(axis=-1)
    agree = off <= body.tol
    if int(agree.sum()) < need:
        raise MarkersInvalid(
            f"labels disagree across frames: only {int(agree.sum())} of {total} frames agree "
            f"within {body.tol:.2f} mm (need {need}); the body moved or labels flipped"
        )
    used = good[agree].tolist()
    rejected = failures
    if len(used) < len(good):
        rejected = sorted(failures + [
            RejectedFrame(k, f"markers {o:.2f} mm from the other frames'")
            for k, o, a in zip(good.tolist(), off.tolist(), agree.tolist(), strict=True) if not a
        ], key=lambda r: r.frame)  # fmt: skip
    consumed: list[tuple[int, ...]] = [()] * total
    for k, idx in zip(used, window.indices[used].tolist(), strict=True):
        consumed[k] = tuple(idx)
    return _mean(pts[agree]), tuple(used), tuple(rejected), tuple(consumed)


# --- what is left: a second copy of the body? -------------------------------------------


def _leftovers(frames: Sequence[ArrayLike], stacked: tuple[FloatArray, BoolArray] | None,
               frames_used: tuple[int, ...], indices: IntArray,
               second_bodies: tuple[int, ...]) -> Leftovers:  # fmt: skip
    """What is left of the frames used once the body's points (`indices` (K, M) of each
    frame) are taken out."""
    used = list(frames_used)
    if stacked is not None:
        cloud = stacked[0][used]  # a copy (NaN padding)
    else:  # frames of different forms: the used ones are valid (N, 3) point lists
        parts = [np.asarray(frames[k], dtype=float).reshape(-1, 3) for k in used]
        cloud = np.full((len(parts), max(len(p) for p in parts), 3), np.nan)
        for row, p in enumerate(parts):
            cloud[row, : len(p)] = p
    cloud[np.arange(len(used))[:, None], indices[used]] = np.nan
    return Leftovers(frames_used, cloud, second_bodies)


def _whole_copy(points: FloatArray, body: Body) -> str | None:
    """A labelling of `body` among one frame's left-over points (NaN rows are absent) that
    passes the fit's checks (residuals, tilt, work area), described; None when none."""
    frame = _prepare(points[~np.isnan(points[:, 0])], body, body.distances)
    if frame.error is not None or not frame.candidates:
        return None
    measured = frame.points[np.array(frame.candidates, dtype=np.intp)]
    problems = _fit(body, measured)[3]
    for c, candidate in enumerate(frame.candidates):
        if problems[c] is None:
            return _describe(body.labels, candidate)
    return None


def second_instance(leftovers: Leftovers, body: Body) -> str | None:
    """Why the window is ambiguous: points left over that could be a second copy of `body`.

    Two left-over points at one of the model's pairwise distances (within the
    labelling tolerance), at the same place in at least two of the used frames (in
    the one frame when only one is used), could be two markers of a second instance
    of the body whose other markers are hidden: the body labelled may be the wrong
    one. Random strays do not repeat from frame to frame; a casting does. A complete
    copy in the left-over points of one frame, or a frame refused for holding two
    complete copies (`SecondBody`, not used, so not among the leftovers), is enough
    alone: strays do not form a whole body that passes the fit's checks. With a work
    area, points too far from it to belong to a body whose origin lies in it are
    ignored. None when nothing left over could be one.
    """
    if leftovers.second_bodies:
        return (f"ambiguous: frame {leftovers.second_bodies[0]} holds two complete castings of "
                "this recipe, so the one labelled may be the wrong one; clear the view or set "
                "solver.work_area")
    tol, area = body.tol, body.area
    dm = body.pair_distances
    reach = body.radius + tol
    cloud = leftovers.points
    if min(cloud.shape[:2]) == 0 or (~np.isnan(cloud[..., 0])).sum(axis=-1).max() < 2:
        return None  # no frame has two points left
    if area is not None:  # too far from the area to be part of a body inside it
        far = ~(area.distance(cloud) <= reach)
        cloud = np.where(far[..., None], np.nan, cloud)
    i, j = _pairs(cloud.shape[1])
    diff = cloud[:, i] - cloud[:, j]
    d = np.sqrt((diff * diff).sum(axis=-1))  # (U, pairs); NaN for missing points: no match
    hit = (np.abs(d[..., None] - dm) <= tol).any(axis=-1)
    if not hit.any():
        return None
    for r in np.flatnonzero(hit.any(axis=-1)).tolist():
        whole = _whole_copy(cloud[r], body)
        if whole is not None:  # one frame suffices: strays do not form a whole body
            return (f"ambiguous: the points left over in frame {leftovers.frames[r]} form a "
                    f"complete second casting of this recipe ({whole}), so the one labelled "
                    "may be the wrong one; clear the view or set solver.work_area")
    found = [(leftovers.frames[r], cloud[r, i[p]], cloud[r, j[p]], float(d[r, p]))
             for r, p in np.argwhere(hit).tolist()]  # fmt: skip
    needed = min(2, len(leftovers.frames))
    for k, a, b, dist in found:
        seen = {k}
        for k2, a2, b2, _ in found:
            if k2 not in seen and (
                (np.linalg.norm(a - a2) <= tol and np.linalg.norm(b - b2) <= tol)
                or (np.linalg.norm(a - b2) <= tol and np.linalg.norm(b - a2) <= tol)
            ):
                seen.add(k2)
        if len(seen) >= needed:
            return (
                f"ambiguous: two points left over after labelling are {dist:.1f} mm apart (a "
                f"distance of the model) in {len(seen)} frames: a second casting of this "
                "recipe may be in view, so the one labelled may be the wrong one; clear the "
                "view or set solver.work_area"
            )
    return None
