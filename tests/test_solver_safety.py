"""Solver safety (issue 10): never solve the wrong casting, and say so when it cannot tell.

Each case is a real solve through `solve_cycle` on unlabelled, shuffled frames with
noise; the verdict is the exit a cycle would take (a MOVE, or a fault code).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from cellctl.config import CellConfig, layout_warnings
from cellctl.faults import CellFault, FaultCode, MarkersInvalid
from cellctl.labelling import (
    Body,
    chi2_quantile,
    chi2_sf,
    label_body,
    label_frame,
    rms_limit,
    second_instance,
)
from cellctl.solver import Calibration, calibrate, solve_cycle, solve_cycles, solve_motions
from cellctl.transform import Transform

VALVE = {"A": (-150.0, 0.0, 0.0), "B": (150.0, 0.0, 0.0), "C": (0.0, 150.0, 0.0)}
SCALENE = {"A": (-180.0, 0.0, 0.0), "B": (150.0, 0.0, 0.0), "C": (40.0, 170.0, 0.0)}
OFF_PLANE = VALVE | {"D": (0.0, 60.0, 80.0)}
HOME = Transform.from_rpy(300.0, 0.0, 500.0, 0.0, 0.0, 20.0)
SIGMA = 0.4


def make_cfg(markers: dict[str, tuple[float, float, float]] = VALVE,
             **solver: Any) -> CellConfig:  # fmt: skip
    return CellConfig.model_validate({
        "solver": solver,
        "tool": {"flange_thickness": 40.0},
        "limits": {"max_rotation_deg": 180.0, "max_tilt_deg": 180.0},
        "recipes": {7: {"code": 7, "name": "v7", "height": 200.0, "plate_thickness": 40.0,
                        "tolerance": 1.0, "markers": {"markers": markers}}},
    })  # fmt: skip


def window(rng: np.random.Generator, bodies: list[np.ndarray], k: int = 10, strays: int = 1,
           extra: np.ndarray | None = None) -> list[np.ndarray]:  # fmt: skip
    """k shuffled noisy frames of the given point sets (each (M, 3) in {C}) plus strays."""
    out = []
    for _ in range(k):
        pts = [b + rng.normal(0.0, SIGMA, b.shape) for b in bodies]
        pts.append(rng.uniform(-1500, 1500, (strays, 3)))
        if extra is not None:
            pts.append(extra)
        cloud = np.vstack(pts)
        out.append(cloud[rng.permutation(len(cloud))])
    return out


def calibration(cfg: CellConfig, rng: np.random.Generator) -> Calibration:
    rod = HOME.apply(cfg.calibration.rod.points())
    return calibrate(window(rng, [rod], k=100), cfg)


def casting(x: float, y: float, yaw_deg: float) -> Transform:
    return Transform.from_rpy(x, y, 0.0, 0.0, 0.0, yaw_deg)


def code_of(err: pytest.ExceptionInfo[CellFault]) -> FaultCode:
    return err.value.code


# --- 1. a second casting of the recipe in view --------------------------------------------


def test_a_second_casting_with_the_targets_marker_hidden_is_refused() -> None:
    """The issue's case: C of the target hidden, the next casting 513 mm away complete."""
    rng = np.random.default_rng(1)
    cfg = make_cfg()
    cal = calibration(cfg, rng)
    model = cfg.recipes[7].markers.points()
    target, other = casting(0.0, 0.0, 0.0), casting(480.0, 180.0, 30.0)
    frames = window(rng, [target.apply(model)[:2], other.apply(model)])
    with pytest.raises(MarkersInvalid, match="second casting") as err:
        solve_cycle(frames, cfg.recipes[7], cal, cfg)
    assert code_of(err) is FaultCode.MARKERS_INVALID


def test_both_castings_whole_are_ambiguous_without_a_work_area() -> None:
    rng = np.random.default_rng(2)
    cfg = make_cfg()
    cal = calibration(cfg, rng)
    model = cfg.recipes[7].markers.points()
    frames = window(rng, [casting(0, 0, 0).apply(model), casting(480, 180, 30).apply(model)])
    with pytest.raises(MarkersInvalid, match="ambiguous"):
        solve_cycle(frames, cfg.recipes[7], cal, cfg)


