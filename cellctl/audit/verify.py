"""Re-verification: each recorded cycle solved again and compared with what the cell did.

Inputs are the cycle's own recorded measure-window frames, the recipe and
calibration recorded with its solution (else the recipe table and calibration in
force), and the config from the file's metadata. The motion sent must come out
again within 1e-6 mm / 1e-6 deg, and a solver fault must come out with the same code.

Two ways to re-solve, with the same verdicts:

- full (`solve_cycle`; the cycles of one recipe and calibration together through
  `solve_motions`, the same answers): labelling, averaging, registration, limits;
  what today's solver makes of the raw frames.
- batch (the default, for speed): the frames the record says were used are matched
  to the recorded labelled means (nearest point, within the labelling tolerance),
  averaged, and must give those means back (1e-9 mm); the means then go through the
  solver's batched chain (`resolve_batch`) and the limits. Anything that does not
  match exactly is decided by a full re-solve, so the batch path can only confirm.
"""

from __future__ import annotations

import contextlib
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from cellctl.audit.closed_loop import corrective_moves, drift_problems, verification_problems
from cellctl.audit.cycles import CycleRecord, Frame
from cellctl.closed_loop import CastingSeen, measure_tool, tool_at_home
from cellctl.config import CellConfig, ConfigError, Recipe
from cellctl.faults import CellFault, FaultCode, NotCalibrated, OutOfLimits, UnknownRecipe
from cellctl.solver import (
    Calibration,
    calibrate,
    check_limits,
    resolve_batch,
    solve_cycle,
    solve_motions,
)
from cellctl.transform import FloatArray, Transform
from cellctl.transform_batch import matrices_from_oat, rotation_angles_deg

TOLERANCE_MM = 1e-6
TOLERANCE_DEG = 1e-6
#: recomputed means must equal the recorded ones this closely (float summation order only)
MEAN_TOLERANCE_MM = 1e-9
#: faults a re-solve can raise, and so reproduce
SOLVER_FAULTS = frozenset({FaultCode.MARKERS_INVALID, FaultCode.OUT_OF_LIMITS,
                           FaultCode.UNKNOWN_RECIPE, FaultCode.NOT_CALIBRATED,
                           FaultCode.CALIBRATION_INVALID})
_KEYS = 1024  #: recorded dicts whose cache key is remembered


class Verdict(StrEnum):
    VERIFIED = "verified"
    FAULT_REPRODUCED = "fault reproduced"
    NOT_SOLVED = "not solved"
    ABORTED = "aborted"
    INCOMPLETE = "incomplete"
    MISMATCH = "mismatch"
    UNVERIFIABLE = "unverifiable"


#: verdicts that fail an audit
FAILING = frozenset({Verdict.MISMATCH, Verdict.UNVERIFIABLE})

Check = tuple[Verdict, str]
Outcome = Transform | CellFault


@dataclass
class _Job:
    cycle: CycleRecord
    config: CellConfig
    recipe: Recipe | None
    recipe_key: str
    calibration: Calibration | CellFault | None
    calibration_key: str

    @property
    def frames(self) -> list[FloatArray]:
        c = self.cycle
        return list(c.calibration_frames if c.is_calibration else c.measure)


