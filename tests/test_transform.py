"""Transforms and the two Euler conventions, checked against independently built matrices."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.transform import Transform, rot_x, rot_y, rot_z
from cellctl.transform_batch import (
    matrices_from_oat,
    matrices_from_rpy,
    matrix_from_oat_one,
    oat_angles,
    oat_angles_one,
    rotation_angle_one_deg,
    rotation_angles_deg,
    rotations_x,
    rotations_y,
    rotations_z,
    rpy_angles,
    rpy_angles_one,
)

#: per test, not a global profile: other test files keep their own settings
EXAMPLES = settings(max_examples=150, deadline=None)

angle = st.floats(-180.0, 180.0, allow_nan=False)
coord = st.floats(-2000.0, 2000.0, allow_nan=False)
# middle angles that sit on, next to and away from the singularities
tilt_a = st.one_of(
    st.sampled_from([0.0, 1e-12, 1e-9, 1e-6, 1e-3, 180.0, 180.0 - 1e-12, 180.0 - 1e-7, 90.0]),
    st.floats(0.0, 180.0),
)
pitch = st.one_of(
    st.sampled_from([90.0, -90.0, 90.0 - 1e-12, -90.0 + 1e-9, 90.0 - 1e-5, 0.0]),
    st.floats(-90.0, 90.0),
)


def _wrap(deg: float) -> float:
    """Angle difference folded into (-180, 180]."""
    return (deg + 180.0) % 360.0 - 180.0


def _rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _ry(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rx(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


@EXAMPLES
@given(coord, coord, coord, angle, tilt_a, angle)
def test_oat_round_trip_rebuilds_the_matrix(x: float, y: float, z: float, o: float, a: float,
                                            t: float) -> None:  # fmt: skip
    pose = Transform.from_oat(x, y, z, o, a, t)
    np.testing.assert_allclose(pose.rotation, _rz(o) @ _ry(a) @ _rz(t), atol=1e-15)
    again = Transform.from_oat(*pose.to_oat())
    np.testing.assert_allclose(again.rotation, pose.rotation, atol=1e-13)
    np.testing.assert_allclose(again.translation, [x, y, z], atol=0)
    oat = pose.to_oat()
    assert 0.0 <= oat.a <= 180.0
    assert -180.0 <= oat.o <= 180.0 and -180.0 <= oat.t <= 180.0
    if 1e-3 < a < 180.0 - 1e-3:  # away from the singularity the angles themselves come back
        assert abs(_wrap(oat.o - o)) < 1e-8 and abs(oat.a - a) < 1e-8
        assert abs(_wrap(oat.t - t)) < 1e-8


@EXAMPLES
@given(angle, angle)
def test_oat_at_a_zero_and_180_sets_o_to_zero(o: float, t: float) -> None:
    at_zero = Transform.from_oat(0, 0, 0, o, 0.0, t).to_oat()
    assert at_zero.o == 0.0 and at_zero.a == 0.0
    assert abs(_wrap(at_zero.t - (o + t))) < 1e-9
    at_180 = Transform.from_oat(0, 0, 0, o, 180.0, t).to_oat()
    assert at_180.o == 0.0 and at_180.a == 180.0
    assert abs(_wrap(at_180.t - (t - o))) < 1e-9


@EXAMPLES
@given(coord, coord, coord, angle, pitch, angle)
def test_rpy_round_trip_is_zyx_about_fixed_axes(x: float, y: float, z: float, roll: float,
                                               p: float, yaw: float) -> None:  # fmt: skip
    pose = Transform.from_rpy(x, y, z, roll, p, yaw)
    # Rz(yaw) Ry(pitch) Rx(roll): x first, about the fixed axes (seed eqs 20-22)
    np.testing.assert_allclose(pose.rotation, _rz(yaw) @ _ry(p) @ _rx(roll), atol=1e-15)
    again = Transform.from_rpy(*pose.to_rpy())
    np.testing.assert_allclose(again.rotation, pose.rotation, atol=1e-13)
    rpy = pose.to_rpy()
    assert -90.0 <= rpy.pitch <= 90.0
    if abs(p) < 90.0 - 1e-3:
        assert abs(_wrap(rpy.roll - roll)) < 1e-8 and abs(rpy.pitch - p) < 1e-8
        assert abs(_wrap(rpy.yaw - yaw)) < 1e-8


def test_rpy_at_pitch_90_sets_roll_to_zero() -> None:
    up = Transform.from_rpy(0, 0, 0, 30.0, 90.0, 50.0).to_rpy()
    assert up.roll == 0.0 and up.pitch == 90.0 and abs(up.yaw - 20.0) < 1e-9
    down = Transform.from_rpy(0, 0, 0, 30.0, -90.0, 50.0).to_rpy()
    assert down.roll == 0.0 and down.pitch == -90.0 and abs(down.yaw - 80.0) < 1e-9


def test_rx_ry_rz_order_would_be_a_different_rotation() -> None:
    """Eqs 20-22 are ZYX; applying the angles as Rx Ry Rz misses by degrees."""
    pose = Transform.from_rpy(0, 0, 0, 10.0, 20.0, 30.0)
    wrong = rot_x(math.radians(10)) @ rot_y(math.radians(20)) @ rot_z(math.radians(30))
    assert Transform(wrong, np.zeros(3)).distance_to(pose)[1] > 4.0


@EXAMPLES
@given(st.lists(st.tuples(angle, tilt_a, angle), min_size=1, max_size=8))
def test_batched_angles_match_the_single_ones(triples: list[tuple[float, float, float]]) -> None:
    poses = [Transform.from_oat(0, 0, 0, *t) for t in triples]
    rotations = np.stack([p.rotation for p in poses])
    # The same formulas, but numpy's sin/cos are SIMD kernels (AVX-512 here) that may
    # differ from libm's by an ulp: equal to rounding, not bitwise.
    np.testing.assert_allclose(oat_angles(rotations), [p.to_oat()[3:] for p in poses],
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rpy_angles(rotations), [p.to_rpy()[3:] for p in poses],
                               rtol=1e-12, atol=1e-12)


pose6 = st.tuples(coord, coord, coord, angle, tilt_a, angle)


@EXAMPLES
@given(pose6, pose6)
def test_compose_inverse_apply_agree_with_4x4_matrices(
    va: tuple[float, ...], vb: tuple[float, ...]
) -> None:
    a = Transform.from_oat(*va)
    b = Transform.from_oat(*vb)
    np.testing.assert_allclose((a @ b).matrix(), a.matrix() @ b.matrix(), atol=1e-9)
    np.testing.assert_allclose(a.inverse().matrix(), np.linalg.inv(a.matrix()), atol=1e-9)
    pts = np.array([[1.0, 2.0, 3.0], [-400.0, 5.0, 60.0]])
    homog = np.c_[pts, np.ones(2)] @ a.matrix().T
    np.testing.assert_allclose(a.apply(pts), homog[:, :3], atol=1e-9)
    assert Transform.from_list(a.to_list()).distance_to(a) == (0.0, 0.0)


@EXAMPLES
@given(st.floats(0.0, 180.0))
def test_rotation_angle_is_accurate_near_0_and_180(deg: float) -> None:
    pose = Transform(rot_x(math.radians(deg)) @ np.eye(3), np.zeros(3))
    assert abs(pose.rotation_angle_deg() - deg) < 1e-9
    other = Transform.from_translation(3.0, 4.0, 0.0)
    dist, ang = Transform.identity().distance_to(other @ pose)
    assert abs(dist - 5.0) < 1e-12 and abs(ang - deg) < 1e-9
    batch = rotation_angles_deg(np.stack([pose.rotation, np.eye(3), rot_z(1e-9)]))
    np.testing.assert_allclose(batch, [deg, 0.0, math.degrees(1e-9)], rtol=1e-9, atol=1e-9)


@EXAMPLES
@given(st.lists(st.tuples(angle, tilt_a, angle), min_size=1, max_size=8))
def test_batched_matrices_are_the_independent_products(
    triples: list[tuple[float, float, float]],
) -> None:
    """The one batched home of Z-Y-Z and Z-Y-X, against matrices built here by hand."""
    angles = np.array(triples)
    oat = np.stack([_rz(o) @ _ry(a) @ _rz(t) for o, a, t in triples])
    rpy = np.stack([_rz(y) @ _ry(p) @ _rx(r) for r, p, y in triples])
    np.testing.assert_allclose(matrices_from_oat(angles), oat, atol=1e-12)
    np.testing.assert_allclose(matrices_from_rpy(angles), rpy, atol=1e-12)
    rad = np.radians(angles[:, 0])
    for batch, single in ((rotations_x, _rx), (rotations_y, _ry), (rotations_z, _rz)):
        np.testing.assert_allclose(batch(rad), np.stack([single(d) for d in angles[:, 0]]),
                                   atol=1e-12)  # fmt: skip
    # a leading shape of more than one axis is kept
    assert matrices_from_oat(angles.reshape(1, -1, 3)).shape == (1, len(triples), 3, 3)


@EXAMPLES
@given(st.lists(st.tuples(angle, tilt_a, angle), min_size=1, max_size=8))
def test_one_pose_extractions_are_the_batch_formulas_on_floats(
    triples: list[tuple[float, float, float]],
) -> None:
    """The float path of one pose (Transform's to_oat, to_rpy, rotation angle, from_oat) gives
    what the batch gives for that pose, on and next to the singularities too."""
    angles = np.array(triples)
    rotations = matrices_from_oat(angles)
    for k, (o, a, t) in enumerate(triples):
        np.testing.assert_allclose(matrix_from_oat_one(o, a, t), rotations[k], atol=1e-15)
    for one, batch in ((oat_angles_one, oat_angles), (rpy_angles_one, rpy_angles)):
        found = batch(rotations)
        for k, r in enumerate(rotations):
            assert all(isinstance(v, float) for v in one(r))
            np.testing.assert_allclose(one(r), found[k], rtol=0, atol=1e-12)
    angles_deg = rotation_angles_deg(rotations)
    for k, r in enumerate(rotations):
        assert abs(rotation_angle_one_deg(r) - angles_deg[k]) <= 1e-12