def _work_area_around(point_c: np.ndarray, half: float = 60.0) -> dict[str, list[float]]:
    """A box in {R0} of +/-half mm around a point given in {C}."""
    p = HOME.inverse().apply(point_c)
    return {axis: [float(v - half), float(v + half)] for axis, v in zip("xyz", p, strict=True)}


def test_a_work_area_takes_the_casting_in_it_and_ignores_the_other() -> None:
    rng = np.random.default_rng(3)
    target, other = casting(20.0, -30.0, 10.0), casting(480.0, 180.0, 30.0)
    cfg = make_cfg(work_area=_work_area_around(target.translation))
    cal = calibration(cfg, rng)
    model = cfg.recipes[7].markers.points()
    sol = solve_cycle(window(rng, [target.apply(model), other.apply(model)]), cfg.recipes[7],
                      cal, cfg)  # fmt: skip
    dt, dr = sol.casting.pose.distance_to(target)
    assert dt < 1.0 and dr < 0.3
    # the target's C hidden: the other casting is outside the area, so nothing is solved
    with pytest.raises(MarkersInvalid, match=r"C not found|outside solver.work_area") as err:
        solve_cycle(window(rng, [target.apply(model)[:2], other.apply(model)]), cfg.recipes[7],
                    cal, cfg)  # fmt: skip
    assert code_of(err) is FaultCode.MARKERS_INVALID


def test_a_casting_outside_the_work_area_is_refused() -> None:
    rng = np.random.default_rng(4)
    cfg = make_cfg(work_area=_work_area_around(np.zeros(3)))
    cal = calibration(cfg, rng)
    model = cfg.recipes[7].markers.points()
    with pytest.raises(MarkersInvalid, match=r"outside solver\.work_area"):
        solve_cycle(window(rng, [casting(300.0, 0.0, 0.0).apply(model)]), cfg.recipes[7], cal,
                    cfg)  # fmt: skip


def test_work_area_bounds_are_validated() -> None:
    with pytest.raises(ValueError, match="min < max"):
        make_cfg(work_area={"x": [10, -10], "y": [0, 1], "z": [0, 1]})


def test_random_strays_at_model_distances_do_not_refuse_a_clean_window() -> None:
    """A stray pair at a model distance in one frame is not a casting: it must repeat."""
    rng = np.random.default_rng(5)
    cfg = make_cfg()
    body = Body.of(cfg.recipes[7].markers, cfg.solver, 1.0)
    pose = casting(0, 0, 0)
    frames = window(rng, [pose.apply(body.model)], strays=0)
    frames[3] = np.vstack([frames[3], [[900.0, 0.0, 0.0], [1200.0, 0.0, 0.0]]])  # 300 = AB
    avg = label_body(frames, body)
    assert second_instance(avg.leftovers, body) is None
    frames[6] = np.vstack([frames[6], [[900.5, 0.0, 0.0], [1200.0, 0.3, 0.0]]])  # it repeats
    assert "second casting" in str(second_instance(label_body(frames, body).leftovers, body))


def test_what_is_left_can_be_labelled_as_the_next_body() -> None:
    """The closed loop's shape: label one body, then another among what it left."""
    rng = np.random.default_rng(6)
    cfg = make_cfg()
    tool = Body.of(cfg.calibration.rod, cfg.solver)
    cast = Body.of(cfg.recipes[7].markers, cfg.solver, 1.0)
    frames = window(rng, [HOME.apply(tool.model), casting(0, 0, 0).apply(cast.model)])
    first = label_body(frames, tool)
    assert first.frames_used == 10 and all(len(c) == 4 for c in first.consumed)
    left = first.leftovers.frame_points()
    assert [len(p) for p in left] == [4] * 10  # 3 casting markers and the stray
    second = label_body(left, cast)
    np.testing.assert_allclose(second.points, casting(0, 0, 0).apply(cast.model), atol=0.6)


# --- 2. an upside-down casting with a symmetric layout -----------------------------------