class Verifier:
    """Verdicts for batches of cycles; keeps parsed recipes and calibrations between batches."""

    def __init__(self, full: bool = False) -> None:
        self.full = full
        self._recipes: dict[str, Recipe | str] = {}
        self._calibrations: dict[str, Calibration | CellFault] = {}
        self._keys: dict[int, tuple[dict[str, Any], str]] = {}

    def _key(self, d: dict[str, Any]) -> str:
        """A cache key for a recorded dict: its repr, remembered by object, because the
        assembler hands every cycle the same object for the same recipe or calibration."""
        found = self._keys.get(id(d))
        if found is not None and found[0] is d:
            return found[1]
        if len(self._keys) >= _KEYS:
            self._keys.clear()
        entry = self._keys[id(d)] = (d, repr(d))  # holding `d` keeps its id from being reused
        return entry[1]

    def verify(self, cycles: Sequence[CycleRecord]) -> list[Check]:
        checks: list[Check | None] = [None] * len(cycles)
        prepared: dict[tuple[int, ...], list[_Fast]] = defaultdict(list)
        together: dict[tuple[int, str, str], list[tuple[int, _Job]]] = defaultdict(list)
        for i, cycle in enumerate(cycles):
            early = _precheck(cycle)
            if early is not None:
                checks[i] = early
                continue
            job = self._job(cycle)
            if not isinstance(job, _Job):
                checks[i] = job
                continue
            fast = None if self.full or job.config.closed_loop else _fast_inputs(i, job)
            if fast is None and self.full and _plain(job):
                together[(id(job.config), job.recipe_key, job.calibration_key)].append((i, job))
            elif fast is None:
                checks[i] = _full(job)
            else:
                prepared[fast.points.shape + fast.target.shape].append(fast)
        solvable: dict[tuple[int, str, str], list[_Fast]] = defaultdict(list)
        for same_shape in prepared.values():
            for fast, ok in zip(same_shape, _means_match(same_shape), strict=True):
                if ok:
                    job = fast.job
                    solvable[(id(job.config), job.recipe_key, job.calibration_key)].append(fast)
                else:
                    checks[fast.index] = _full(fast.job)
        for group in solvable.values():
            for i, check in _batch(group):
                checks[i] = check
        for jobs in together.values():
            for (i, _), check in zip(jobs, _solve_together([j for _, j in jobs]), strict=True):
                checks[i] = check
        return [c if c is not None else (Verdict.UNVERIFIABLE, "not checked") for c in checks]

    def _job(self, cycle: CycleRecord) -> _Job | Check:
        try:
            config = cycle.context.config()
        except ConfigError as err:
            return Verdict.UNVERIFIABLE, f"no config to re-solve with: {err}"
        recorded = cycle.solution
        recipe: Recipe | None = None
        recipe_key = ""
        if recorded is not None and recorded["recipe"]:
            recipe_key = self._key(recorded["recipe"])
            if recipe_key not in self._recipes:
                try:
                    self._recipes[recipe_key] = Recipe.model_validate(recorded["recipe"])
                except ValueError as err:
                    self._recipes[recipe_key] = f"recorded recipe does not validate: {err}"
            found = self._recipes[recipe_key]
            if isinstance(found, str):
                return Verdict.UNVERIFIABLE, found
            recipe = found
        elif cycle.valve_code is not None:
            recipe = config.recipe(cycle.valve_code)
            recipe_key = f"table:{cycle.valve_code}"
        cal_dict = (recorded["calibration"] if recorded else None) or cycle.active_calibration
        calibration: Calibration | CellFault | None = None
        cal_key = ""
        if cal_dict is not None:
            cal_key = self._key(cal_dict)
            if cal_key not in self._calibrations:
                try:
                    self._calibrations[cal_key] = Calibration.from_dict(cal_dict)
                except CellFault as fault:
                    self._calibrations[cal_key] = fault.as_value()
            calibration = self._calibrations[cal_key]
        return _Job(cycle, config, recipe, recipe_key, calibration, cal_key)


