"""Labelling unlabelled mocap points: strays, dropouts, symmetric layouts, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.config import MarkerModel, SolverConfig
from cellctl.faults import MarkersInvalid
from cellctl.labelling import Body, label_body, label_frame, label_frames, min_good_frames
from cellctl.transform import Transform

#: per test, not a global profile: other test files keep their own settings
EXAMPLES = settings(max_examples=40, deadline=None)

VALVE = MarkerModel(
    markers={"A": (-150.0, 0.0, 0.0), "B": (150.0, 0.0, 0.0), "C": (0.0, 150.0, 0.0)}
)
ROD = MarkerModel(
    markers={"D": (-100.0, 0.0, 0.0), "E": (100.0, 0.0, 0.0), "F": (0.0, 50.0, 0.0),
             "G": (0.0, 250.0, 0.0)}
)  # fmt: skip
SCALENE = MarkerModel(
    markers={"A": (-150.0, 0.0, 0.0), "B": (120.0, 0.0, 0.0), "C": (30.0, 170.0, 0.0)}
)
CFG = SolverConfig()


def upright_pose(rng: np.random.Generator, tilt_deg: float = 20.0) -> Transform:
    """A pose whose z is within tilt_deg of up, anywhere in a 2 m cube, any yaw."""
    xyz = rng.uniform(-1000, 1000, 3)
    return Transform.from_rpy(
        *xyz, rng.uniform(-tilt_deg, tilt_deg) / math.sqrt(2),
        rng.uniform(-tilt_deg, tilt_deg) / math.sqrt(2), rng.uniform(-180, 180),
    )  # fmt: skip


def observe(
    rng: np.random.Generator, pose: Transform, model: MarkerModel, sigma: float = 0.0,
    strays: int = 0, drop: tuple[int, ...] = (),
) -> tuple[np.ndarray, list[int]]:  # fmt: skip
    """Shuffled points and, per model marker, its index in them (-1 when dropped)."""
    pts = pose.apply(model.points()) + rng.normal(0.0, sigma, (len(model.markers), 3))
    keep = [i for i in range(len(pts)) if i not in drop]
    extra = pose.translation + rng.uniform(-800, 800, (strays, 3))
    cloud = np.vstack([pts[keep], extra])
    perm = rng.permutation(len(cloud))
    where = {int(old): new for new, old in enumerate(perm)}
    truth = [where[keep.index(i)] if i in keep else -1 for i in range(len(pts))]
    return cloud[perm], truth


seeds = st.integers(0, 2**32 - 1)


@EXAMPLES
@given(seeds, st.sampled_from([VALVE, ROD, SCALENE]), st.integers(0, 6), st.sampled_from([0, 0.4]))
def test_labels_survive_permutation_strays_and_noise(
    seed: int, model: MarkerModel, strays: int, sigma: float
) -> None:
    rng = np.random.default_rng(seed)
    pose = upright_pose(rng)
    cloud, truth = observe(rng, pose, model, sigma, strays)
    try:
        got = label_frame(cloud, model, CFG)
    except MarkersInvalid as err:
        # random strays may happen to complete a second triangle: then it must say so
        assert "ambiguous" in err.reason
        return
    assert got.labels == model.labels
    assert list(got.indices) == truth
    np.testing.assert_array_equal(got.points, cloud[truth])
    assert got.strays == strays
    assert got.residuals.max() <= CFG.labelling_tolerance()


@EXAMPLES
@given(seeds, st.sampled_from([VALVE, ROD]), st.integers(0, 3), st.data())
def test_a_dropped_marker_is_named(
    seed: int, model: MarkerModel, strays: int, data: st.DataObject
) -> None:
    rng = np.random.default_rng(seed)
    drop = data.draw(st.integers(0, len(model.markers) - 1))
    cloud, _ = observe(rng, upright_pose(rng), model, 0.2, strays, drop=(drop,))
    with pytest.raises(MarkersInvalid) as err:
        label_frame(cloud, model, CFG)
    reason = err.value.reason
    if strays == 0:
        assert f"{len(model.markers) - 1} points, the model needs" in reason
    else:
        missing = reason.split(" not found")[0]
        # a stray at a model distance may stand in for a marker, so only the form is sure
        assert missing.startswith("marker(s) ") or "no two of the" in reason


@pytest.mark.parametrize("drop", [0, 1, 2, 3])
def test_the_missing_rod_marker_is_named(drop: int) -> None:
    rng = np.random.default_rng(drop)
    pose = upright_pose(rng)
    cloud, _ = observe(rng, pose, ROD, 0.2, drop=(drop,))
    stray = pose.apply([[0.0, 120.0, 40.0]])  # at no model distance from any marker
    with pytest.raises(MarkersInvalid) as err:
        label_frame(np.vstack([cloud, stray]), ROD, CFG)
    # D and E are a mirror pair: by distances either may be the missing one
    named = {ROD.labels[drop]} if drop >= 2 else {"D", "E"}
    expected = {
        f"marker(s) {lab} not found among 4 points (matched "
        + ", ".join(x for x in ROD.labels if x != lab) + " only)"
        for lab in named
    }  # fmt: skip
    assert err.value.reason in expected


def test_missing_last_marker_reports_which() -> None:
    rng = np.random.default_rng(1)
    cloud, _ = observe(rng, upright_pose(rng), VALVE, strays=2, drop=(2,))
    with pytest.raises(MarkersInvalid, match=r"marker\(s\) C not found among 4 points"):
        label_frame(cloud, VALVE, CFG)


def test_mirror_layout_is_resolved_by_the_up_prior() -> None:
    """A/B swap flips z: only the prior tells them apart, so reversing it swaps the labels."""
    rng = np.random.default_rng(2)
    pose = upright_pose(rng)
    cloud, truth = observe(rng, pose, VALVE, 0.3)
    assert list(label_frame(cloud, VALVE, CFG).indices) == truth
    down = CFG.model_copy(update={"up_axis": (0.0, 0.0, -1.0)})
    flipped = label_frame(cloud, VALVE, down)
    assert list(flipped.indices) == [truth[1], truth[0], truth[2]]  # A <-> B
    assert flipped.rotation[:, 2] @ [0, 0, 1] < -0.9


def test_same_for_the_rod_d_e_swap() -> None:
    rng = np.random.default_rng(3)
    cloud, truth = observe(rng, upright_pose(rng), ROD, 0.3, strays=3)
    assert list(label_frame(cloud, ROD, CFG).indices) == truth
    down = CFG.model_copy(update={"up_axis": (0.0, 0.0, -1.0)})
    assert list(label_frame(cloud, ROD, down).indices) == [truth[1], truth[0], *truth[2:]]


def test_y_up_mocap_systems_use_their_own_up_axis() -> None:
    rng = np.random.default_rng(4)
    y_up = Transform.from_rpy(0, 0, 0, -90.0, 0.0, 0.0) @ upright_pose(rng)  # z -> -y ... y up
    cloud, truth = observe(rng, y_up, VALVE, 0.2)
    cfg = CFG.model_copy(update={"up_axis": (0.0, 1.0, 0.0)})
    assert list(label_frame(cloud, VALVE, cfg).indices) == truth
    with pytest.raises(MarkersInvalid, match="from up"):  # the z-up default refuses it
        label_frame(observe(rng, y_up, SCALENE)[0], SCALENE, CFG)


def test_scalene_layout_upside_down_is_refused_not_relabelled() -> None:
    rng = np.random.default_rng(5)
    flipped = upright_pose(rng) @ Transform.from_rpy(0, 0, 0, 180.0, 0, 0)
    cloud, _ = observe(rng, flipped, SCALENE, 0.2)
    with pytest.raises(MarkersInvalid, match=r"body z is 1[5-8]\d\.\d deg from up"):
        label_frame(cloud, SCALENE, CFG)


def test_rotationally_symmetric_layout_is_ambiguous() -> None:
    r = 150.0
    tri = MarkerModel(
        markers={k: (r * math.cos(a), r * math.sin(a), 0.0)
                 for k, a in zip("ABC", (0.0, 2 * math.pi / 3, 4 * math.pi / 3), strict=True)}
    )  # fmt: skip
    rng = np.random.default_rng(6)
    cloud, _ = observe(rng, upright_pose(rng), tri, 0.1)
    with pytest.raises(MarkersInvalid, match="ambiguous"):
        label_frame(cloud, tri, CFG)


def test_a_stray_completing_a_second_triangle_is_ambiguous() -> None:
    """Any point 212 mm from both A and B completes the isosceles valve triangle."""
    rng = np.random.default_rng(7)
    pose = upright_pose(rng, tilt_deg=0.0)
    cloud = pose.apply(VALVE.points())
    ghost = pose.apply([[0.0, 150.0 * math.cos(0.5), 150.0 * math.sin(0.5)]])  # C tipped 29 deg
    with pytest.raises(MarkersInvalid, match="ambiguous"):
        label_frame(np.vstack([cloud, ghost]), VALVE, CFG)


@pytest.mark.parametrize(
    ("points", "match"),
    [
        ([[0, 0, 0], [300, 0, 0], [0, 150, math.nan]], "point 2 has a non-finite"),
        ([[0, 0, 0], [math.inf, 0, 0], [0, 150, 0]], "point 1 has a non-finite"),
        ([[0, 0, 0], [300, 0, 0]], "2 points, the model needs 3"),
        ([], "0 points"),
        ([[0, 0], [1, 1], [2, 2]], "list of \\[x, y, z\\]"),
        ([["a", 0, 0]], "not a list of \\[x, y, z\\] numbers"),
        ([[0, 0, 0], [1, 2]], "not a list of"),
        ([[0, 0, 0]] * 300, "300 points in one frame, more than 256"),
        ([[1e300, 0, 0], [-1e300, 0, 0], [0, 1e300, 0]], "no two of the 3 points"),
        ([[-150, 0, 0], [150, 0, 0], [0, 150, 0], [0.3, 150.2, 0]], "duplicate"),
        ([[0, 0, 0], [150, 0.1, 0], [300, 0, 0]], "C not found.*; the 3 points are near-col"),
        ([[0, 0, 0], [10, 0, 0], [0, 10, 0]], "no two of the 3 points"),
    ],
)
def test_bad_input_is_a_typed_refusal_with_a_reason(points: list, match: str) -> None:
    with pytest.raises(MarkersInvalid, match=match):
        label_frame(points, VALVE, CFG)


def test_near_collinear_model_match_is_refused() -> None:
    thin = MarkerModel(
        markers={"A": (-150.0, 0.0, 0.0), "B": (150.0, 0.0, 0.0), "C": (0.0, 20.0, 0.0)}
    )
    cloud = Transform.from_translation(5, 5, 5).apply(thin.points())
    with pytest.raises(MarkersInvalid, match="near-collinear"):
        label_frame(cloud, thin, CFG)


def test_casting_tolerance_widens_the_match() -> None:
    rng = np.random.default_rng(8)
    pose = upright_pose(rng)
    cast = VALVE.points() + np.array([[0, 0, 0], [0, 0, 0], [0, 6.0, 0]])  # C cast 6 mm off
    cloud = pose.apply(cast)
    with pytest.raises(MarkersInvalid, match=r"marker\(s\) C not found"):
        label_frame(cloud, VALVE, CFG, tolerance_mm=0.0)
    assert label_frame(cloud, VALVE, CFG, tolerance_mm=2.0).labels == ("A", "B", "C")


def test_rms_over_the_chi_square_bound_is_refused() -> None:
    """Residuals within the tolerance each, but too large together for the stated noise:
    for 4 markers the bound is sigma sqrt(chi2_6(1 - 1e-6) / 4) = 3.09 sigma."""
    rng = np.random.default_rng(9)
    pose = upright_pose(rng)
    # out of plane and orthogonal to every rigid motion: the fit keeps it as residuals
    bend = 0.33 * np.array([2.0, 2.0, -5.0, 1.0])  # max 1.65 mm, RMS 0.96 mm
    bent = ROD.points() + np.c_[np.zeros((4, 2)), bend]
    cfg = CFG.model_copy(update={"marker_sigma": 0.3})  # tol 2.55 mm, RMS limit 0.93 mm
    with pytest.raises(MarkersInvalid, match=r"RMS residual 0.96 mm exceeds 0.93 mm"):
        label_frame(pose.apply(bent), ROD, cfg)
    loose = cfg.model_copy(update={"marker_sigma": 0.34})  # RMS limit 1.05 mm
    np.testing.assert_allclose(label_frame(pose.apply(bent), ROD, loose).residuals,
                               np.abs(bend), atol=1e-3)  # fmt: skip


@pytest.mark.parametrize("strays", [59, 60, 100, 253])
def test_many_strays_use_wide_bitsets(strays: int) -> None:
    rng = np.random.default_rng(10)
    pose = upright_pose(rng)
    cloud, truth = observe(rng, pose, VALVE, 0.1)
    far = pose.translation + 5000 + rng.uniform(0, 3000, (strays, 3))  # far from the valve
    got = label_frame(np.vstack([cloud, far]), VALVE, CFG)
    assert list(got.indices) == truth and got.strays == strays
    assert label_frame(np.vstack([far, cloud]), VALVE, CFG).indices == tuple(
        i + strays for i in truth
    )


def test_frames_fail_independently() -> None:
    rng = np.random.default_rng(11)
    pose = upright_pose(rng)
    good, _ = observe(rng, pose, VALVE, 0.2)
    out = label_frames([good, good[:2], [[math.nan] * 3] * 3, good], VALVE, CFG)
    assert [type(o).__name__ for o in out] == ["Labelled", "MarkersInvalid", "MarkersInvalid",
                                                "Labelled"]  # fmt: skip


def test_average_keeps_the_majority_and_reports_the_rest() -> None:
    rng = np.random.default_rng(12)
    pose = upright_pose(rng)
    frames = [observe(rng, pose, ROD, 0.4, strays=1)[0] for _ in range(10)]
    frames[3] = frames[3][:3]  # a dropout
    moved = Transform.from_translation(0, 0, 40) @ pose  # body moved during the window
    frames[7] = observe(rng, moved, ROD, 0.4)[0]
    avg = label_body(frames, Body.of(ROD, CFG))
    assert avg.frames_used == 8 and avg.frames_total == 10
    assert [r.frame for r in avg.rejected] == [3, 7]
    assert avg.used == (0, 1, 2, 4, 5, 6, 8, 9)
    assert "from the other frames" in avg.rejected[1].reason
    assert str(avg.rejected[0]).startswith("frame 3: ")
    # the mean of 8 frames at sigma 0.4 is within ~0.14 mm per axis of the truth
    assert np.abs(avg.points - pose.apply(ROD.points())).max() < 0.8


def test_average_needs_a_majority_of_frames() -> None:
    assert [min_good_frames(k) for k in (1, 2, 3, 10, 11, 100)] == [1, 1, 2, 5, 6, 50]
    rng = np.random.default_rng(13)
    pose = upright_pose(rng)
    good = [observe(rng, pose, VALVE, 0.2)[0] for _ in range(10)]
    bad = [g[:2] for g in good]
    assert label_body(good[:5] + bad[:5], Body.of(VALVE, CFG)).frames_used == 5
    with pytest.raises(MarkersInvalid, match=r"only 4 of 10 frames could be labelled \(need 5\)"):
        label_body(good[:4] + bad[:6], Body.of(VALVE, CFG))
    with pytest.raises(MarkersInvalid, match="no marker frames"):
        label_body([], Body.of(VALVE, CFG))


def test_frames_that_disagree_by_more_than_half_are_refused() -> None:
    rng = np.random.default_rng(14)
    a = upright_pose(rng)
    b = Transform.from_translation(30, 0, 0) @ a
    frames = [observe(rng, p, VALVE, 0.2)[0] for p in [a] * 5 + [b] * 5]
    frames += [observe(rng, Transform.from_translation(0, 60, 0) @ a, VALVE)[0]]
    with pytest.raises(MarkersInvalid, match="labels disagree across frames"):
        label_body(frames, Body.of(VALVE, CFG))


@EXAMPLES
@given(seed=seeds, strays=st.integers(0, 6), model=st.sampled_from([VALVE, ROD, SCALENE]),
       bad_first=st.booleans())  # fmt: skip
def test_carried_labels_are_those_of_the_full_tree(
    seed: int, strays: int, model: MarkerModel, bad_first: bool
) -> None:
    """Carrying the first frame's labels gives what labelling every frame fully gives."""
    rng = np.random.default_rng(seed)
    pose = upright_pose(rng)
    frames = [observe(rng, pose, model, 0.4, strays=strays)[0] for _ in range(10)]
    if bad_first:
        frames[0] = frames[0][:2]  # the reference is then the next frame
    full = {k: o for k, o in enumerate(label_frames(frames, model, CFG))
            if not isinstance(o, MarkersInvalid)}  # fmt: skip
    avg = label_body(frames, Body.of(model, CFG))
    assert set(full) <= set(avg.used) and (0 in avg.used) is not bad_first
    for k, o in full.items():  # (a stray can make a frame ambiguous on its own: not carried)
        assert avg.consumed[k] == o.indices
    if set(full) == set(avg.used):
        np.testing.assert_allclose(avg.points, np.mean([o.points for o in full.values()], axis=0),
                                   atol=1e-9)  # fmt: skip
