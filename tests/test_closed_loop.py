"""Closed-loop groundwork (issue 12): tool markers and [verify] in the config, the
calibration's tool-layout check and file, and the pure correction and drift math."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cellctl.calibration_store import load_calibration, save_calibration
from cellctl.closed_loop import (
    DRIFT_FALSE_ALARM,
    CastingSeen,
    DriftLevel,
    DriftModel,
    chi2_quantile_even,
    chi2_survival_even,
    corrective_motion,
    drift_check,
    home_drift,
    measure_tool,
    plate_in_tool,
    recipe_plate_error,
    solve_measuring,
    verify_window,
)
from cellctl.config import CellConfig, ConfigError, parse_config, parse_recipes_csv
from cellctl.faults import CalibrationInvalid, FaultCode, MarkersInvalid, PositionNotReached
from cellctl.registration import register_batch
from cellctl.sim.robot import RobotErrorModel
from cellctl.sim.scene import Scene
from cellctl.solver import Calibration, calibrate, model_hash, solve_cycle, tool_target
from cellctl.transform import Transform, rotation_vectors, rotations_from_vectors

#: a scalene tool layout of about 250 mm, a fourth ball off the plane
TOOL = {"T1": [-120.0, -40.0, 50.0], "T2": [130.0, -25.0, 50.0], "T3": [15.0, 110.0, 50.0],
        "T4": [-40.0, 45.0, 110.0]}  # fmt: skip
RECIPE = {"code": 7, "name": "DN200", "height": 290.0, "plate_thickness": 20.0,
          "markers": {"A": [-160.0, 0.0, 0.0], "B": [160.0, 0.0, 0.0],
                      "C": [0.0, 160.0, 0.0]}}  # fmt: skip


def config(tool: dict[str, Any] | None = TOOL, **sections: Any) -> CellConfig:
    data: dict[str, Any] = {"limits": {"max_rotation_deg": 180.0}, "recipes": [dict(RECIPE)]}
    if tool is not None:
        data["tool"] = {"markers": tool}
    for key, value in sections.items():
        data[key] = data.get(key, {}) | value if isinstance(value, dict) else value
    return parse_config(data)


def problems(**kw: Any) -> str:
    with pytest.raises(ConfigError) as err:
        config(**kw)
    return str(err.value)


# --- config ---------------------------------------------------------------------------


def test_tool_markers_make_a_closed_loop_cell_and_none_keeps_the_open_loop_one() -> None:
    cfg = config()
    assert cfg.closed_loop and cfg.tool.markers is not None
    assert cfg.tool.markers.labels == ("T1", "T2", "T3", "T4")
    open_loop = config(tool=None)
    assert not open_loop.closed_loop and open_loop.tool.markers is None
    assert open_loop.verify.max_corrections == 2


def test_a_symmetric_tool_layout_is_refused_not_warned() -> None:
    text = problems(tool={"T1": [-100.0, 0.0, 0.0], "T2": [100.0, 0.0, 0.0],
                          "T3": [0.0, 100.0, 0.0]})  # fmt: skip
    assert "tool.markers" in text and "scalene" in text and "T1<->T2" in text


@pytest.mark.parametrize(("tool", "expected"), [
    ({"T1": [0.0, 0.0, 0.0], "T2": [100.0, 0.0, 0.0]}, "at least 3 markers"),
    ({"T1": [0.0, 0.0, 0.0], "T2": [100.0, 0.0, 0.0], "T3": [237.0, 3.0, 0.0]}, "collinear"),
    ({"T1": [0.0, 0.0, 0.0], "T2": [0.5, 0.0, 0.0], "T3": [0.0, 90.0, 0.0]}, "same point"),
    ({"1x": [0.0, 0.0, 0.0], "T2": [100.0, 0.0, 0.0], "T3": [0.0, 90.0, 0.0]}, "labels"),
])  # fmt: skip
def test_tool_markers_are_validated_like_a_recipes(tool: dict[str, Any], expected: str) -> None:
    text = problems(tool=tool)
    assert "tool.markers" in text and expected in text


@pytest.mark.parametrize(("verify", "expected"), [
    ({"frames": 2}, "verify.frames"),
    ({"settle_s": 0.0}, "verify.settle_s"),
    ({"speed": 0.0}, "verify.speed"),
    ({"max_corrections": -1}, "verify.max_corrections"),
    ({"max_correction_mm": 0.0}, "verify.max_correction_mm"),
    ({"position_tolerance_mm": 5.0}, "position_tolerance_mm (5.0) must be below"),
    ({"position_tolerance_deg": 1.5}, "position_tolerance_deg (1.5) must be below"),
    ({"framez": 10}, "did you mean 'frames'"),
])  # fmt: skip
def test_verify_keys_are_checked(verify: dict[str, Any], expected: str) -> None:
    assert expected in problems(verify=verify)


def test_a_recipe_tolerance_overrides_the_cell_default_and_is_bounded_too() -> None:
    cfg = config(verify={"position_tolerance_mm": 0.4, "position_tolerance_deg": 0.1})
    assert cfg.verify.tolerance_for(cfg.recipes[7]) == (0.4, 0.1)
    own = parse_config({"recipes": [RECIPE | {"position_tolerance_mm": 0.8}]})
    assert own.verify.tolerance_for(own.recipes[7]) == (0.8, own.verify.position_tolerance_deg)
    with pytest.raises(ConfigError, match=r"recipe 7: position_tolerance_deg \(2.0\) must be"):
        parse_config({"recipes": [RECIPE | {"position_tolerance_deg": 2.0}]})
    with pytest.raises(ConfigError, match=r"position_tolerance_mm: Input should be greater"):
        parse_config({"recipes": [RECIPE | {"position_tolerance_mm": 0.0}]})


def test_recipe_hash_is_unchanged_by_the_unset_tolerance_keys_and_csv_carries_them() -> None:
    cfg = config(tool=None)
    assert "position_tolerance" not in cfg.recipes_json()
    table = parse_recipes_csv("code,name,height,plate_thickness,position_tolerance_mm,A_x,A_y,A_z,"
                              "B_x,B_y,B_z,C_x,C_y,C_z\n7,DN,290,20,0.3,-160,0,0,160,0,0,0,160,0\n")
    assert table[7].position_tolerance_mm == 0.3 and table[7].position_tolerance_deg is None


# --- calibration: the drawn layout against what is seen at home ------------------------


def calibration_frames(cfg: CellConfig, scene: Scene, n: int = 30) -> list[np.ndarray]:
    scene.rod_visible, scene.valve_visible = True, False
    rng = np.random.default_rng(5)
    return [scene.frame_points(rng) for _ in range(n)]


def honest_scene(cfg: CellConfig, sigma: float = 0.2) -> Scene:
    return Scene(rod=cfg.calibration.rod, tool=cfg.tool.markers, sigma=sigma)


def test_calibration_checks_the_tool_layout_and_keeps_its_pose_at_home() -> None:
    cfg = config()
    scene = honest_scene(cfg)
    cal = calibrate(calibration_frames(cfg, scene), cfg)
    assert cal.tool is not None and cal.tool.frames_used == 30
    assert cal.tool.offset_mm < 0.2 and cal.tool.offset_deg < 0.05
    assert scene.T_C_R0.distance_to(cal.tool.home)[0] < 0.2
    assert cal.model_hash == model_hash(cfg)
    assert Calibration.from_dict(json.loads(json.dumps(cal.to_dict()))).to_dict() == cal.to_dict()


def test_a_tool_that_does_not_match_its_drawing_is_refused_at_calibration() -> None:
    cfg = config()
    shifted = {k: (v[0] + 0.8, v[1], v[2]) for k, v in TOOL.items()}  # drawn 0.8 mm off
    scene = honest_scene(cfg)
    scene.tool = parse_config({"tool": {"markers": shifted}}).tool.markers
    with pytest.raises(CalibrationInvalid, match=r"0\.8\d mm .* off the T-rod's frame") as err:
        calibrate(calibration_frames(cfg, scene), cfg)
    assert err.value.code is FaultCode.CALIBRATION_INVALID
    scene.tool_visible = False
    with pytest.raises(CalibrationInvalid, match="calibration tool markers: "):
        calibrate(calibration_frames(cfg, scene), cfg)


def test_a_tool_block_that_is_malformed_is_refused_naming_its_key() -> None:
    cfg = config()
    d = calibrate(calibration_frames(cfg, honest_scene(cfg)), cfg).to_dict()
    d["tool"]["frames_used"] = 0
    with pytest.raises(CalibrationInvalid, match=r"calibration tool\.frames_used"):
        Calibration.from_dict(d)
    d["tool"] = {"home": d["T_C_R0"]}
    with pytest.raises(CalibrationInvalid, match="calibration tool: expected an object"):
        Calibration.from_dict(d)


def test_model_hash_covers_the_tool_and_stays_as_it_was_without_one() -> None:
    open_loop = config(tool=None)
    rod = open_loop.calibration.rod.markers
    before = {"method": "kabsch", "markers": [[k, *v] for k, v in rod.items()]}
    old = hashlib.sha256(json.dumps(before, separators=(",", ":")).encode()).hexdigest()
    assert model_hash(open_loop) == old  # an open-loop cell's calibration files stay valid
    moved = dict(TOOL) | {"T4": [-40.0, 45.0, 111.0]}
    assert len({old, model_hash(config()), model_hash(config(tool=moved))}) == 3


def test_an_older_calibration_file_reads_as_mismatched_never_a_crash(tmp_path: Path) -> None:
    open_loop, closed = config(tool=None), config()
    scene = honest_scene(closed)
    path = tmp_path / "calibration.json"
    old_style = calibrate(calibration_frames(open_loop, scene), open_loop)
    assert old_style.tool is None and "tool" not in old_style.to_dict()  # a file as before
    save_calibration(old_style, path)
    assert load_calibration(path, open_loop)[0] is not None
    cal, reason = load_calibration(path, closed)
    assert cal is None and "mismatched" in reason and "tool marker layout" in reason
    save_calibration(calibrate(calibration_frames(closed, scene), closed), path)
    assert load_calibration(path, closed)[0] is not None
    cal, reason = load_calibration(path, open_loop)
    assert cal is None and "mismatched" in reason


# --- the correction -------------------------------------------------------------------


def truth_cycle(cfg: CellConfig, t_cr0_cal: Transform) -> tuple[Scene, Transform]:
    """A casting placed noise-free, and the motion solved with calibration `t_cr0_cal`."""
    scene = Scene(sigma=0.0, valve=cfg.recipes[7].markers)
    scene.place_casting(np.random.default_rng(3))
    cmd = t_cr0_cal.inverse() @ scene.T_C_V @ tool_target(cfg.recipes[7], cfg.tool)
    return scene, cmd


CALIBRATION_ERROR = Transform.from_rpy(0.8, -0.6, 0.4, 0.1, -0.05, 0.08)


@pytest.mark.parametrize(("calibration_error", "after_one", "after_two"), [
    (Transform.identity(), 1e-9, 1e-9),
    # a wrong T_C_R0 leaves a second-order residual: its rotation error times E
    (CALIBRATION_ERROR, 0.03, 1e-3),
])  # fmt: skip
def test_noise_free_the_correction_cancels_a_known_robot_error(
    calibration_error: Transform, after_one: float, after_two: float
) -> None:
    cfg = config()
    recipe = cfg.recipes[7]
    robot_error = Transform.from_rpy(1.2, -0.9, 1.4, 0.2, -0.3, 0.25)  # E, in the tool frame
    scene, cmd = truth_cycle(cfg, Scene().T_C_R0 @ calibration_error)
    errors = []
    for _ in range(3):
        seen_tool = scene.T_C_R0 @ cmd @ robot_error  # where the tool really went, in {C}
        errors.append(recipe_plate_error(seen_tool, scene.T_C_V, recipe, cfg.tool))
        cmd = corrective_motion(cmd, errors[-1], cfg.verify)
    assert errors[0].position_mm > 1.0  # open loop misses (robot and calibration)
    assert errors[1].position_mm < after_one and errors[1].angle_deg < after_one
    assert errors[2].position_mm < after_two and errors[2].angle_deg < after_two
    assert errors[2].within(max(after_two, 1e-6), max(after_two, 1e-6))


def test_a_smooth_pose_dependent_error_is_cancelled_to_hundredths_in_one_correction() -> None:
    cfg = config()
    recipe = cfg.recipes[7]
    model = RobotErrorModel(seed=4, repeatability_mm=0.0)
    scene, cmd = truth_cycle(cfg, Scene().T_C_R0)
    error = recipe_plate_error(scene.T_C_R0 @ cmd @ model.systematic(cmd), scene.T_C_V, recipe,
                               cfg.tool)  # fmt: skip
    corrected = corrective_motion(cmd, error, cfg.verify)
    after = recipe_plate_error(scene.T_C_R0 @ corrected @ model.systematic(corrected),
                               scene.T_C_V, recipe, cfg.tool)  # fmt: skip
    assert error.position_mm > 0.5
    assert after.position_mm < 0.02 and after.angle_deg < 0.01


def test_the_error_is_taken_at_the_plate_centre() -> None:
    cfg = config()
    recipe = cfg.recipes[7]
    target = tool_target(recipe, cfg.tool)
    lever = recipe.plate_thickness + cfg.tool.flange_thickness
    assert plate_in_tool(recipe, cfg.tool).translation.tolist() == [0.0, 0.0, -lever]
    tilted = target @ Transform.from_rpy(0.0, 0.0, 0.0, 0.5, 0.0, 0.0)  # about the tool origin
    error = recipe_plate_error(tilted, Transform.identity(), recipe, cfg.tool)
    assert error.angle_deg == pytest.approx(0.5)
    assert error.position_mm == pytest.approx(2 * lever * math.sin(math.radians(0.25)))


@pytest.mark.parametrize(("error_motion", "refused"), [
    (Transform.from_translation(4.9, 0.0, 0.0), False),
    (Transform.from_translation(3.0, -4.2, 0.0), True),  # 5.16 mm
    (Transform.from_rpy(0.0, 0.0, 0.0, 0.0, 0.0, 1.1), True),
])  # fmt: skip
def test_a_correction_beyond_its_bounds_is_position_not_reached(error_motion: Transform,
                                                                refused: bool) -> None:  # fmt: skip
    cfg = config()
    recipe = cfg.recipes[7]
    target = tool_target(recipe, cfg.tool)
    # the plate (not the tool origin) off by error_motion, seen relative to the casting
    t_rp = plate_in_tool(recipe, cfg.tool)
    seen = target @ t_rp @ error_motion @ t_rp.inverse()
    error = recipe_plate_error(seen, Transform.identity(), recipe, cfg.tool)
    if not refused:
        assert corrective_motion(Transform.identity(), error, cfg.verify) is not None
        return
    with pytest.raises(PositionNotReached, match=r"exceeds verify\.max_correction") as err:
        corrective_motion(Transform.identity(), error, cfg.verify)
    assert err.value.code is FaultCode.POSITION_NOT_REACHED == 14


# --- the drift at home ----------------------------------------------------------------


def test_chi_square_levels_are_the_stated_false_alarm_rates() -> None:
    alarm = chi2_quantile_even(DRIFT_FALSE_ALARM)
    assert chi2_survival_even(alarm, 6) == pytest.approx(1e-5, rel=1e-9)
    assert chi2_survival_even(0.0, 6) == 1.0
    assert alarm == pytest.approx(33.107, abs=1e-3)  # chi2.isf(1e-5, 6)


def test_a_known_bump_is_recovered_and_levels_follow_its_size() -> None:
    tool = np.array(list(TOOL.values()))
    model = DriftModel.for_layout(tool, sigma_mm=0.4, frames=50, reference_frames=100,
                                  repeatability_mm=0.03)  # fmt: skip
    reference = Scene().T_C_R0
    assert drift_check(reference, reference, model).level is DriftLevel.OK
    bump = Transform.from_rpy(0.3, -0.2, 0.1, 0.05, 0.0, 0.0)
    seen = reference @ bump
    check = drift_check(seen, reference, model)
    assert check.translation_mm == pytest.approx(math.sqrt(0.14))
    assert check.rotation_deg == pytest.approx(0.05)
    assert np.allclose(check.drift.matrix(), bump.matrix())
    assert check.level is DriftLevel.ALARM
    small = drift_check(reference @ Transform.from_translation(0.1, 0.0, 0.0), reference, model)
    assert small.level is not DriftLevel.ALARM
    assert 0.1 < model.alarm_translation_mm() < 1.0


def test_the_drift_statistic_of_noise_alone_is_chi_square_with_six_dof() -> None:
    """The stated covariance is the fit's own: the noise-only statistic has mean 6."""
    tool = np.array(list(TOOL.values()))
    rng = np.random.default_rng(11)
    n, sigma, k, k_ref = 20000, 0.4, 20, 100
    model = DriftModel.for_layout(tool, sigma, k, k_ref)
    seen = tool + rng.normal(0.0, sigma / math.sqrt(k), (n, *tool.shape))
    ref = tool + rng.normal(0.0, sigma / math.sqrt(k_ref), (n, *tool.shape))
    r_s, t_s, _ = register_batch(tool, seen)
    r_r, t_r, _ = register_batch(tool, ref)
    r_d = np.swapaxes(r_r, -1, -2) @ r_s
    t_d = np.einsum("nji,nj->ni", r_r, t_s - t_r)
    stats = model.statistics_batch(r_d, t_d)
    assert stats.mean() == pytest.approx(6.0, rel=0.05)
    assert np.mean(stats > chi2_quantile_even(0.05)) == pytest.approx(0.05, abs=0.006)