def _precheck(cycle: CycleRecord) -> Check | None:
    """A verdict that needs no re-solve, else None."""
    if not cycle.ended:
        return Verdict.INCOMPLETE, "not ended: the recording stops inside this cycle"
    code = cycle.fault_code
    if cycle.is_calibration:
        if cycle.calibration_result is None:
            return Verdict.INCOMPLETE, "calibration without a recorded result"
        if cycle.calibration_result.get("calibration") is None:
            name = cycle.fault_name
            if name != FaultCode.CALIBRATION_INVALID.name:  # e.g. GUARD_OPEN: cut short
                return Verdict.ABORTED, f"calibration aborted by {name}"
        return None
    move = cycle.move()
    lost = _moved_without_record(cycle, move is not None)
    if lost:
        return Verdict.UNVERIFIABLE, lost
    drift = code == FaultCode.CALIBRATION_DRIFT and bool(cycle.drifts)  # re-derived
    if move is None and cycle.solution is None and not drift and (
            code is None or code not in SOLVER_FAULTS):
        reason = f"ended by {cycle.fault.get('name', code)}" if cycle.fault else cycle.result
        return Verdict.NOT_SOLVED, f"no solve to check ({reason})"
    if move is not None and not cycle.measure:
        return Verdict.UNVERIFIABLE, "a motion was sent but no measure-window frames were recorded"
    return None


def _moved_without_record(cycle: CycleRecord, motion_recorded: bool) -> str:
    """'' unless the summary says the robot moved but what the audit needs to check that
    move (the motion, the solution, the frames) is not in the file: lost, never `ok`."""
    moved = cycle.summary.get("motion") if cycle.summary is not None else None
    if moved is None:
        return ""
    missing = [what for what, there in (("the MOVE sent (/robot/motion)", motion_recorded),
                                        ("the solution", cycle.solution is not None),
                                        ("the measure-window frames", bool(cycle.measure)))
               if not there]
    if not missing:
        return ""
    return f"the summary records a MOVE, but the file lacks {' and '.join(missing)}"


def _full(job: _Job) -> Check:
    if job.cycle.is_calibration:
        return _judge_calibration(job)
    if job.config.closed_loop and isinstance(job.calibration, Calibration) and job.recipe:
        return _closed_loop(job, job.calibration, job.recipe)
    return judge(job.cycle, _solve(job), "re-solved")


def _closed_loop(job: _Job, calibration: Calibration, recipe: Recipe) -> Check:
    """A closed-loop cycle: the tool first (the drift looks derived again), then the casting
    among what is left (the solve), then each verification and correction."""
    cycle, cfg = job.cycle, job.config
    try:
        calibration.check_matches(cfg)
        tool, rest = measure_tool(job.frames, cfg, tool_at_home(calibration).home)
    except CellFault as fault:
        return judge(cycle, fault, "re-solved")
    problems = drift_problems(cycle, cfg, calibration, tool, TOLERANCE_MM)
    if problems:
        return Verdict.MISMATCH, "; ".join(problems)
    looks = f"{len(cycle.drifts)} drift look(s)"
    if cycle.fault_code == FaultCode.CALIBRATION_DRIFT:
        return Verdict.FAULT_REPRODUCED, f"drift re-derived: {looks}"
    try:
        solution = solve_cycle(rest, recipe, calibration, cfg)
    except CellFault as fault:
        return judge(cycle, fault, "re-solved")
    verdict, detail = judge(cycle, solution.motion, "re-solved")
    if verdict is not Verdict.VERIFIED:
        return verdict, detail
    problems = verification_problems(cycle, cfg, recipe, calibration, CastingSeen.of(solution),
                                     TOLERANCE_MM, TOLERANCE_DEG)
    if problems:
        return Verdict.MISMATCH, "; ".join(problems)
    return verdict, (f"{detail}; {looks}, {len(cycle.verifications)} verification(s) and "
                     f"{len(corrective_moves(cycle))} correction(s) re-derived")


def _plain(job: _Job) -> bool:
    """A production cycle `_full` re-solves with `solve_cycle` alone (recipe and
    calibration known, open loop): such cycles can be solved together."""
    return (not job.cycle.is_calibration and not job.config.closed_loop
            and job.recipe is not None and isinstance(job.calibration, Calibration))


