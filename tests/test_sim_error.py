"""The honest simulated cell (issue 12): the robot simulator's error model, and the
motion-capture simulator showing the tool markers where the simulated robot really is."""

from __future__ import annotations

import argparse
import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from cellctl.config import MarkerModel, example_config_path
from cellctl.io.mocap import parse_jsonl_frame
from cellctl.sim.mocap import MocapSim, _scene_from_args, add_cli
from cellctl.sim.robot import RobotErrorModel, RobotSim
from cellctl.sim.scene import Scene
from cellctl.transform import Transform

TOOL = MarkerModel(markers={"T1": (-120.0, -40.0, 50.0), "T2": (130.0, -25.0, 50.0),
                            "T3": (15.0, 110.0, 50.0), "T4": (-40.0, 45.0, 110.0)})  # fmt: skip


def reach_poses(n: int, seed: int = 0) -> list[Transform]:
    """Motions over the reference cell's reach: +/-450 mm aside, 150-450 mm down, any yaw."""
    rng = np.random.default_rng(seed)
    return [Transform.from_oat(*rng.uniform(-450, 450, 2), rng.uniform(-450, -150),
                               rng.uniform(-180, 180), rng.uniform(0, 5), rng.uniform(-180, 180))
            for _ in range(n)]  # fmt: skip


def sizes(model: RobotErrorModel, poses: list[Transform]) -> tuple[np.ndarray, np.ndarray]:
    errors = [model.systematic(p) for p in poses]
    return (np.array([np.linalg.norm(e.translation) for e in errors]),
            np.array([e.rotation_angle_deg() for e in errors]))  # fmt: skip


def test_the_error_is_seeded_zero_at_home_and_settable() -> None:
    pose = reach_poses(1)[0]
    a, b, c = RobotErrorModel(seed=1), RobotErrorModel(seed=1), RobotErrorModel(seed=2)
    assert np.allclose(a.systematic(pose).matrix(), b.systematic(pose).matrix())
    assert not np.allclose(a.systematic(pose).matrix(), c.systematic(pose).matrix())
    assert np.allclose(a.systematic(Transform.identity()).matrix(), np.eye(4))
    half = RobotErrorModel(seed=1, max_mm=1.0, max_deg=0.25)
    assert np.linalg.norm(half.systematic(pose).translation) == pytest.approx(
        np.linalg.norm(a.systematic(pose).translation) / 2)
    with pytest.raises(ValueError, match="must be > 0"):
        RobotErrorModel(max_mm=0.0)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_error_stays_within_its_bounds_and_is_1_to_2_mm_across_the_reach(seed: int) -> None:
    mm, deg = sizes(RobotErrorModel(seed=seed), reach_poses(1500, seed))
    assert mm.max() < 2.0 and deg.max() < 0.5  # the bounds hold by construction
    assert np.percentile(mm, 10) > 0.8 and np.median(mm) > 1.3  # not hiding a perfect robot
    assert np.percentile(deg, 10) > 0.2 and np.median(deg) > 0.3


def test_the_error_is_smooth() -> None:
    model = RobotErrorModel(seed=5)
    for pose in reach_poses(50, 9):
        step = pose @ Transform.from_rpy(1.0, -1.0, 1.0, 0.05, 0.0, 0.05)  # ~1.7 mm, 0.07 deg
        near, here = model.systematic(step), model.systematic(pose)
        moved, turned = near.distance_to(here)
        assert moved < 0.03 and turned < 0.008
    for yaw in (0.0, 90.0, 180.0):  # across the 180-degree seam of any angle convention
        a = model.systematic(Transform.from_rpy(100.0, 200.0, -300.0, 0.0, 2.0, yaw - 0.05))
        b = model.systematic(Transform.from_rpy(100.0, 200.0, -300.0, 0.0, 2.0, yaw + 0.05))
        assert a.distance_to(b)[0] < 0.01


def test_repeatability_is_noise_of_the_stated_size_about_the_systematic_error() -> None:
    model = RobotErrorModel(seed=3, repeatability_mm=0.03)
    pose = reach_poses(1)[0]
    rng = np.random.default_rng(0)
    off = np.array([(pose @ model.systematic(pose)).inverse().__matmul__(
        model.reached(pose, rng)).translation for _ in range(4000)])  # fmt: skip
    assert off.std(axis=0) == pytest.approx([0.03] * 3, rel=0.06)
    assert np.abs(off.mean(axis=0)).max() < 0.003