def test_solve_cycle_still_works_with_a_closed_loop_calibration() -> None:
    cfg = config()
    scene = honest_scene(cfg, sigma=0.0)
    cal = calibrate(calibration_frames(cfg, scene, 3), cfg)
    scene.rod_visible, scene.tool_visible, scene.valve_visible = False, False, True
    scene.valve = cfg.recipes[7].markers
    scene.place_casting(np.random.default_rng(8))
    sol = solve_cycle([scene.frame_points(np.random.default_rng(1))], cfg.recipes[7], cal, cfg)
    ideal = scene.T_C_R0.inverse() @ scene.T_C_V @ tool_target(cfg.recipes[7], cfg.tool)
    assert sol.motion.distance_to(ideal)[0] < 1e-6


def test_rotation_vectors_round_trip_up_to_and_at_180_degrees() -> None:
    rng = np.random.default_rng(2)
    axes = rng.normal(size=(500, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0.0, math.pi - 1e-3, 496), [0.0, 1e-9, math.pi - 1e-8,
                                                                     math.pi]])  # fmt: skip
    r = rotations_from_vectors(axes * angles[:, None])
    back = rotations_from_vectors(rotation_vectors(r))
    assert np.abs(back - r).max() < 1e-7
    assert np.allclose(np.linalg.norm(rotation_vectors(r), axis=1), angles, atol=1e-7)