def _solve_together(jobs: list[_Job]) -> list[Check]:
    """`judge` of `_solve` of plain jobs sharing config, recipe and calibration: solved in
    one `solve_motions`, the motions compared with the MOVEs sent all at once."""
    first = jobs[0]
    assert first.recipe is not None and isinstance(first.calibration, Calibration)
    found = solve_motions([job.frames for job in jobs], first.recipe, first.calibration,
                          first.config)  # fmt: skip
    moved = [(k, o) for k, o in enumerate(found) if isinstance(o, Transform)]
    as_sent = np.zeros(len(found), dtype=bool)
    if moved:
        as_sent[[k for k, _ in moved]] = _matches_sent(
            [jobs[k].cycle for k, _ in moved], np.stack([m.rotation for _, m in moved]),
            np.stack([m.translation for _, m in moved]))  # fmt: skip
    return [_judge_sent(job.cycle, outcome, sent, "re-solved")
            for job, outcome, sent in zip(jobs, found, as_sent.tolist(), strict=True)]


def _solve(job: _Job) -> Outcome:
    if job.calibration is None:  # the state machine's order: calibration, then recipe
        return NotCalibrated("no calibration was in force")
    if job.recipe is None:
        return UnknownRecipe(f"valve code {job.cycle.valve_code} is not in the recorded recipes")
    if isinstance(job.calibration, CellFault):
        return job.calibration
    try:
        return solve_cycle(job.frames, job.recipe, job.calibration, job.config).motion
    except CellFault as fault:
        return fault.as_value()


def _judge_calibration(job: _Job) -> Check:
    result = job.cycle.calibration_result["calibration"] if job.cycle.calibration_result else None
    try:
        found = calibrate(job.frames, job.config)
    except CellFault as fault:
        if result is None and job.cycle.fault_name == fault.code.name:
            return Verdict.FAULT_REPRODUCED, f"re-calibration raised {fault}"
        return Verdict.MISMATCH, f"re-calibration raised {fault}, the record has a result"
    if result is None:
        return Verdict.MISMATCH, "the record has a failed calibration but it re-computes"
    try:
        recorded = Transform.from_list(result["T_C_R0"])
    except (KeyError, TypeError, ValueError):
        return Verdict.UNVERIFIABLE, "the recorded calibration has no T_C_R0"
    dt, dr = recorded.distance_to(found.T_C_R0)
    if dt <= TOLERANCE_MM and dr <= TOLERANCE_DEG:
        return Verdict.VERIFIED, "calibration re-computed"
    return Verdict.MISMATCH, f"re-calibration differs by {dt:.3g} mm, {dr:.3g} deg"


def _differs(sent: Transform, solved: Transform, what: str) -> str:
    """'' when within tolerance, else by how much."""
    dt, dr = sent.distance_to(solved)
    if dt <= TOLERANCE_MM and dr <= TOLERANCE_DEG:
        return ""
    return f"re-solve differs from the {what} by {dt:.3g} mm, {dr:.3g} deg"


def line_problem(cycle: CycleRecord, oat: dict[str, float]) -> str:
    """'' unless the MOVE line on the wire disagrees with the motion recorded (at its decimals)."""
    line = next((t for t in cycle.tx if t.startswith("MOVE ")), None)
    if line is None:
        return ""
    fields = line.split()
    if len(fields) < 8:
        return f"MOVE line {line!r} is malformed"
    for key, text in zip("xyzoat", fields[2:8], strict=True):
        try:
            value = float(text)
        except ValueError:
            return f"MOVE line {line!r}: {key} is not a number"
        decimals = len(text.partition(".")[2])
        if abs(value - oat[key]) > 0.5 * 10.0**-decimals + 1e-9:
            return f"MOVE line {line!r} differs from the motion recorded in {key} ({oat[key]})"
    return ""