async def _line(reader: asyncio.StreamReader, prefix: str) -> list[str]:
    while True:
        fields = (await asyncio.wait_for(reader.readline(), 5.0)).decode().split()
        if fields and fields[0] == prefix:
            return fields


async def test_tool_markers_are_shown_where_the_robot_really_is_over_tcp() -> None:
    """MOVE over a real socket: DONE, WHERE says the commanded pose, the cameras the real."""
    model = RobotErrorModel(seed=7)
    robot = RobotSim(speed_scale=50.0, error=model)
    scene = Scene(tool=TOOL, sigma=0.0, valve_visible=False, follow=lambda: robot.pose)
    mocap = MocapSim(scene, rate_hz=200.0)
    await robot.start()
    await mocap.start()
    r_reader, r_writer = await asyncio.open_connection("127.0.0.1", robot.port)
    m_reader, m_writer = await asyncio.open_connection("127.0.0.1", mocap.port)
    try:
        target = Transform.from_oat(120.0, -80.0, -300.0, 0.0, 2.0, 35.0)
        r_writer.write(("MOVE 1 " + " ".join(f"{v:.6f}" for v in target.to_oat())
                        + " 200\r\n").encode())  # fmt: skip
        await _line(r_reader, "ACK")
        assert (await _line(r_reader, "DONE"))[1] == "1"
        r_writer.write(b"WHERE 2\r\n")
        where = Transform.from_oat(*(float(v) for v in (await _line(r_reader, "POSE"))[2:]))
        assert where.distance_to(target)[0] < 1e-4  # the robot believes it reached the target
        real = robot.pose
        moved, turned = real.distance_to(target @ model.systematic(target))
        assert moved < 0.2 and turned < 1e-9  # systematic error plus repeatability
        assert target.distance_to(real)[0] > 0.5
        after_done = mocap.frame
        frame = -1
        while frame <= after_done:  # frames sent during the move are still in the socket
            frame, _, points = parse_jsonl_frame(await asyncio.wait_for(m_reader.readline(), 5.0))
        expected = (scene.T_C_R0 @ real).apply(TOOL.points())
        assert points.shape == (4, 3)
        gap = np.linalg.norm(points[:, None] - expected[None], axis=2).min(axis=1)
        assert gap.max() < 1e-6
        commanded = (scene.T_C_R0 @ target).apply(TOOL.points())
        assert np.linalg.norm(points[:, None] - commanded[None], axis=2).min(axis=1).max() > 0.5
    finally:
        for writer in (r_writer, m_writer):
            writer.close()
        await mocap.stop()
        await robot.stop()


async def test_without_an_error_model_the_robot_is_where_it_was_told() -> None:
    robot = RobotSim(speed_scale=50.0)
    await robot.start()
    reader, writer = await asyncio.open_connection("127.0.0.1", robot.port)
    try:
        writer.write(b"MOVE 1 10 20 -30 0 1 5 200\r\n")
        await _line(reader, "DONE")
        target = Transform.from_oat(10.0, 20.0, -30.0, 0.0, 1.0, 5.0)
        assert robot.pose.distance_to(target) == pytest.approx((0.0, 0.0), abs=1e-9)
        assert robot.believed_pose is robot.pose
        assert math.isclose(robot.pose.translation[2], -30.0)
    finally:
        writer.close()
        await robot.stop()


def test_the_mocap_cli_shows_the_configured_tool_markers_at_home(tmp_path: Path) -> None:
    text = example_config_path().read_text()
    text = text.replace("[limits]", "[tool.markers]\n" + "".join(
        f"{k} = {list(v)}\n" for k, v in TOOL.markers.items()) + "\n[limits]")  # fmt: skip
    path = tmp_path / "cell.toml"
    path.write_text(text)
    parser = argparse.ArgumentParser()
    add_cli(parser)
    scene = _scene_from_args(parser.parse_args(["--config", str(path), "--sigma", "0"]))
    assert scene.tool == TOOL
    points = scene.frame_points(np.random.default_rng(0))
    assert points.shape == (3 + 4, 3)  # the default valve and the tool, no rod
    tool_at_home = scene.T_C_R0.apply(TOOL.points())
    assert np.linalg.norm(points[:, None] - tool_at_home[None], axis=2).min(axis=0).max() < 1e-9