# --- the windows of a closed-loop cell: the tool first, then the casting ----------------


def measured_cycle(cfg: CellConfig, seed: int = 8) -> tuple[Scene, Calibration, Any, Any]:
    """A calibration, a casting placed, and the Measuring window solved tool first."""
    scene = honest_scene(cfg)
    cal = calibrate(calibration_frames(cfg, scene), cfg)
    scene.rod_visible, scene.tool_visible, scene.valve_visible = False, True, True
    scene.valve = cfg.recipes[7].markers
    scene.place_casting(np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    tool, solution = solve_measuring([scene.frame_points(rng) for _ in range(10)],
                                     cfg.recipes[7], cal, cfg)
    return scene, cal, tool, solution


def verification_frames(scene: Scene, solution: Any, n: int = 30) -> list[np.ndarray]:
    scene.T_R0_R = solution.motion  # a perfect robot: the tool where it was sent
    rng = np.random.default_rng(3)
    return [scene.frame_points(rng) for _ in range(n)]


def test_the_measuring_window_labels_the_tool_first_then_the_casting_among_the_rest() -> None:
    cfg = config()
    scene, cal, tool, solution = measured_cycle(cfg)
    assert tool.frames_used == 10 and scene.T_C_R0.distance_to(tool.pose)[0] < 0.3
    ideal = scene.T_C_R0.inverse() @ scene.T_C_V @ tool_target(cfg.recipes[7], cfg.tool)
    assert solution.motion.distance_to(ideal)[0] < 1.0
    assert cal.tool is not None
    assert home_drift(tool, cal.tool, cfg).level is DriftLevel.OK


def test_a_verification_measures_the_plate_against_the_casting_and_refines_it() -> None:
    cfg = config()
    scene, cal, _, solution = measured_cycle(cfg)
    casting = CastingSeen.of(solution)
    predicted = cal.T_C_R0 @ solution.motion
    seen = verify_window(verification_frames(scene, solution), cfg.recipes[7], casting,
                         predicted, cfg)
    assert seen.casting_frames == 30 and seen.casting_shift_mm is not None
    assert seen.error.within(*cfg.verify.tolerance_for(cfg.recipes[7]))
    # the refined casting is closer to the truth than the Measuring window's alone
    assert (scene.T_C_V.distance_to(seen.T_C_V)[0]
            <= scene.T_C_V.distance_to(casting.T_C_V)[0] + 0.05)
    # the plate hides the casting: the Measuring window's pose stands
    scene.valve_visible = False
    hidden = verify_window(verification_frames(scene, solution), cfg.recipes[7], casting,
                           predicted, cfg)
    assert hidden.casting_frames == 0 and hidden.casting_shift_mm is None
    assert hidden.T_C_V.distance_to(casting.T_C_V)[0] == 0.0


def test_a_casting_that_moved_before_the_verification_is_markers_invalid() -> None:
    cfg = config()
    scene, cal, _, solution = measured_cycle(cfg)
    scene.T_C_V = Transform.from_translation(2.0, 0.0, 0.0) @ scene.T_C_V  # knocked
    with pytest.raises(MarkersInvalid, match="the casting moved"):
        verify_window(verification_frames(scene, solution), cfg.recipes[7],
                      CastingSeen.of(solution), cal.T_C_R0 @ solution.motion, cfg)


def test_a_second_casting_in_every_verification_frame_is_refused_not_taken_for_hidden(
        ) -> None:
    """Every frame holds the casting and a whole second copy of it: each frame is refused as
    two copies, and the window is a second casting (MARKERS_INVALID), not a casting the
    plate hides (which would let the Measuring pose stand)."""
    cfg = config()
    scene, cal, _, solution = measured_cycle(cfg)
    other = scene.T_C_V.apply(cfg.recipes[7].markers.points()) + np.array([400.0, 0.0, 0.0])
    frames = [np.vstack([f, other]) for f in verification_frames(scene, solution)]
    with pytest.raises(MarkersInvalid, match="verification: only 0 of 30 frames"):
        verify_window(frames, cfg.recipes[7], CastingSeen.of(solution),
                      cal.T_C_R0 @ solution.motion, cfg)


def test_no_tool_where_it_is_predicted_is_markers_invalid() -> None:
    cfg = config()
    scene, cal, _, solution = measured_cycle(cfg)
    frames = verification_frames(scene, solution)
    far = cal.T_C_R0 @ solution.motion @ Transform.from_translation(0.0, 0.0, 200.0)
    with pytest.raises(MarkersInvalid, match="tool markers"):
        measure_tool(frames, cfg, far)