def judge(cycle: CycleRecord, outcome: Outcome, how: str) -> Check:
    """Compare a re-solve's outcome with the record."""
    move = cycle.move()
    code = cycle.fault_code
    if isinstance(outcome, CellFault):
        if move is None and code is not None and int(outcome.code) == code:
            return Verdict.FAULT_REPRODUCED, f"re-solve raised {outcome}"
        expected = "the motion sent" if move else f"fault {code}" if code else "a solution"
        return Verdict.MISMATCH, f"re-solve raised {outcome}, the record has {expected}"
    if move is not None:
        oat = move.get("oat")
        if not isinstance(oat, dict):
            return Verdict.MISMATCH, "the MOVE recorded has no pose"
        sent = Transform.from_oat(*(float(oat[k]) for k in "xyzoat"))
        problem = _differs(sent, outcome, "motion sent") or line_problem(cycle, oat)
        return (Verdict.MISMATCH, problem) if problem else (Verdict.VERIFIED, how)
    if code in SOLVER_FAULTS:
        return Verdict.MISMATCH, f"the record has fault {code} but the re-solve succeeded"
    solution = cycle.solved
    try:
        recorded = Transform.from_list(solution["motion"])
    except (KeyError, TypeError, ValueError):
        return Verdict.UNVERIFIABLE, "no motion sent and the recorded solution has no motion"
    problem = _differs(recorded, outcome, "solution recorded")
    return (Verdict.MISMATCH, problem) if problem else (Verdict.VERIFIED, f"{how}, not sent")


@dataclass
class _Fast:
    """A cycle on the batch path: its recorded means and the frames they came from."""

    index: int
    job: _Job
    target: FloatArray  #: (M, 3) recorded labelled means, model order
    points: FloatArray  #: (F, N, 3) the frames used, NaN-padded
    tolerance: float
    means: FloatArray | None = None  #: (M, 3) recomputed from `points`


def _fast_inputs(index: int, job: _Job) -> _Fast | None:
    """What the batch path needs, or None when the record does not allow it."""
    cycle, recipe = job.cycle, job.recipe
    casting = cycle.casting
    if recipe is None or not isinstance(job.calibration, Calibration) or not casting:
        return None
    try:
        labels = tuple(casting["labels"])
        target = np.array([casting["mean_markers"][label] for label in labels], dtype=float)
        frames = cycle.measure
        # older recordings have no used_frames (KeyError): the full re-solve decides them
        used = [frames[k] for k in casting["used_frames"] if 0 <= k < len(frames)]
        if labels != recipe.markers.labels or len(used) != casting["frames_used"] or not used:
            return None
        try:
            points = np.array(used)  # (F, N, 3) when every frame has N points
        except ValueError:
            points = _padded(used)
    except (KeyError, TypeError, ValueError):
        return None
    if points.ndim != 3 or points.shape[2] != 3 or points.shape[1] < len(labels):
        return None
    tolerance = job.config.solver.labelling_tolerance(recipe.tolerance)
    return _Fast(index, job, target, points, tolerance)


def _means_match(group: list[_Fast]) -> FloatArray:
    """Per cycle (all of the same shape): do the frames give the recorded means back?

    Each label takes the frame's point nearest its recorded mean; it must be within the
    labelling tolerance, no point may take two labels, and the average over the frames
    must equal the recorded mean to MEAN_TOLERANCE_MM.
    """
    target = np.stack([f.target for f in group])  # (B, M, 3)
    points = np.stack([f.points for f in group])  # (B, F, N, 3)
    tol = np.array([f.tolerance for f in group])
    diff = points[:, :, None, :, :] - target[:, None, :, None, :]
    dist = np.sqrt((diff * diff).sum(axis=-1))  # (B, F, M, N)
    dist[np.isnan(dist)] = np.inf
    nearest = dist.argmin(axis=-1)  # (B, F, M)
    closest = np.take_along_axis(dist, nearest[..., None], axis=-1)[..., 0]
    within = (closest <= tol[:, None, None]).all(axis=(1, 2))
    ordered = np.sort(nearest, axis=-1)
    distinct = ~(ordered[..., 1:] == ordered[..., :-1]).any(axis=(1, 2))
    picked = np.take_along_axis(points, nearest[..., None], axis=2)  # (B, F, M, 3)
    means = picked.mean(axis=1)
    close = np.abs(means - target).max(axis=(1, 2)) <= MEAN_TOLERANCE_MM
    for f, m in zip(group, means, strict=True):
        f.means = m
    return np.asarray(within & distinct & close)


