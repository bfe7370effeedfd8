"""Labelling: which unlabelled, unordered mocap point is which model marker.

Interpretation tree (docs/solver.md, "Labelling"): a partial assignment
is extended only by a point whose distances to every point already assigned
match the model within `tol = max(1.5, 4 sqrt(2) sigma) + casting tolerance`, so
strays drop out. Every complete assignment is then fitted (Kabsch, one batched
call for all frames) and kept only if

- the labelled points are not near-collinear (s2/s1 >= solver.collinear_ratio),
- no marker residual exceeds `tol` and the RMS residual is within 3 sigma + the
  casting tolerance,
- the body z axis is within solver.max_tilt_deg of solver.up_axis (the up prior:
  it resolves mirror layouts such as A/B or D/E swapped, which flip z).

More than one physically different pose surviving is "ambiguous". Every refusal
is a MarkersInvalid whose reason says what was wrong; no numpy error escapes.
Several frames are labelled one by one and must agree (`average_frames`).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from cellctl.config import MarkerModel, SolverConfig
from cellctl.faults import MarkersInvalid
from cellctl.layout import spread_ratio
from cellctl.registration import FloatArray, kabsch_batch, residuals_batch
from cellctl.transform import Transform

#: The RMS residual a fit may have, in units of solver.marker_sigma (plus tolerance).
RMS_SIGMAS = 3.0
#: Give up on a frame whose points allow more complete labellings than this.
MAX_CANDIDATES = 64
#: ... or whose interpretation tree grows beyond this many nodes (many strays).
MAX_TREE_NODES = 20000
#: A frame with more points than this is refused before any O(N^2) work.
MAX_POINTS = 256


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
class Averaged:
    """Labelled points averaged over the frames that agree."""

    labels: tuple[str, ...]
    points: FloatArray
    frames_used: int
    frames_total: int
    #: why each unused frame was left out, "frame i: reason"
    rejected: tuple[str, ...]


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
    bad = np.flatnonzero(~np.isfinite(pts).all(axis=1))
    if bad.size:
        raise MarkersInvalid(f"point {int(bad[0])} has a non-finite coordinate {pts[bad[0]]}")
    return pts


def _distances(points: FloatArray) -> FloatArray:
    diff = points[:, None, :] - points[None, :, :]
    return np.asarray(np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)))


def _masks(d: FloatArray, dm: FloatArray, tol: float) -> list[list[list[int]]]:
    """`masks[k][i][a]`: bitset of the points whose distance to point a matches model
    distance |m_k - m_i| within tol."""
    n = len(d)
    ok = np.abs(d[None, None] - dm[:, :, None, None]) <= tol
    if n <= 62:
        weights = np.left_shift(1, np.arange(n, dtype=np.int64))
        masks: list[list[list[int]]] = (ok * weights).sum(axis=-1).tolist()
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
    points: FloatArray, labels: tuple[str, ...], masks: list[list[list[int]]], cfg: SolverConfig
) -> str:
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
    if len(points) == len(labels) and spread_ratio(points) < cfg.collinear_ratio:
        reason += f"; the {len(points)} points are near-collinear"
    return reason


def _prepare(
    frame: ArrayLike, labels: tuple[str, ...], dm: FloatArray, tol: float,
    cfg: SolverConfig,
) -> _Frame:  # fmt: skip
    """Validate one frame and run its interpretation tree."""
    try:
        pts = _as_points(frame)
        m = len(labels)
        if len(pts) < m:
            raise MarkersInvalid(
                f"{len(pts)} points, the model needs {m} ({', '.join(labels)}): marker(s) missing"
            )
        d = _distances(pts)
        close = d < tol
        if np.count_nonzero(close) > len(pts):  # more than the diagonal
            i, j = (int(v) for v in np.argwhere(np.triu(close, k=1))[0])
            raise MarkersInvalid(
                f"points {i} and {j} are {d[i, j]:.2f} mm apart, within the labelling "
                f"tolerance {tol:.2f} mm (duplicate or merged marker)"
            )
        masks = _masks(d, dm, tol)
        candidates, _ = _tree(masks, len(pts), m)
        if not candidates:
            raise MarkersInvalid(_no_match_reason(pts, labels, masks, cfg))
    except MarkersInvalid as err:
        return _Frame(np.zeros((0, 3)), [], err)
    return _Frame(pts, candidates)


def _candidate_problems(
    labels: tuple[str, ...],
    rotation: FloatArray,
    residuals: FloatArray,
    ratio: FloatArray,
    cfg: SolverConfig,
    tolerance_mm: float,
) -> list[str | None]:
    """Why each fit (batched over the first axis) is refused, None when it passes.

    `ratio` is the labelled points' spread ratio s2/s1.
    """
    tol = cfg.labelling_tolerance(tolerance_mm)
    rms_limit = RMS_SIGMAS * cfg.marker_sigma + tolerance_mm
    rms = np.sqrt(np.einsum("...m,...m->...", residuals, residuals) / residuals.shape[-1])
    up = np.asarray(cfg.up_axis, dtype=float)
    up = up / np.linalg.norm(up)
    with np.errstate(invalid="ignore"):
        tilt = np.degrees(np.arccos(np.clip(rotation[..., :, 2] @ up, -1.0, 1.0)))
    worst = np.argmax(np.nan_to_num(residuals, nan=np.inf), axis=-1)
    worst_res = np.take_along_axis(residuals, worst[..., None], axis=-1)[..., 0]
    degenerate = ~(ratio >= cfg.collinear_ratio) | ~np.isfinite(rotation).all(axis=(-2, -1))
    refused = degenerate | ~(worst_res <= tol) | ~(rms <= rms_limit) | ~(tilt <= cfg.max_tilt_deg)
    out: list[str | None] = [None] * len(residuals)
    for b in np.flatnonzero(refused).tolist():
        if degenerate[b]:
            out[b] = (
                f"the markers are near-collinear (spread ratio {ratio[b]:.3f} < "
                f"{cfg.collinear_ratio})"
            )
        elif not worst_res[b] <= tol:
            out[b] = (
                f"marker {labels[worst[b]]} is {worst_res[b]:.2f} mm off the model "
                f"(tolerance {tol:.2f} mm)"
            )
        elif not rms[b] <= rms_limit:
            out[b] = f"RMS residual {rms[b]:.2f} mm exceeds {rms_limit:.2f} mm"
        else:
            out[b] = (
                f"body z is {tilt[b]:.1f} deg from up (solver.max_tilt_deg "
                f"{cfg.max_tilt_deg}): upside down or mirror-labelled"
            )
    return out


def fit_problem(
    labels: tuple[str, ...],
    points: ArrayLike,
    pose: Transform,
    residuals: ArrayLike,
    cfg: SolverConfig,
    tolerance_mm: float = 0.0,
) -> str | None:
    """Why one fit of labelled points is refused (the labelling's checks), None if it passes."""
    return _candidate_problems(
        labels,
        pose.rotation[None],
        np.asarray(residuals, dtype=float)[None],
        np.array([spread_ratio(np.asarray(points, dtype=float))]),
        cfg,
        tolerance_mm,
    )[0]


def _decide(
    frame: _Frame,
    labels: tuple[str, ...],
    poses: tuple[FloatArray, FloatArray, FloatArray],
    problems: list[str | None],
    model_pts: FloatArray,
    tol: float,
) -> Labelled:
    """Pick the one surviving candidate of a frame, or say why there is none or several."""
    rot, _, res = poses
    alive = [i for i, p in enumerate(problems) if p is None]
    if not alive:
        rms = np.nan_to_num(np.mean(res**2, axis=-1), nan=np.inf)
        raise MarkersInvalid(f"no labelling passes the checks: {problems[int(np.argmin(rms))]}")
    order = sorted(alive, key=lambda i: float(np.mean(res[i] ** 2)))
    chosen = order[0]
    if len(order) > 1:
        _check_one_pose(frame, labels, order, poses, model_pts, tol)
    idx = frame.candidates[chosen]
    return Labelled(
        labels=labels,
        points=frame.points[list(idx)],
        indices=idx,
        rotation=rot[chosen],
        residuals=res[chosen],
        strays=len(frame.points) - len(labels),
    )


def _check_one_pose(
    frame: _Frame,
    labels: tuple[str, ...],
    order: list[int],
    poses: tuple[FloatArray, FloatArray, FloatArray],
    model_pts: FloatArray,
    tol: float,
) -> None:
    """Several labellings survive: fine if they place the body alike, else ambiguous."""
    rot, trans, _ = poses
    chosen = order[0]
    placed = np.einsum("sij,mj->smi", rot[order], model_pts) + trans[order][:, None, :]
    apart = np.linalg.norm(placed - placed[0], axis=-1).max(axis=-1)
    if (apart > tol).any():
        other = order[int(np.argmax(apart > tol))]
        raise MarkersInvalid(
            f"ambiguous: {_describe(labels, frame.candidates[chosen])} and "
            f"{_describe(labels, frame.candidates[other])} both fit, placing the body up to "
            f"{apart.max():.0f} mm apart; use a scalene layout or a fourth marker"
        )


def _describe(labels: tuple[str, ...], idx: tuple[int, ...]) -> str:
    return "{" + ", ".join(f"{lab}=p{i}" for lab, i in zip(labels, idx, strict=True)) + "}"


def label_frames(
    frames: Sequence[ArrayLike],
    model: MarkerModel,
    cfg: SolverConfig,
    tolerance_mm: float = 0.0,
) -> list[Labelled | MarkersInvalid]:
    """Label each frame on its own; a frame that fails yields its MarkersInvalid."""
    labels = model.labels
    model_pts = model.points()
    tol = cfg.labelling_tolerance(tolerance_mm)
    dm = _distances(model_pts)
    work = [_prepare(f, labels, dm, tol, cfg) for f in frames]
    # all candidates of all frames in one batched fit
    pool = np.concatenate([np.zeros((0, 3)), *(w.points for w in work)])
    offsets = np.cumsum([0, *(len(w.points) for w in work)])
    index = [
        off + np.asarray(c) for w, off in zip(work, offsets, strict=False) for c in w.candidates
    ]
    measured = pool[np.array(index, dtype=int).reshape(-1, len(labels))]
    rot, trans, spread = kabsch_batch(model_pts, measured)
    res = residuals_batch(model_pts, measured, rot, trans)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.sqrt(spread[:, 1] / spread[:, 0])
    problems = _candidate_problems(labels, rot, res, np.nan_to_num(ratio), cfg, tolerance_mm)
    out: list[Labelled | MarkersInvalid] = []
    start = 0
    for w in work:
        if w.error is not None:
            out.append(w.error)
            continue
        sl = slice(start, start + len(w.candidates))
        start = sl.stop
        try:
            out.append(
                _decide(w, labels, (rot[sl], trans[sl], res[sl]), problems[sl], model_pts, tol)
            )
        except MarkersInvalid as err:
            out.append(err)
    return out


def label_frame(
    points: ArrayLike, model: MarkerModel, cfg: SolverConfig, tolerance_mm: float = 0.0
) -> Labelled:
    """Label one frame; raises MarkersInvalid (missing, ambiguous, degenerate, NaN, too few)."""
    result = label_frames([points], model, cfg, tolerance_mm)[0]
    if isinstance(result, MarkersInvalid):
        raise result
    return result


def min_good_frames(total: int) -> int:
    """Frames that must label and agree out of `total`: a majority, ceil(K/2)."""
    return max(1, math.ceil(total / 2))


def _summary(failures: list[tuple[int, str]]) -> str:
    counts = Counter(reason for _, reason in failures)
    parts = [f"{n}x {reason}" if n > 1 else reason for reason, n in counts.most_common(3)]
    more = len(counts) - 3
    return "; ".join(parts) + (f"; and {more} other reason(s)" if more > 0 else "")


def average_frames(
    frames: Sequence[ArrayLike],
    model: MarkerModel,
    cfg: SolverConfig,
    tolerance_mm: float = 0.0,
) -> Averaged:
    """Label every frame, keep those that agree, average their points.

    A frame is used when it labels and each of its markers lies within the
    labelling tolerance of the per-marker median over the labelled frames (so a
    frame with flipped labels, or taken while the body moved, drops out). At least
    `min_good_frames(K)` frames must be used, else MarkersInvalid.
    """
    total = len(frames)
    if total == 0:
        raise MarkersInvalid("no marker frames to measure")
    need = min_good_frames(total)
    tol = cfg.labelling_tolerance(tolerance_mm)
    outcomes = label_frames(frames, model, cfg, tolerance_mm)
    failures = [(i, o.reason) for i, o in enumerate(outcomes) if isinstance(o, MarkersInvalid)]
    good = [(i, o) for i, o in enumerate(outcomes) if isinstance(o, Labelled)]
    if len(good) < need:
        raise MarkersInvalid(
            f"only {len(good)} of {total} frames could be labelled (need {need}): "
            + _summary(failures)
        )
    pts = np.stack([o.points for _, o in good])
    off = np.linalg.norm(pts - np.median(pts, axis=0), axis=-1).max(axis=-1)
    agree = off <= tol
    if int(agree.sum()) < need:
        raise MarkersInvalid(
            f"labels disagree across frames: only {int(agree.sum())} of {total} frames agree "
            f"within {tol:.2f} mm (need {need}); the body moved or labels flipped"
        )
    rejected = failures + [
        (i, f"markers {off[k]:.2f} mm from the other frames'")
        for k, (i, _) in enumerate(good)
        if not agree[k]
    ]
    return Averaged(
        labels=model.labels,
        points=pts[agree].mean(axis=0),
        frames_used=int(agree.sum()),
        frames_total=total,
        rejected=tuple(f"frame {i}: {reason}" for i, reason in sorted(rejected)),
    )