def test_an_upside_down_symmetric_casting_is_solved_as_the_half_turn() -> None:
    """Nothing tells these apart by geometry: the cell solves the turned-over casting as a
    right-way-up one turned a half turn about its y axis (through the origin and C)."""
    rng = np.random.default_rng(7)
    cfg = make_cfg()
    cal = calibration(cfg, rng)
    model = cfg.recipes[7].markers.points()
    upside_down = casting(0, 0, 0) @ Transform.from_rpy(0, 0, 0, 180.0, 0, 0)  # about x
    sol = solve_cycle(window(rng, [upside_down.apply(model)]), cfg.recipes[7], cal, cfg)
    as_solved = upside_down @ Transform.from_rpy(0, 0, 0, 0, 180.0, 0)  # A and B swapped
    dt, dr = sol.casting.pose.distance_to(as_solved)
    assert dt < 1.0 and dr < 0.3
    assert sol.casting.pose.distance_to(upside_down)[1] > 179.0


@pytest.mark.parametrize("markers", [SCALENE, OFF_PLANE])
def test_a_scalene_or_off_plane_layout_refuses_an_upside_down_casting(
    markers: dict[str, tuple[float, float, float]],
) -> None:
    rng = np.random.default_rng(8)
    cfg = make_cfg(markers)
    cal = calibration(cfg, rng)
    model = cfg.recipes[7].markers.points()
    upside_down = casting(0, 0, 0) @ Transform.from_rpy(0, 0, 0, 180.0, 0, 0)
    with pytest.raises(MarkersInvalid, match="upside down") as err:
        solve_cycle(window(rng, [upside_down.apply(model)]), cfg.recipes[7], cal, cfg)
    assert code_of(err) is FaultCode.MARKERS_INVALID
    assert not [w for w in layout_warnings(cfg) if w.startswith("recipe")]


def test_check_config_says_what_the_cell_does_with_a_symmetric_layout() -> None:
    (warning,) = [w for w in layout_warnings(make_cfg()) if w.startswith("recipe")]
    for words in ("A<->B", "upside down", "half turn", "no fault", "scalene",
                  "fourth marker off the marker plane"):  # fmt: skip
        assert words in warning


# --- 3. a ghost close to a ball -----------------------------------------------------------


@pytest.mark.parametrize("gap", [3.2, 3.3, 6.0])
def test_a_ghost_near_a_ball_refuses_the_frame(gap: float) -> None:
    cfg = make_cfg()
    body = Body.of(cfg.recipes[7].markers, cfg.solver, 1.0)
    assert gap < 2 * body.tol  # the ghost radius scales with the labelling tolerance
    pts = casting(0, 0, 0).apply(body.model)
    ghost = pts[2] + [gap, 0.0, 0.0]
    with pytest.raises(MarkersInvalid, match="ghost"):
        label_frame(np.vstack([pts, ghost]), cfg.recipes[7].markers, cfg.solver, 1.0)


def test_a_ghost_in_every_frame_refuses_the_window_and_in_a_few_is_dropped() -> None:
    rng = np.random.default_rng(9)
    cfg = make_cfg()
    cal = calibration(cfg, rng)
    model = cfg.recipes[7].markers.points()
    pose = casting(10, 20, 30)
    ghost = pose.apply(model)[0] + [0.0, 3.25, 0.0]
    with pytest.raises(MarkersInvalid, match="ghost") as err:
        solve_cycle(window(rng, [pose.apply(model)], extra=ghost[None]), cfg.recipes[7], cal,
                    cfg)  # fmt: skip
    assert code_of(err) is FaultCode.MARKERS_INVALID
    frames = window(rng, [pose.apply(model)])
    for k in (2, 7):
        frames[k] = np.vstack([frames[k], ghost])
    sol = solve_cycle(frames, cfg.recipes[7], cal, cfg)
    rejected = sol.casting.rejected
    assert [r.frame for r in rejected] == [2, 7] and "ghost" in rejected[0].reason
    assert sol.casting.pose.distance_to(pose)[0] < 1.0


# --- 4. the residual bound from the chi-square distribution ---------------------------------


def test_chi_square_tail_and_quantile() -> None:
    for x, dof in ((3.8415, 1), (5.9915, 2), (7.8147, 3), (12.592, 6), (36.415, 24)):
        assert chi2_sf(x, dof) == pytest.approx(0.05, abs=1e-4)
    assert chi2_sf(chi2_quantile(1e-6, 6), 6) == pytest.approx(1e-6, rel=1e-6)
    # 3 markers: 3 degrees of freedom; 4 markers: 6
    assert rms_limit(3, 1.0) == pytest.approx(math.sqrt(chi2_quantile(1e-6, 3) / 3))
    assert rms_limit(4, 0.4, 1.0) == pytest.approx(0.4 * math.sqrt(chi2_quantile(1e-6, 6) / 4)
                                                   + 1.0)  # fmt: skip


