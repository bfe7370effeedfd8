"""Motion capture: the scene, the JSON-lines source against its simulator over loopback TCP."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import math
import socket
import threading
import time
from collections.abc import AsyncIterator

import numpy as np
import pytest
from mocap_helpers import fast_config, until
from structlog.testing import capture_logs

from cellctl.config import CalibrationConfig, MocapConfig
from cellctl.faults import FaultCode
from cellctl.io import mocap as mocap_module
from cellctl.io.mocap import (
    BUFFER_FRAMES,
    JsonlSource,
    MocapLost,
    MocapSource,
    open_source,
    parse_jsonl_frame,
)
from cellctl.io.mocap_natnet import NatNetSource
from cellctl.io.mocap_qtm import QtmSource
from cellctl.sim import mocap as sim_mocap
from cellctl.sim.mocap import MocapSim
from cellctl.sim.scene import DEFAULT_VALVE, Scene
from cellctl.transform import Transform

RATE = 200.0



@contextlib.asynccontextmanager
async def streaming(
    scene: Scene | None = None, seed: int = 11
) -> AsyncIterator[tuple[MocapSim, MocapSource]]:
    scene = scene or Scene(rod_visible=True, strays=2)
    sim = MocapSim(scene, rate_hz=RATE, seed=seed)
    await sim.start()
    source = open_source(fast_config(sim.port))
    await source.start()
    try:
        yield sim, source
    finally:
        await source.close()
        await sim.stop()



def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --- the scene (pure) ----------------------------------------------------------------


def test_scene_without_noise_shows_exactly_the_visible_markers() -> None:
    scene = Scene(sigma=0.0, rod_visible=True)
    scene.place_casting(np.random.default_rng(3))
    rng = np.random.default_rng(0)
    pts = scene.frame_points(rng)
    truth = np.concatenate([scene.rod_points(), scene.valve_points()])
    assert pts.shape == (7, 3)
    assert np.allclose(np.sort(pts, axis=0), np.sort(truth, axis=0))
    scene.rod_visible = False
    assert np.allclose(np.sort(scene.frame_points(rng), axis=0), np.sort(truth[4:], axis=0))
    scene.strays, scene.dropout = 5, 1.0
    assert scene.frame_points(rng).shape == (5, 3)  # every marker dropped, strays only
    scene.valve_visible = False
    scene.strays = 0
    assert scene.frame_points(rng).shape == (0, 3)


def test_scene_noise_has_the_configured_sigma() -> None:
    scene = Scene(sigma=0.4)
    rng = np.random.default_rng(1)
    truth = scene.valve_points()
    errors = []
    for _ in range(2000):
        pts = scene.frame_points(rng)
        nearest = np.linalg.norm(pts[:, None] - truth[None], axis=2).argmin(axis=1)
        errors.append(pts - truth[nearest])
    assert np.std(np.concatenate(errors)) == pytest.approx(0.4, rel=0.05)


def test_rod_is_the_calibration_model_on_the_flange() -> None:
    scene = Scene()
    rod = CalibrationConfig().rod.points()
    assert np.allclose(scene.rod_points(), scene.T_C_R0.apply(rod))
    scene.T_R0_R = Transform.from_translation(0.0, 0.0, -100.0)
    moved = scene.T_C_R0.apply(rod + np.array([0.0, 0.0, -100.0]))
    assert np.allclose(scene.rod_points(), moved)
    # home: 500 mm above the casting area, 300 mm aside, tool z up
    assert scene.T_C_R0.translation[2] == pytest.approx(500.0)
    assert math.hypot(*scene.T_C_R0.translation[:2]) == pytest.approx(300.0)
    assert scene.T_C_R0.rotation[:, 2] == pytest.approx([0.0, 0.0, 1.0])


def test_place_casting_stays_in_the_area_with_any_yaw_and_small_tilt() -> None:
    scene = Scene(valve=DEFAULT_VALVE)
    rng = np.random.default_rng(5)
    yaws, tilts = [], []
    for _ in range(500):
        pose = scene.place_casting(rng)
        assert pose is scene.T_C_V
        assert np.all(np.abs(pose.translation[:2]) <= 150.0)
        r = pose.rotation
        assert np.allclose(r.T @ r, np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
        tilts.append(math.degrees(math.acos(min(1.0, r[2, 2]))))
        yaws.append(math.degrees(math.atan2(r[1, 0], r[0, 0])))
    assert max(tilts) <= 5.0 + 1e-9 and max(tilts) > 4.0
    assert min(yaws) < -170.0 and max(yaws) > 170.0


# --- the JSON-lines contract ---------------------------------------------------------


def test_parse_jsonl_frame_reads_the_contract_line() -> None:
    frame, t, pts = parse_jsonl_frame(
        b'{"frame": 1234, "t": 12.345, "markers": [[1, 2, 3.5], [null, 0, 0]], "extra": 1}\n'
    )
    assert (frame, t) == (1234, 12.345)
    assert pts[0] == pytest.approx([1.0, 2.0, 3.5]) and np.isnan(pts[1, 0])
    assert parse_jsonl_frame(b'{"frame": 0, "t": 0, "markers": []}')[2].shape == (0, 3)


@pytest.mark.parametrize(
    ("line", "says"),
    [
        (b"garbage", "not JSON"),
        (b"\xff\xfe{", "not JSON"),
        (b"[" * 100_000, "not JSON"),
        (b"[1, 2, 3]", "JSON object"),
        (b'{"frame": -1, "t": 0, "markers": []}', "'frame'"),
        (b'{"frame": 1.5, "t": 0, "markers": []}', "'frame'"),
        (b'{"frame": true, "t": 0, "markers": []}', "'frame'"),
        (b'{"frame": 1, "t": "now", "markers": []}', "'t'"),
        (b'{"frame": 1, "t": NaN, "markers": []}', "'t' must be a finite"),
        (b'{"frame": 1, "t": 1' + b"0" * 400 + b', "markers": []}', "'t' must be a finite"),
        (b'{"frame": 1, "t": 0, "markers": [[1' + b"0" * 400 + b', 0, 0]]}', "beyond any float"),
        (b'{"frame": 1, "t": 0}', "'markers'"),
        (b'{"frame": 1, "t": 0, "markers": [[1, 2]]}', "marker 0"),
        (b'{"frame": 1, "t": 0, "markers": [[0, 0, 0], [1, "2", 3]]}', "marker 1"),
    ],
)
def test_parse_jsonl_frame_says_what_is_wrong(line: bytes, says: str) -> None:
    with pytest.raises(ValueError, match=says):
        parse_jsonl_frame(line)


def test_open_source_picks_the_backend_and_its_default_port() -> None:
    cases = {
        "jsonl": (JsonlSource, 7010),
        "qtm": (QtmSource, 22223),
        "natnet": (NatNetSource, 1510),
    }
    for name, (kind, port) in cases.items():
        source = open_source(MocapConfig(source=name))
        assert type(source) is kind and source.port == port
    assert open_source(MocapConfig(source="qtm", port=4000)).port == 4000


# --- live, over loopback -------------------------------------------------------------


async def test_frames_arrive_with_the_scene_content() -> None:
    async with streaming() as (sim, source):
        frames = await source.collect(20, 3.0)
        numbers = [f.frame for f in frames]
        assert numbers == list(range(numbers[0], numbers[0] + 20))
        for f in frames:
            assert np.array_equal(f.markers, sim.points_for(f.frame))  # exact over JSON
            assert f.markers.shape == (9, 3) and not f.markers.flags.writeable
            assert f.t_source == pytest.approx(f.frame / RATE)
        assert all(a.t_receive <= b.t_receive for a, b in itertools.pairwise(frames))
        stats = source.stats
        assert stats.connected and stats.received >= 20 and stats.decode_errors == 0


async def test_next_frame_raises_mocap_lost_when_the_stream_stops() -> None:
    async with streaming() as (sim, source):
        await source.next_frame(2.0)
        sim.pause()
        with pytest.raises(MocapLost) as lost:
            for _ in range(BUFFER_FRAMES + 20):  # drain what was buffered or in flight
                await source.next_frame(0.2)
        assert lost.value.code == FaultCode.MOCAP_LOST
        assert "within 0.20 s (connected)" in lost.value.reason
        sim.resume()
        await source.next_frame(2.0)
        assert source.stats.gaps >= 1  # the camera clock ran on while nothing was sent


async def test_no_server_gives_mocap_lost_in_time_not_a_hang() -> None:
    source = JsonlSource(fast_config(free_port()))
    await source.start()
    try:
        with pytest.raises(MocapLost, match="not connected"):
            await source.next_frame(0.3)
        with pytest.raises(MocapLost, match="0 of 5 marker frames"):
            await source.collect(5, 0.3)
    finally:
        await source.close()
    assert not source.connected


async def test_nan_absurd_points_and_garbage_lines_are_dropped_and_counted() -> None:
    async with streaming() as (sim, source):
        await source.next_frame(2.0)
        with capture_logs() as logs:
            sim.send_garbage(2)
            sim.send_nan(3)
            frames = await source.collect(15, 3.0)
        corrupted = 0
        for f in frames:
            expected = sim.points_for(f.frame)
            if len(f.markers) == len(expected) - 1:  # NaN point and absurd point dropped
                assert np.array_equal(f.markers, expected[1:])
                corrupted += 1
            else:
                assert np.array_equal(f.markers, expected)
        stats = source.stats
        assert corrupted == 3 and stats.dropped_points == 6
        assert stats.decode_errors == 2
        assert (stats.gaps, stats.frames_missed) == (1, 2)  # the garbage took two frame numbers
        errors = [e for e in logs if e["event"] == "mocap_decode_error"]
        assert (
            len(errors) == 2 and "garbage" in errors[0]["raw"] and "not JSON" in errors[0]["reason"]
        )


async def test_reconnects_after_the_server_drops_the_connection() -> None:
    async with streaming() as (sim, source):
        await source.next_frame(2.0)
        sim.drop_clients()
        await until(lambda: source.stats.reconnects == 1)
        frames = await source.collect(5, 2.0)
        assert all(np.array_equal(f.markers, sim.points_for(f.frame)) for f in frames)
        assert source.connected and sim.clients == 1


async def test_frame_gaps_are_counted_from_the_frame_number() -> None:
    async with streaming() as (sim, source):
        await source.collect(3, 2.0)
        assert source.stats.gaps == 0
        sim.skip(5)
        await source.collect(5, 2.0)
        assert (source.stats.gaps, source.stats.frames_missed) == (1, 5)


async def test_a_slow_consumer_never_grows_the_buffer() -> None:
    async with streaming() as (_sim, source):
        await until(lambda: source.stats.received >= 3 * BUFFER_FRAMES)
        stats = source.stats
        assert source.buffered == BUFFER_FRAMES
        assert stats.dropped_frames == stats.received - BUFFER_FRAMES
        oldest = await source.next_frame()
        assert stats.last_frame is not None
        assert oldest.frame >= stats.last_frame - BUFFER_FRAMES  # only the newest are kept


async def test_collect_gives_frames_received_after_the_call_even_beyond_the_buffer() -> None:
    async with streaming() as (_sim, source):
        await until(lambda: source.buffered == BUFFER_FRAMES)
        last = source.stats.last_frame
        assert last is not None
        frames = await source.collect(3 * BUFFER_FRAMES, 3.0)
        numbers = [f.frame for f in frames]
        assert numbers[0] > last and numbers == list(range(numbers[0], numbers[0] + len(frames)))


# --- cellctl sim mocap ---------------------------------------------------------------


def test_sim_cli_serves_the_scene_and_logs_the_truth() -> None:
    parser = argparse.ArgumentParser()
    sim_mocap.add_cli(parser)
    port = free_port()
    args = parser.parse_args(["--port", str(port), "--duration", "1.5", "--rod", "--seed", "4"])
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(sim_mocap.run_cli(args)))
    with capture_logs() as logs:
        thread.start()
        try:
            deadline = time.monotonic() + 5.0
            while True:
                try:
                    conn = socket.create_connection(("127.0.0.1", port), timeout=2.0)
                    break
                except ConnectionRefusedError:
                    assert time.monotonic() < deadline
                    time.sleep(0.02)
            with conn, conn.makefile("rb") as stream:
                frame, _, points = parse_jsonl_frame(stream.readline())
            assert frame >= 1 and points.shape == (7, 3)
        finally:
            thread.join(5.0)
    assert result == [0]
    (truth,) = [e for e in logs if e["event"] == "mocap_sim_scene"]
    assert truth["port"] == port and truth["protocol"] == "jsonl" and truth["rod_visible"]
    expected = Scene()
    expected.place_casting(np.random.default_rng(4))
    assert np.allclose(Transform.from_list(truth["T_C_V"]).matrix(), expected.T_C_V.matrix())


def test_sim_cli_refuses_a_recipe_without_a_config(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    sim_mocap.add_cli(parser)
    assert sim_mocap.run_cli(parser.parse_args(["--recipe", "3"])) == 2
    assert "--recipe needs --config" in capsys.readouterr().err


# --- reading lazily while nobody asks for frames ---------------------------------------


@pytest.fixture
def decoded(monkeypatch: pytest.MonkeyPatch) -> list[bytes]:
    """Every line the source decodes into a frame, in order."""
    lines: list[bytes] = []
    real = mocap_module.parse_jsonl_frame

    def counting(line: bytes) -> tuple[int, float, np.ndarray]:
        lines.append(line)
        return real(line)

    monkeypatch.setattr(mocap_module, "parse_jsonl_frame", counting)
    return lines


async def test_idle_source_counts_frames_without_decoding_them(decoded: list[bytes]) -> None:
    async with streaming() as (sim, source):
        await until(lambda: source.stats.received > 0)
        await asyncio.sleep(0.05)
        before, received = len(decoded), source.stats.received
        await asyncio.sleep(1.0)  # nobody asks: read every IDLE_READ s, newest line decoded
        assert source.stats.received - received >= 0.8 * RATE
        assert len(decoded) - before <= 1.0 / mocap_module.IDLE_READ + 2
        assert source.stats.gaps == 0 and source.buffered == BUFFER_FRAMES
        frame = await source.next_frame()  # decoded when taken
        assert np.array_equal(frame.markers, sim.points_for(frame.frame))
        window = await source.collect(10, 2.0)  # fresh frames, each decoded as it arrives
        numbers = [f.frame for f in window]
        assert numbers == list(range(numbers[0], numbers[0] + 10))
        assert numbers[0] > frame.frame


async def test_latest_shows_the_newest_frame_and_keeps_the_source_lazy(
        decoded: list[bytes]) -> None:
    async with streaming() as (sim, source):
        await until(lambda: source.latest is not None)
        await asyncio.sleep(0.05)
        before, shown = len(decoded), set()
        for _ in range(20):  # a view asking 20 times a second for a second
            frame = source.latest
            assert frame is not None
            assert np.array_equal(frame.markers, sim.points_for(frame.frame))
            shown.add(frame.frame)
            await asyncio.sleep(0.05)
        assert len(decoded) - before <= 1.0 / mocap_module.IDLE_READ + 2, "still lazy"
        assert len(shown) >= 2, "the newest frame moves on at each idle read"


async def test_a_garbled_line_is_reported_while_idle_too() -> None:
    async with streaming() as (sim, source):
        await until(lambda: source.stats.received > 0)
        await asyncio.sleep(0.05)
        with capture_logs() as logs:
            sim.send_garbage(1)
            await until(lambda: source.stats.decode_errors == 1, timeout=2.0)
        assert [e["event"] for e in logs] == ["mocap_decode_error"]
        assert "not JSON" in logs[0]["reason"] and "garbage" in logs[0]["raw"]


async def test_a_coordinate_beyond_any_float_is_one_decode_error_not_a_lost_session() -> None:
    """10**400 overflows float(): counted like any garbled line, the stream goes on."""
    lines = [b'{"frame": 1, "t": 0.0, "markers": [[1' + b"0" * 400 + b', 0, 0]]}\n'] + [
        b'{"frame": %d, "t": 0.01, "markers": [[1, 2, 3]]}\n' % k for k in range(2, 40)
    ]

    async def serve(_: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        for line in lines:
            writer.write(line)
            await writer.drain()
            await asyncio.sleep(0.005)
        await asyncio.sleep(5)

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    source = open_source(fast_config(int(server.sockets[0].getsockname()[1])))
    await source.start()
    try:
        frames = await source.collect(5, 3.0)
        assert [f.markers.tolist() for f in frames] == [[[1.0, 2.0, 3.0]]] * 5
        await until(lambda: source.stats.decode_errors == 1, timeout=2.0)
        assert source.stats.reconnects == 0
    finally:
        await source.close()
        server.close()
