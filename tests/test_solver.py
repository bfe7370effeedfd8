"""The solver chain against independently composed ground truth, noise bounds, calibration I/O."""

from __future__ import annotations

import copy
import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.config import CellConfig, Limits, Recipe
from cellctl.faults import CalibrationInvalid, MarkersInvalid, OutOfLimits
from cellctl.solver import (
    Calibration,
    SolutionOutOfLimits,
    calibrate,
    check_limits,
    cross_point_errors,
    model_hash,
    register,
    register_batch,
    resolve_batch,
    solve_cycle,
    tool_target,
)
from cellctl.transform import Transform

#: per test, not a global profile: other test files keep their own settings
EXAMPLES = settings(max_examples=40, deadline=None)

VALVE = {"A": (-150.0, 0.0, 0.0), "B": (150.0, 0.0, 0.0), "C": (0.0, 150.0, 0.0)}
ROD = {
    "D": (-100.0, 0.0, 0.0),
    "E": (100.0, 0.0, 0.0),
    "F": (0.0, 50.0, 0.0),
    "G": (0.0, 250.0, 0.0),
}


def make_cfg(
    method: str = "kabsch", rod_h: float = 0.0, rod_model: dict = ROD, **recipe: Any
) -> CellConfig:
    """A cell with recipe 7; limits open enough for any casting yaw."""
    fields = {"code": 7, "name": "v7", "height": 200.0, "plate_thickness": 40.0,
              "markers": {"markers": VALVE}} | recipe  # fmt: skip
    rod = {k: (x, y, z + rod_h) for k, (x, y, z) in rod_model.items()}
    return CellConfig.model_validate({
        "solver": {"method": method},
        "calibration": {"rod": {"markers": rod}},
        "tool": {"flange_thickness": 40.0},
        "limits": {"x": [-3000, 3000], "y": [-3000, 3000], "z": [-3000, 3000],
                   "max_translation": 5000, "max_rotation_deg": 180, "max_tilt_deg": 180},
        "recipes": {7: fields},
    })  # fmt: skip