def test_calibrations_keep_every_true_frame() -> None:
    """At sigma 0.4 the old 4-sigma distance gate dropped a frame in ~4 % of 100-frame
    calibrations; the chi-square bound drops one in 1e-6 frames."""
    rng = np.random.default_rng(10)
    cfg = make_cfg()
    assert all(calibration(cfg, rng).frames_used == 100 for _ in range(40))


# --- the record carries frames as data --------------------------------------------------


def test_the_solution_records_used_and_rejected_frames_as_data() -> None:
    rng = np.random.default_rng(11)
    cfg = make_cfg()
    cal = calibration(cfg, rng)
    model = cfg.recipes[7].markers.points()
    frames = window(rng, [casting(0, 0, 0).apply(model)])
    frames[4] = frames[4][:1]
    d = json.loads(json.dumps(solve_cycle(frames, cfg.recipes[7], cal, cfg).to_dict()))["casting"]
    assert d["used_frames"] == [0, 1, 2, 3, 5, 6, 7, 8, 9] and d["frames_used"] == 9
    assert d["rejected"][0]["frame"] == 4 and "points" in d["rejected"][0]["reason"]


# --- every accepted solution is the truth ---------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    x=st.floats(-150, 150), y=st.floats(-150, 150), yaw=st.floats(-180, 180),
    strays=st.integers(0, 6),
    second=st.sampled_from([None, "whole", "two", "one"]),
    hidden=st.sampled_from([(), (0,), (2,), (0, 1)]),
    hidden_in=st.integers(0, 10),
    layout=st.sampled_from([VALVE, SCALENE]),
    area=st.booleans(),
)  # fmt: skip
# found by this test: the target whole in one frame only, beside a whole second casting
@example(seed=0, x=0.0, y=0.0, yaw=0.0, strays=0, second="whole", hidden=(0, 1), hidden_in=9,
         layout=VALVE, area=False)
def test_an_accepted_solution_is_always_the_target(
    seed: int, x: float, y: float, yaw: float, strays: int, second: str | None,
    hidden: tuple[int, ...], hidden_in: int, layout: dict[str, Any], area: bool,
) -> None:  # fmt: skip
    rng = np.random.default_rng(seed)
    target = casting(x, y, yaw)
    cfg = make_cfg(layout, **({"work_area": _work_area_around(target.translation, 160.0)}
                              if area else {}))  # fmt: skip
    cal = calibration(cfg, rng)
    model = cfg.recipes[7].markers.points()
    other = casting(x + 500.0 * math.cos(yaw), y + 500.0 * math.sin(yaw), yaw + 40.0)
    keep = {"whole": 3, "two": 2, "one": 1}
    bodies = [] if second is None else [other.apply(model)[: keep[second]]]
    frames = window(rng, [target.apply(model), *bodies], strays=strays)
    shown = [i for i in range(3) if i not in hidden]
    for k in range(hidden_in):  # the target's markers hidden in some frames
        seen = target.apply(model)[shown] + rng.normal(0.0, SIGMA, (len(shown), 3))
        rest = [p for p in frames[k] if np.linalg.norm(target.apply(model) - p, axis=1).min() > 5]
        frames[k] = np.vstack([seen, *[np.array(rest).reshape(-1, 3)]])
    try:
        sol = solve_cycle(frames, cfg.recipes[7], cal, cfg)
    except CellFault as fault:
        assert fault.code in (FaultCode.MARKERS_INVALID, FaultCode.OUT_OF_LIMITS)
        return
    dt, dr = sol.casting.pose.distance_to(target)
    assert dt < 2.0 and dr < 0.5, (dt, dr)


def test_a_model_with_markers_inside_the_ghost_radius_is_a_config_error() -> None:
    close = {"A": (-150.0, 0.0, 0.0), "B": (150.0, 0.0, 0.0), "C": (0.0, 150.0, 0.0),
             "D": (0.0, 158.0, 0.0)}  # fmt: skip
    with pytest.raises(ValueError, match=r"two markers are 8.0 mm apart, within twice"):
        make_cfg(close)


# --- many windows solved together (replay --full) ---------------------------------------------