def _padded(frames: list[Frame]) -> FloatArray:
    """Frames of different point counts as one (F, N, 3) array, NaN-padded."""
    out = np.full((len(frames), max(len(a) for a in frames), 3), np.nan)
    for k, a in enumerate(frames):
        out[k, : len(a)] = a
    return out


def _batch(group: list[_Fast]) -> list[tuple[int, Check]]:
    """Re-solve a group sharing config, recipe and calibration in one call."""
    first = group[0].job
    assert first.recipe is not None and isinstance(first.calibration, Calibration)
    try:
        first.calibration.check_matches(first.config)
    except CellFault:
        return [(f.index, _full(f.job)) for f in group]
    means = [f.means for f in group if f.means is not None]
    assert len(means) == len(group), "batch cycles have their means"
    motions = resolve_batch(np.stack(means), first.recipe, first.calibration, first.config)
    finite = np.asarray(np.isfinite(motions.rotation).all(axis=(1, 2)))
    as_sent = _matches_sent([f.job.cycle for f in group], motions.rotation, motions.translation)
    out: list[tuple[int, Check]] = []
    for k, fast in enumerate(group):
        if not finite[k]:
            out.append((fast.index, _full(fast.job)))
            continue
        motion = Transform(motions.rotation[k], motions.translation[k])
        outcome: Outcome = motion
        try:
            check_limits(motion, fast.job.config.limits)
        except OutOfLimits as fault:
            outcome = fault.as_value()
        check = _judge_sent(fast.job.cycle, outcome, bool(as_sent[k]), _BATCH_HOW)
        confirmed = check[0] in (Verdict.VERIFIED, Verdict.FAULT_REPRODUCED)
        out.append((fast.index, check if confirmed else _full(fast.job)))
    return out


_BATCH_HOW = "re-solved (batch)"


def _judge_sent(cycle: CycleRecord, outcome: Outcome, as_sent: bool, how: str) -> Check:
    """`judge`, told whether the outcome is a motion equal to the MOVE recorded within half
    the tolerances (`_matches_sent`): then what `judge` finds, without its per-cycle algebra."""
    if not as_sent or isinstance(outcome, CellFault):
        return judge(cycle, outcome, how)
    move = cycle.move()
    assert move is not None and move["oat"] is not None
    problem = line_problem(cycle, move["oat"])
    return (Verdict.MISMATCH, problem) if problem else (Verdict.VERIFIED, how)


def _matches_sent(cycles: list[CycleRecord], rotation: FloatArray,
                  translation: FloatArray) -> FloatArray:
    """Per cycle: the re-solved motion (rotation (B, 3, 3), translation (B, 3)) equals the
    MOVE recorded within half the tolerances, all cycles at once. Half: the same test done
    one cycle at a time (`judge`) rounds differently, but never by that much, so a True here
    is a True there; anything else is left to `judge`."""
    oat = np.full((len(cycles), 6), np.nan)
    for k, cycle in enumerate(cycles):
        move = cycle.move()
        recorded = move.get("oat") if move else None
        if isinstance(recorded, dict):
            with contextlib.suppress(KeyError, TypeError, ValueError):  # judge tells what it is
                oat[k] = [float(recorded[key]) for key in "xyzoat"]
    sent = matrices_from_oat(oat[:, 3:])
    dt = np.linalg.norm(oat[:, :3] - translation, axis=-1)
    dr = rotation_angles_deg(np.swapaxes(sent, -1, -2) @ rotation)
    return np.asarray((dt <= 0.5 * TOLERANCE_MM) & (dr <= 0.5 * TOLERANCE_DEG))