def rotation(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> matrix, independent of cellctl.transform."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def upright(rng: np.random.Generator, max_tilt_deg: float) -> np.ndarray:
    """A rotation with any yaw whose z is within max_tilt_deg of +z."""
    yaw = rng.uniform(-math.pi, math.pi)
    axis = rng.uniform(-math.pi, math.pi)
    tilt = math.radians(max_tilt_deg) * math.sqrt(rng.uniform())
    q_tilt = np.r_[
        math.cos(tilt / 2), math.sin(tilt / 2) * np.array([math.cos(axis), math.sin(axis), 0.0])
    ]
    return rotation(q_tilt) @ rotation(np.r_[math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])


def homog(r: np.ndarray, t: Any) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


def frames_of(rng: np.random.Generator, m: np.ndarray, model: dict, k: int, sigma: float,
              strays: int = 1) -> list[np.ndarray]:  # fmt: skip
    """k shuffled frames of the model's markers seen at pose m (4x4), plus strays."""
    pts = np.array(list(model.values())) @ m[:3, :3].T + m[:3, 3]
    out = []
    for _ in range(k):
        extra = m[:3, 3] + rng.uniform(-1500, 1500, (strays, 3))
        cloud = np.vstack([pts + rng.normal(0, sigma, pts.shape), extra])
        out.append(cloud[rng.permutation(len(cloud))])
    return out


HOME = homog(upright(np.random.default_rng(99), 8.0), [300.0, -40.0, 500.0])


# --- the chain, noise free -----------------------------------------------------------


@EXAMPLES
@given(
    seed=st.integers(0, 2**32 - 1),
    method=st.sampled_from(["kabsch", "paper"]),
    rod_h=st.sampled_from([0.0, 35.0]),
    height=st.floats(50, 400),
    hp=st.floats(0, 60),
    hf=st.floats(0, 60),
    offset=st.tuples(st.floats(-80, 80), st.floats(-80, 80)),
    yaw=st.floats(-180, 180),
)
def test_noise_free_motion_equals_independent_ground_truth(
    seed: int, method: str, rod_h: float, height: float, hp: float, hf: float,
    offset: tuple[float, float], yaw: float,
) -> None:  # fmt: skip
    rng = np.random.default_rng(seed)
    cfg = make_cfg(method, rod_h, height=height, plate_thickness=hp, offset_x=offset[0],
                   offset_y=offset[1], yaw_deg=yaw)  # fmt: skip
    cfg = cfg.model_copy(update={"tool": cfg.tool.model_copy(update={"flange_thickness": hf})})
    recipe = cfg.recipes[7]
    m_c_r0 = homog(upright(rng, 10.0), rng.uniform(-800, 800, 3))
    m_c_v = homog(upright(rng, 30.0), rng.uniform(-800, 800, 3))
    rod = {k: (x, y, z + rod_h) for k, (x, y, z) in ROD.items()}
    cal = calibrate(frames_of(rng, m_c_r0, rod, 3, 0.0), cfg)
    sol = solve_cycle(frames_of(rng, m_c_v, VALVE, 3, 0.0), recipe, cal, cfg)

    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    m_v_p = homog([[c, -s, 0], [s, c, 0], [0, 0, 1]], [offset[0], offset[1], height])
    m_r_p = homog(np.eye(3), [0, 0, -(hp + hf)])
    truth = np.linalg.inv(m_c_r0) @ m_c_v @ m_v_p @ np.linalg.inv(m_r_p)
    dist, angle = sol.motion.distance_to(Transform.from_matrix(truth))
    assert dist < 1e-6 and angle < 1e-6
    # what the robot is sent rebuilds the motion, and the plate lands where it should
    sent = Transform.from_oat(*sol.oat)
    assert max(sent.distance_to(sol.motion)) < 1e-9
    plate = m_c_r0 @ sent.matrix() @ m_r_p
    np.testing.assert_allclose(plate, m_c_v @ m_v_p, atol=1e-6)
    oo, rot = cross_point_errors(
        Transform.from_matrix(m_c_r0), m_c_v[:3, :3], m_c_v[:3, 3], sol.motion.rotation,
        sol.motion.translation, recipe, cfg.tool,
    )  # fmt: skip
    assert oo < 1e-6 and rot < 1e-6
    casting = sol.casting
    assert casting.labels == ("A", "B", "C") and casting.frames_used == 3 and casting.rms_mm < 1e-9


def test_tool_target_is_the_plate_target_times_inverse_plate_offset() -> None:
    cfg = make_cfg(height=210.0, plate_thickness=30.0, offset_x=5.0, offset_y=-7.0, yaw_deg=90.0)
    target = tool_target(cfg.recipes[7], cfg.tool)
    np.testing.assert_allclose(target.translation, [5.0, -7.0, 210.0 + 30.0 + 40.0], atol=1e-12)
    np.testing.assert_allclose(target.rotation, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_motion_depends_on_where_the_valve_is() -> None:
    """Regression for eq 18: subtracting O_V (as printed) makes eq 19 ignore the valve."""
    rng = np.random.default_rng(1)
    cfg = make_cfg()
    cal = calibrate(frames_of(rng, HOME, ROD, 5, 0.0), cfg)
    m_c_v = homog(upright(rng, 5.0), [0.0, 0.0, 0.0])
    shift = np.array([120.0, -45.0, 10.0])
    moved = m_c_v.copy()
    moved[:3, 3] += shift
    first = solve_cycle(frames_of(rng, m_c_v, VALVE, 2, 0.0), cfg.recipes[7], cal, cfg)
    second = solve_cycle(frames_of(rng, moved, VALVE, 2, 0.0), cfg.recipes[7], cal, cfg)
    # moving the valve by d in {C} moves the target by R_CR0^T d in {R0}
    np.testing.assert_allclose(second.motion.translation - first.motion.translation,
                               HOME[:3, :3].T @ shift, atol=1e-9)  # fmt: skip
    # the printed eqs 17-19: R_CR^T (R_CV^T V_P + O_V - O_V), the same for both valves
    v_p = np.array([0.0, 0.0, 280.0])
    printed = [HOME[:3, :3].T @ (m[:3, :3].T @ v_p) for m in (m_c_v, moved)]
    np.testing.assert_allclose(printed[0], printed[1])
    assert np.linalg.norm(printed[0] - first.motion.translation) > 100.0


def test_calibrated_tool_frame_is_right_handed_with_z_up() -> None:
    """Eq 11 as printed (y x x) gives a left-handed frame whose z points down."""
    rng = np.random.default_rng(2)
    for method in ("kabsch", "paper"):
        cal = calibrate(frames_of(rng, HOME, ROD, 5, 0.3), make_cfg(method))
        r = cal.T_C_R0.rotation
        assert abs(np.linalg.det(r) - 1.0) < 1e-12 and r[2, 2] > 0.98
        np.testing.assert_allclose(r, HOME[:3, :3], atol=0.01)


# --- noise ----------------------------------------------------------------------------


def _accuracy(method: str, sigma: float, k: int, trials: int, seed: int) -> tuple[float, float]:
    """p95 (OO' mm, plate rotation deg) of the full pipeline at the geometry of docs/solver.md."""
    rng = np.random.default_rng(seed)
    cfg = make_cfg(method)
    cfg = cfg.model_copy(update={
        "solver": cfg.solver.model_copy(update={"marker_sigma": sigma}),
        # one frame at sigma 0.4 fits the rod with RMS up to ~1 mm: the point here is accuracy
        "calibration": cfg.calibration.model_copy(update={"max_rms_mm": 3.0}),
    })  # fmt: skip
    recipe = cfg.recipes[7]
    oo, rot = [], []
    for _ in range(trials):
        cal = calibrate(frames_of(rng, HOME, ROD, k, sigma), cfg)
        m_c_v = homog(upright(rng, 5.0), [*rng.uniform(-150, 150, 2), 0.0])
        sol = solve_cycle(frames_of(rng, m_c_v, VALVE, k, sigma), recipe, cal, cfg)
        e = cross_point_errors(
            Transform.from_matrix(HOME), m_c_v[:3, :3], m_c_v[:3, 3], sol.motion.rotation,
            sol.motion.translation, recipe, cfg.tool,
        )  # fmt: skip
        oo.append(float(e[0]))
        rot.append(float(e[1]))
    return float(np.percentile(oo, 95)), float(np.percentile(rot, 95))


@pytest.mark.parametrize(
    ("method", "sigma", "k", "bound"),
    [("kabsch", 0.4, 10, (1.03, 0.17)), ("kabsch", 0.4, 1, (3.26, 0.54)),
     ("paper", 0.4, 1, (3.97, 0.60))],
)  # fmt: skip
def test_noisy_errors_stay_inside_the_solver_notes_figures(
    method: str, sigma: float, k: int, bound: tuple[float, float]
) -> None:
    """p95 over 150 random cycles within 25 % of docs/solver.md's table (sampling spread)."""
    oo, rot = _accuracy(method, sigma, k, 150, seed=k)
    assert oo <= 1.25 * bound[0] and rot <= 1.25 * bound[1]
    assert oo >= 0.5 * bound[0]  # and the noise really went through


# --- limits ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("motion", "match"),
    [
        (Transform.from_translation(1001, 0, 0), r"motion x = 1001.0 mm is outside limits.x"),
        (Transform.from_translation(0, -1001, 0), r"motion y = -1001.0 mm .* limits.y"),
        (Transform.from_translation(0, 0, 201), r"motion z = 201.0 mm .* limits.z"),
        (Transform.from_translation(900, 900, 0), r"translation 1272.8 mm exceeds limits.max_tra"),
        (Transform.from_oat(0, 0, 0, 0, 31, 0), r"rotation 31.00 deg exceeds limits.max_rotat"),
        (Transform.from_translation(math.nan, 0, 0), r"motion x = nan"),
    ],
)
def test_limits_name_the_bound(motion: Transform, match: str) -> None:
    with pytest.raises(OutOfLimits, match=match):
        check_limits(motion, Limits(max_rotation_deg=30.0, max_tilt_deg=40.0))


def test_limits_pass_inside() -> None:
    limits = Limits(max_translation=1800, max_rotation_deg=30.0, max_tilt_deg=30.0)
    check_limits(Transform.from_oat(-999, 999, -999, 10, 29.9, -10), limits)


@pytest.mark.parametrize(
    ("oat", "refused"),
    [((0, 0, 0, 170, 0, 0), False), ((0, 0, 0, 40, 14.9, 60), False),
     ((0, 0, 0, 40, 15.2, -90), True), ((0, 0, 0, 0, 90, 0), True)],
)
def test_tilt_is_bounded_whatever_the_yaw(oat: tuple[float, ...], refused: bool) -> None:
    limits = Limits(max_tilt_deg=15.0)
    if refused:
        with pytest.raises(OutOfLimits, match="max_tilt_deg"):
            check_limits(Transform.from_oat(*oat), limits)
    else:
        check_limits(Transform.from_oat(*oat), limits)


def test_out_of_limits_solution_is_refused_but_kept_for_the_record() -> None:
    rng = np.random.default_rng(3)
    cfg = make_cfg()
    cal = calibrate(frames_of(rng, HOME, ROD, 3, 0.0), cfg)
    tight = cfg.model_copy(update={"limits": Limits(max_rotation_deg=1.0)})
    m_c_v = homog(upright(rng, 5.0) @ rotation(np.r_[0.0, 0, 0, 1]), [0, 0, 0])  # yaw 180
    with pytest.raises(SolutionOutOfLimits, match="max_rotation_deg") as err:
        solve_cycle(frames_of(rng, m_c_v, VALVE, 2, 0.0), cfg.recipes[7], cal, tight)
    assert isinstance(err.value, OutOfLimits)
    assert err.value.solution.motion.rotation_angle_deg() > 1.0


# --- cycles and windows ---------------------------------------------------------------


def test_a_window_with_bad_frames_reports_them_and_stays_json_safe() -> None:
    rng = np.random.default_rng(4)
    cfg = make_cfg()
    cal = calibrate(frames_of(rng, HOME, ROD, 10, 0.4), cfg)
    frames = frames_of(rng, homog(upright(rng, 5.0), [10, 20, 0]), VALVE, 10, 0.4)
    frames[2] = frames[2][:2]
    frames[5] = np.array([[math.nan, 0.0, 0.0]] * 4)
    sol = solve_cycle(frames, cfg.recipes[7], cal, cfg)
    assert sol.casting.frames_used == 8 and sol.casting.frames_total == 10
    assert [r.frame for r in sol.casting.rejected] == [2, 5]
    doc = json.loads(json.dumps(sol.to_dict(), allow_nan=False))
    assert doc["oat"] == sol.oat._asdict() and doc["casting"]["labels"] == ["A", "B", "C"]
    assert Transform.from_list(doc["motion"]).distance_to(sol.motion) == (0.0, 0.0)


def test_a_window_without_the_valve_is_markers_invalid() -> None:
    rng = np.random.default_rng(5)
    cfg = make_cfg()
    cal = calibrate(frames_of(rng, HOME, ROD, 3, 0.0), cfg)
    frames = frames_of(rng, HOME, ROD, 4, 0.2)  # only the rod is visible
    with pytest.raises(MarkersInvalid, match=r"only 0 of 4 frames could be labelled"):
        solve_cycle(frames, cfg.recipes[7], cal, cfg)


def test_batch_re_solve_equals_the_per_cycle_solve() -> None:
    rng = np.random.default_rng(6)
    for method in ("kabsch", "paper"):
        cfg = make_cfg(method, yaw_deg=30.0, offset_x=12.0)
        cal = calibrate(frames_of(rng, HOME, ROD, 10, 0.4), cfg)
        sols = [
            solve_cycle(frames_of(rng, homog(upright(rng, 5.0), [*rng.uniform(-150, 150, 2), 0]),
                                  VALVE, 5, 0.4), cfg.recipes[7], cal, cfg)
            for _ in range(20)
        ]  # fmt: skip
        means = np.array([[s.casting.mean_markers[k] for k in "ABC"] for s in sols])
        batch = resolve_batch(means, cfg.recipes[7], cal, cfg)
        for i, s in enumerate(sols):
            assert (
                max(Transform(batch.rotation[i], batch.translation[i]).distance_to(s.motion)) < 1e-9
            )
            np.testing.assert_allclose(batch.oat[i], list(s.oat), atol=1e-9)
            np.testing.assert_allclose(batch.residuals[i],
                                       [s.casting.residuals_mm[k] for k in "ABC"],
                                       atol=1e-9)  # fmt: skip


def test_batch_registration_gives_nan_rows_not_exceptions() -> None:
    model = np.array(list(VALVE.values()))
    good = model + np.array([100.0, 0.0, 0.0])
    line = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    nan = np.full((3, 3), math.nan)
    for method in ("kabsch", "paper"):
        r, t, res = register_batch(model, np.stack([good, line * 0, nan, good]), method)
        assert np.isfinite(r[[0, 3]]).all() and np.isnan(r[[1, 2]]).all()
        np.testing.assert_allclose(t[0], [100.0, 0, 0], atol=1e-12)
        assert res[0].max() < 1e-12


@pytest.mark.parametrize(
    ("model", "measured", "match"),
    [
        (np.zeros((3, 3)), np.zeros((4, 3)), "same shape"),
        (np.eye(3)[:2], np.eye(3)[:2], "at least 3"),
        (np.eye(3), np.array([[0, 0, 0], [1, 0, math.nan], [0, 1, 0]]), "non-finite"),
        (np.eye(3), np.zeros((3, 3)), "collinear or coincident"),
    ],
)
def test_register_refuses_with_a_reason(
    model: np.ndarray, measured: np.ndarray, match: str
) -> None:
    with pytest.raises(MarkersInvalid, match=match):
        register(model, measured)


def test_kabsch_fixes_a_reflection() -> None:
    """A mirrored marker set must still give a rotation (det +1), never a reflection."""
    rng = np.random.default_rng(7)
    model = rng.normal(0, 100, (5, 3))
    pose, res = register(model, model * [1.0, 1.0, -1.0])
    assert abs(np.linalg.det(pose.rotation) - 1.0) < 1e-12 and res.max() > 10.0


# --- calibration ----------------------------------------------------------------------


def _calibration() -> tuple[Calibration, CellConfig]:
    rng = np.random.default_rng(8)
    cfg = make_cfg()
    return calibrate(frames_of(rng, HOME, ROD, 20, 0.4), cfg), cfg


def test_calibration_round_trips_through_json_exactly() -> None:
    cal, cfg = _calibration()
    back = Calibration.from_dict(json.loads(json.dumps(cal.to_dict(), allow_nan=False)))
    assert back.T_C_R0.distance_to(cal.T_C_R0) == (0.0, 0.0)
    assert back.to_dict() == cal.to_dict()
    assert cal.frames_used == 20 and cal.rms_mm < 0.4 and set(cal.residuals_mm) == set("DEFG")
    assert cal.model_hash == model_hash(cfg)
    back.check_matches(cfg)


def _broken(edit: str) -> dict[str, Any]:
    d = copy.deepcopy(_calibration()[0].to_dict())
    if edit == "missing":
        del d["rms_mm"]
    elif edit == "unknown":
        d["rms"] = 0.1
    elif edit == "skew":
        d["T_C_R0"][0][1] += 0.01
    elif edit == "mirror":
        d["T_C_R0"] = Transform(np.diag([1.0, 1.0, -1.0]), np.zeros(3)).to_list()
    elif edit == "bottom":
        d["T_C_R0"][3] = [0, 0, 1, 1]
    elif edit == "shape":
        d["T_C_R0"] = d["T_C_R0"][:3]
    elif edit == "nan":
        d["T_C_R0"][0][3] = math.nan
    elif edit == "text":
        d["T_C_R0"][1][3] = "12"
    elif edit == "frames":
        d["frames_used"] = True
    elif edit == "created":
        d["created"] = "yesterday"
    elif edit == "hash":
        d["model_hash"] = "abc"
    elif edit == "residual":
        d["residuals_mm"]["D"] = -1.0
    elif edit == "labels":
        del d["residuals_mm"]["G"]
    elif edit == "marker":
        d["mean_markers"]["D"] = [1.0, 2.0]
    elif edit == "marker-null":
        d["mean_markers"]["E"] = [1.0, None, 2.0]
    elif edit == "residual-text":
        d["residuals_mm"]["F"] = "0.1"
    elif edit == "rms":
        d["rms_mm"] = math.inf
    elif edit == "version":
        d["version"] = 2
    return d


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        ("missing", r"missing keys \['rms_mm'\]"), ("unknown", r"unknown keys \['rms'\]"),
        ("skew", "T_C_R0: rotation is not orthonormal"), ("mirror", "not orthonormal and right"),
        ("bottom", "bottom row"), ("shape", "4x4"), ("nan", "T_C_R0: expected a finite number"),
        ("text", "T_C_R0: expected a finite number, got '12'"), ("frames", "frames_used"),
        ("created", "created: expected an ISO 8601"), ("hash", "model_hash: expected 64 hex"),
        ("residual", "residuals_mm.D: must not be negative"), ("labels", "labels differ"),
        ("marker", r"mean_markers.D: expected \[x, y, z\]"), ("version", "version: expected 1"),
        ("marker-null", "mean_markers.E: expected a finite number, got None"),
        ("residual-text", "residuals_mm.F: expected a finite number, got '0.1'"),
        ("rms", "rms_mm: expected a finite number, got inf"),
    ],
)  # fmt: skip
def test_malformed_calibrations_are_refused_naming_the_key(edit: str, match: str) -> None:
    with pytest.raises(CalibrationInvalid, match=match):
        Calibration.from_dict(_broken(edit))