def _same_answer(alone: Any, together: Any) -> None:
    """`solve_cycle`'s outcome (a CycleSolution or the fault raised) and `solve_cycles`'."""
    if isinstance(alone, CellFault):
        assert type(together) is type(alone) and together.code is alone.code
        assert together.reason == alone.reason
        return
    assert not isinstance(together, CellFault), together
    np.testing.assert_allclose(together.motion.matrix(), alone.motion.matrix(), atol=1e-9)
    assert together.casting.used == alone.casting.used
    assert together.casting.rejected == alone.casting.rejected
    assert together.casting.labels == alone.casting.labels


def test_windows_solved_together_give_each_its_own_answer() -> None:
    """`solve_cycles` over a mix of windows (clean, strays, markers hidden in some or all
    frames or in frame 0, frames of other sizes, empty frames, none, a ghost in every frame
    or in frame 0, a NaN, two castings, a casting out of limits, a body that moved a little
    or far) gives every window exactly what `solve_cycle` gives it, and
    `solve_motions` its motion or fault."""
    rng = np.random.default_rng(12)
    cfg = make_cfg()
    cal = calibration(cfg, rng)
    recipe = cfg.recipes[7]
    model = recipe.markers.points()
    windows: list[list[np.ndarray]] = []
    for n in range(24):  # four windows of each shape: they share one batched fit
        pose = casting(*rng.uniform(-150, 150, 2), rng.uniform(-180, 180))
        windows.append(window(rng, [pose.apply(model)], strays=n % 6))
    pose = casting(10.0, 20.0, 30.0)
    hidden = window(rng, [pose.apply(model)], strays=2)
    for k in (1, 4):
        hidden[k] = hidden[k][:2]  # a few frames short of a marker: other sizes
    windows.append(hidden)
    windows.append(window(rng, [pose.apply(model)[:2]], strays=3))  # a marker always hidden
    windows.append([np.zeros((0, 3))] * 10)  # empty frames
    windows.append([])  # no frames at all
    ghost = pose.apply(model)[0] + [0.0, 3.25, 0.0]
    windows.append(window(rng, [pose.apply(model)], extra=ghost[None]))
    nan = window(rng, [pose.apply(model)], strays=2)
    nan[3][0, 1] = np.nan
    windows.append(nan)
    windows.append(window(rng, [pose.apply(model), casting(480, 180, 30).apply(model)]))
    windows.append(window(rng, [casting(0, 0, 0).apply(model)[:2],
                                casting(480, 180, 30).apply(model)]))  # fmt: skip
    windows.append(window(rng, [casting(5000.0, 0.0, 0.0).apply(model)]))  # out of limits
    short_first = window(rng, [pose.apply(model)], strays=2)
    short_first[0] = short_first[0][:3]  # frame 0 may lack a marker: labelled from frame 1
    windows.append(short_first)
    ghost_first = window(rng, [pose.apply(model)], strays=0)
    ghost_first[0] = np.vstack([ghost_first[0], ghost[None]])
    windows.append(ghost_first)
    # the body moved: within the tolerance of frame 0 both ways, so every frame carries but
    # the minority side is dropped; or far after frame 3, so the 6 frames after the move are
    # labelled fully, not carried, and the 4 before it dropped
    for shifts in ([0.0] + [3.0] * 5 + [-3.0] * 4, [0.0] * 4 + [20.0] * 6):
        shaken = window(rng, [pose.apply(model)], strays=0)
        windows.append([f + np.array([dx, 0.0, 0.0]) for f, dx in zip(shaken, shifts, strict=True)])
    found = solve_cycles(windows, recipe, cal, cfg)
    motions = solve_motions(windows, recipe, cal, cfg)
    assert len(found) == len(windows) == len(motions)
    for frames, together, motion in zip(windows, found, motions, strict=True):
        try:
            alone: Any = solve_cycle(frames, recipe, cal, cfg)
        except CellFault as fault:
            alone = fault
        _same_answer(alone, together)
        if isinstance(together, CellFault):
            assert type(motion) is type(together) and str(motion) == str(together)
        else:
            assert np.array_equal(motion.matrix(), together.motion.matrix())
    kinds = {type(f).__name__ for f in found}
    assert {"CycleSolution", "MarkersInvalid", "SolutionOutOfLimits"} <= kinds
