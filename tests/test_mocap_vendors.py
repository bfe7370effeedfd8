"""Motion capture over the vendor protocols: QTM RT and NatNet sources against their simulators.

The simulators are also checked against the vendor client packages themselves
(qtm_rt, natnet), so the sources are tested against servers those clients accept.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator

import natnet
import numpy as np
import pytest
import qtm_rt
from mocap_helpers import fast_config, until
from natnet import Version

from cellctl.io.mocap import MocapSource, open_source
from cellctl.io.mocap_natnet import PARAM_OCCLUDED, PARAM_UNLABELED, decode_frame
from cellctl.sim.mocap import MocapSim, StreamSim
from cellctl.sim.natnet_server import NatNetSim, frame_of_data
from cellctl.sim.qtm_server import QtmSim
from cellctl.sim.scene import Scene

RATE = 200.0
#: float32 on the wire: ~6e-8 relative, positions up to ~700 mm
FLOAT32_MM = 1e-3



def scene() -> Scene:
    s = Scene(rod_visible=True, strays=1)
    s.place_casting(np.random.default_rng(2))
    return s


@contextlib.asynccontextmanager
async def streaming(sim: StreamSim, source: str) -> AsyncIterator[MocapSource]:
    await sim.start()
    src = open_source(fast_config(sim.port, source))
    await src.start()
    try:
        yield src
    finally:
        await src.close()
        await sim.stop()



async def assert_frames_match(sim: StreamSim, source: MocapSource, n: int = 10) -> None:
    frames = await source.collect(n, 3.0)
    for f in frames:
        assert f.markers == pytest.approx(sim.points_for(f.frame), abs=FLOAT32_MM)
        assert f.t_source == pytest.approx(f.frame / sim.rate_hz, abs=1e-6)


# --- Qualisys QTM RT -----------------------------------------------------------------


async def test_qtm_frames_carry_the_scene() -> None:
    sim = QtmSim(scene(), rate_hz=RATE, seed=5)
    async with streaming(sim, "qtm") as source:
        await assert_frames_match(sim, source)
        assert source.stats.decode_errors == 0 and source.stats.gaps == 0


async def test_qtm_sim_is_accepted_by_qtm_rt() -> None:
    sim = QtmSim(scene(), rate_hz=RATE, seed=5)
    await sim.start()
    try:
        connection = await qtm_rt.connect("127.0.0.1", sim.port, version="1.25", timeout=2)
        assert connection is not None
        assert await connection.byte_order() == b"Little endian"
        assert (await connection.qtm_version()).startswith(b"QTM Version is")
        packets: list[qtm_rt.QRTPacket] = []
        with pytest.raises(qtm_rt.QRTCommandException, match="only 3DNoLabels"):
            await connection.stream_frames(components=["3d"], on_packet=packets.append)
        await connection.stream_frames(
            frames="frequencydivisor:2", components=["3DNoLabels"], on_packet=packets.append
        )
        await until(lambda: len(packets) >= 4)
        assert all(p.framenumber % 2 == 0 for p in packets)
        _, markers = packets[0].get_3d_markers_no_label()
        xyz = np.array([(m.x, m.y, m.z) for m in markers])
        assert xyz == pytest.approx(sim.points_for(packets[0].framenumber), abs=FLOAT32_MM)
        await connection.stream_frames_stop()
        connection.disconnect()
    finally:
        await sim.stop()


async def test_qtm_garbage_is_counted_and_a_dropped_link_comes_back() -> None:
    sim = QtmSim(scene(), rate_hz=RATE, seed=5)
    async with streaming(sim, "qtm") as source:
        await source.next_frame(2.0)
        sim.send_garbage(2)
        sim.send_nan(1)
        await until(lambda: source.stats.decode_errors == 2 and source.stats.dropped_points == 2)
        sim.drop_clients()
        await until(lambda: source.stats.reconnects == 1)
        await assert_frames_match(sim, source, 5)


async def test_qtm_connects_while_nothing_is_measured_and_frames_follow() -> None:
    sim = QtmSim(scene(), rate_hz=RATE, seed=5)
    sim.pause()  # QTM answers streamframes with "no more data"
    async with streaming(sim, "qtm") as source:
        await until(lambda: source.connected)
        with pytest.raises(asyncio.TimeoutError):
            await asyncio.wait_for(source.collect(1, 10.0), 0.3)
        sim.resume()
        await assert_frames_match(sim, source, 5)


# --- OptiTrack NatNet ----------------------------------------------------------------


@pytest.mark.parametrize("version", [(3, 1), (4, 1)])
async def test_natnet_frames_carry_the_scene(version: tuple[int, int]) -> None:
    sim = NatNetSim(scene(), rate_hz=RATE, seed=5, version=version)
    async with streaming(sim, "natnet") as source:
        await assert_frames_match(sim, source)
        assert source.stats.decode_errors == 0


async def test_natnet_sim_is_accepted_by_the_natnet_client() -> None:
    sim = NatNetSim(scene(), rate_hz=RATE, seed=5, version=(4, 1))
    await sim.start()
    client = natnet.NatNetClient(
        server_ip_address="127.0.0.1",
        local_ip_address="127.0.0.1",
        command_port=sim.port,
        use_multicast=False,
    )
    frames: list[natnet.DataFrame] = []
    client.on_data_frame_received_event.handlers.append(frames.append)
    try:
        await asyncio.to_thread(client.connect, 2.0)
        assert str(client.server_info.nat_net_protocol_version) == "4.1.0.0"
        deadline = time.monotonic() + 3.0
        while len(frames) < 3 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
            client.update_sync()
        frame = frames[-1]
        labelled = np.array([m.pos for m in frame.labeled_markers]) * 1000.0
        expected = sim.points_for(frame.prefix.frame_number)
        assert labelled == pytest.approx(expected, abs=FLOAT32_MM)
        assert all(m.unlabeled and m.model_id == 0 for m in frame.labeled_markers)
        assert len(frame.unlabeled_marker_pos) == len(expected)  # the legacy list, too
    finally:
        client.shutdown()
        await sim.stop()


def test_natnet_decoder_skips_occluded_markers_and_refuses_broken_packets() -> None:
    points_m = np.array([[0.1, 0.2, 0.3], [9.0, 9.0, 9.0], [0.4, 0.5, 0.6]])
    params = [PARAM_UNLABELED, PARAM_OCCLUDED, 0]
    data = frame_of_data(42, 1.5, points_m, (4, 1), params)
    frame, t, mm = decode_frame(data, Version(4, 1, 0, 0))
    assert (frame, t) == (42, 1.5)
    assert mm == pytest.approx(points_m[[0, 2]] * 1000.0, abs=FLOAT32_MM)  # occluded one skipped
    with pytest.raises(ValueError, match="header says"):
        decode_frame(data[:-6], Version(4, 1, 0, 0))
    truncated = data[:2] + (len(data) - 30).to_bytes(2, "little") + data[4:-26]
    with pytest.raises(ValueError, match="truncated or malformed"):
        decode_frame(truncated, Version(4, 1, 0, 0))


async def test_natnet_garbage_is_counted_and_a_forgotten_client_reconnects() -> None:
    sim = NatNetSim(scene(), rate_hz=RATE, seed=5)
    async with streaming(sim, "natnet") as source:
        await source.next_frame(2.0)
        sim.send_garbage(1)
        await until(lambda: source.stats.decode_errors == 1)
        sim.drop_clients()  # the server forgets us: the stream stalls, the source connects anew
        await until(lambda: source.stats.reconnects == 1, timeout=8.0)
        await assert_frames_match(sim, source, 5)


# --- all backends --------------------------------------------------------------------


async def test_every_backend_delivers_the_same_scene() -> None:
    shared, seed = scene(), 9
    sims: list[tuple[StreamSim, str]] = [
        (MocapSim(shared, rate_hz=RATE, seed=seed), "jsonl"),
        (QtmSim(shared, rate_hz=RATE, seed=seed), "qtm"),
        (NatNetSim(shared, rate_hz=RATE, seed=seed), "natnet"),
    ]
    async with contextlib.AsyncExitStack() as stack:
        sources = [await stack.enter_async_context(streaming(s, kind)) for s, kind in sims]
        for source in sources:
            for f in await source.collect(5, 3.0):
                truth = shared.frame_points(np.random.default_rng([seed, f.frame]))
                assert f.markers == pytest.approx(truth, abs=FLOAT32_MM)