def test_not_a_mapping_is_refused() -> None:
    with pytest.raises(CalibrationInvalid, match="expected an object"):
        Calibration.from_dict([1, 2])  # type: ignore[arg-type]


def test_a_calibration_from_another_rod_or_method_is_mismatched() -> None:
    cal, cfg = _calibration()
    other_rod = make_cfg(rod_h=10.0)
    paper = make_cfg("paper")
    assert len({model_hash(cfg), model_hash(other_rod), model_hash(paper)}) == 3
    rng = np.random.default_rng(9)
    frames = frames_of(rng, homog(upright(rng, 5.0), [0, 0, 0]), VALVE, 3, 0.0)
    for wrong in (other_rod, paper):
        with pytest.raises(CalibrationInvalid, match="different rod model or solver method"):
            solve_cycle(frames, wrong.recipes[7], cal, wrong)


def test_calibration_verdict_fails_on_rms_and_on_markers() -> None:
    rng = np.random.default_rng(10)
    cfg = make_cfg()
    loose = cfg.solver.model_copy(update={"marker_sigma": 1.0})  # the solver lets 3 mm RMS by
    # a bent rod: out of plane, orthogonal to rigid motions, so it stays as residual
    bend = 0.6 * np.array([2.0, 2.0, -5.0, 1.0])
    bent = {k: (x, y, z + b) for (k, (x, y, z)), b in zip(ROD.items(), bend, strict=True)}
    with pytest.raises(CalibrationInvalid, match=r"RMS residual 1\.7\d+ mm exceeds calibration"):
        calibrate(frames_of(rng, HOME, bent, 5, 0.0), cfg.model_copy(update={"solver": loose}))
    with pytest.raises(CalibrationInvalid, match="calibration markers: only 0 of 5 frames"):
        calibrate(frames_of(rng, HOME, VALVE, 5, 0.0), cfg)  # the valve, not the rod
    # a scalene rod upside down is refused; the D/E-symmetric one would be relabelled
    scalene = {**ROD, "G": (30.0, 250.0, 0.0)}
    upside_down = HOME @ homog(rotation(np.r_[0.0, 1, 0, 0]), [0, 0, 0])
    with pytest.raises(CalibrationInvalid, match=r"calibration markers: .* deg from up"):
        calibrate(frames_of(rng, upside_down, scalene, 3, 0.0), make_cfg(rod_model=scalene))


def test_recipe_model_is_what_solve_cycle_labels() -> None:
    rng = np.random.default_rng(11)
    cfg = make_cfg()
    cal = calibrate(frames_of(rng, HOME, ROD, 3, 0.0), cfg)
    other = Recipe.model_validate(
        cfg.recipes[7].model_dump()
        | {"markers": {"markers": {"A": (-100.0, 0, 0), "B": (100.0, 0, 0), "C": (0, 220.0, 0)}}}
    )
    with pytest.raises(MarkersInvalid, match="frames could be labelled"):
        solve_cycle(frames_of(rng, homog(np.eye(3), [0, 0, 0]), VALVE, 3, 0.0), other, cal, cfg)
