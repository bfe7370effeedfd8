"""The live view and the metrics of the running cell, end to end over loopback: the real
simulators, the runtime with `[live]` and `[metrics]` on, a real WebSocket client speaking
the Foxglove protocol, a client that never reads, and Prometheus's own text parser."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from live_helpers import FoxgloveClient, stuck_client
from test_e2e import CELLCTL
from test_metrics import scrape
from test_runtime import RECIPE, fast, lines, moving, until

from cellctl.config import CellConfig, example_config_path, load_config
from cellctl.demo import SimCell, sim_cell
from cellctl.live import LiveServer
from cellctl.metrics import MetricsServer
from cellctl.record import schemas
from cellctl.record.reader import RecordingReader
from cellctl.states import State

pytestmark = pytest.mark.slow


def monitored(cfg: CellConfig) -> CellConfig:
    """`cfg` with the live view and the metrics on, on ports the system picks."""
    return cfg.model_copy(update={
        "live": cfg.live.model_copy(update={"enabled": True, "port": 0}),
        "metrics": cfg.metrics.model_copy(update={"enabled": True, "port": 0}),
    })


@pytest.fixture
async def cell(tmp_path: Path) -> AsyncIterator[SimCell]:
    base = monitored(fast(load_config(example_config_path())))
    async with sim_cell(base, state_dir=tmp_path / "state", log_dir=tmp_path / "logs",
                        speed_scale=1.0, rate_hz=200.0, say=lambda _: None) as c:
        yield c


def live_of(cell: SimCell) -> LiveServer:
    endpoints = cell.runtime.monitoring.endpoints
    assert endpoints is not None and endpoints.live is not None
    return endpoints.live


def metrics_server_of(cell: SimCell) -> MetricsServer:
    endpoints = cell.runtime.monitoring.endpoints
    assert endpoints is not None and endpoints.metrics_server is not None
    return endpoints.metrics_server


def children(tf: dict[str, Any]) -> set[str]:
    return {str(t["child_frame_id"]) for t in tf["transforms"]}


async def test_a_viewer_decodes_the_running_cells_transforms_and_log_lines(
        cell: SimCell) -> None:
    viewer = await asyncio.to_thread(FoxgloveClient, live_of(cell).port)
    got: dict[str, list[dict[str, Any]]] = {schemas.TF: [], schemas.LOG: []}

    def seen_the_cycle() -> bool:
        return (any("valve" in children(m) for m in got[schemas.TF])
                and any(m["message"].startswith("cycle_ended ") for m in got[schemas.LOG]))

    def read() -> None:
        for topic, _, message in viewer.messages(timeout=60):
            got[topic].append(message)
            if seen_the_cycle():
                return

    try:
        viewer.subscribe(schemas.TF, schemas.LOG)
        reader = asyncio.ensure_future(asyncio.to_thread(read))
        await cell.operator.calibrate()
        report = await cell.operator.cycle(1, 1, RECIPE)
        assert report.ok, report.note
        await asyncio.wait_for(reader, 30)
    finally:
        viewer.close()
    await cell.runtime.close()
    # what the viewer decoded is what the recording holds: the same transforms, same times
    path = cell.runtime.recording
    assert path is not None
    recorded = [m.json() for m in RecordingReader(path, topics=[schemas.TF])]
    live_valve = next(m for m in got[schemas.TF] if "valve" in children(m))
    assert live_valve in recorded
    assert any("home" in children(m) for m in got[schemas.TF]), "the calibration's frame"
    ended = next(m for m in got[schemas.LOG] if m["message"].startswith("cycle_ended "))
    assert 'result="ok"' in ended["message"] and "cycle_id=" in ended["message"]


async def test_a_client_that_never_reads_stops_neither_the_cycle_nor_the_stop(
        cell: SimCell) -> None:
    live = live_of(cell)
    probe = await asyncio.to_thread(FoxgloveClient, live.port)
    channel_ids = [probe.channels[t.name]["id"] for t in schemas.TOPICS]
    probe.close()
    stuck = await asyncio.to_thread(stuck_client, live.port, channel_ids)
    try:
        await until(lambda: live.stats.clients == 1, "the stuck client connected")
        await cell.operator.calibrate()
        report = await cell.operator.cycle(1, 1, RECIPE)
        assert report.ok, report.note
        await moving(cell)
        last_move = lines(cell, "MOVE")[-1][0]
        cell.sims.plc.set_safety(False, True, True)  # the E-stop chain opens mid-motion
        block = await cell.operator.in_state(State.Fault)
        assert block.fault_code == 1
        await until(lambda: any(t > last_move for t, _ in lines(cell, "STOP")), "STOP")
        await until(lambda: not cell.sims.robot.moving, "robot stopped")
        assert live.stats.clients == 1, "the stuck client is still there, never read"
    finally:
        stuck.close()


async def test_the_metrics_count_the_cycles_faults_and_state(cell: SimCell) -> None:
    op = cell.operator
    await op.calibrate()
    cycles = 2
    for n in range(1, cycles + 1):
        report = await op.cycle(n, cycles, RECIPE)
        assert report.ok, report.note
    await moving(cell)
    cell.sims.plc.set_safety(False, True, True)
    await op.in_state(State.Fault)
    await until(lambda: cell.runtime.journal.run is None, "the faulted cycle closed")
    got = await asyncio.to_thread(scrape, metrics_server_of(cell).port)
    assert got[("cellctl_cycles_total", (("result", "ok"),))] == cycles
    assert got[("cellctl_cycles_total", (("result", "fault"),))] == 1
    assert got[("cellctl_cycles_total", (("result", "aborted"),))] == 0
    assert got[("cellctl_faults_total", (("code", "ESTOP"),))] == 1
    assert got[("cellctl_state", (("cellctl_state", "Fault"),))] == 1
    assert got[("cellctl_state", (("cellctl_state", "Calibrated"),))] == 0
    # every cycle was solved (the faulted one too, before its MOVE): one residual each
    assert got[("cellctl_positioning_residual_meters_count", ())] == cycles + 1
    assert 0 < got[("cellctl_positioning_residual_meters_sum", ())] < (cycles + 1) * 1e-3
    assert abs(got[("cellctl_calibration_timestamp_seconds", ())] - time.time()) < 120
    assert got[("cellctl_plc_link_up", ())] == 1
    assert got[("cellctl_robot_link_up", ())] == 1 and got[("cellctl_mocap_link_up", ())] == 1
    assert got[("cellctl_recorder_written_bytes_total", ())] > 0
    assert got[("cellctl_live_clients", ())] == 0


def test_run_with_the_live_port_in_use_exits_1_naming_the_key(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        config = tmp_path / "cell.toml"
        text = example_config_path().read_text(encoding="utf-8")  # state, logs: beside it
        config.write_text(text + f"\n[live]\nenabled = true\nport = {port}\n", encoding="utf-8")
        done = subprocess.run([*CELLCTL, "run", "--config", str(config)], capture_output=True,
                              timeout=60, check=False)
    err = done.stderr.decode().strip()
    assert done.returncode == 1, err
    assert err.count("\n") == 0 and "live.port" in err and str(port) in err, err
    assert "Traceback" not in err


async def test_a_start_that_fails_leaves_the_collector_as_it_found_it(
        tmp_path: Path) -> None:
    """The start freezes the heap out of the collector before the drivers come up; a start
    that fails (the live port taken) unfreezes it, closed or not."""
    import gc

    from cellctl.live import ListenError
    from cellctl.runtime import CellRuntime

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        cfg = load_config(example_config_path())
        cfg = cfg.model_copy(update={"live": cfg.live.model_copy(
            update={"enabled": True, "port": taken.getsockname()[1]})})
        rt = CellRuntime(cfg, state_dir=tmp_path / "state", log_dir=tmp_path / "logs")
        with pytest.raises(ListenError):
            await rt.start()
    assert gc.get_freeze_count() == 0


async def test_between_windows_marker_frames_are_read_for_a_subscriber_only(
        cell: SimCell) -> None:
    live = live_of(cell)
    assert not cell.runtime.journal.window_open  # Idle, not calibrated: no window runs
    recipe = cell.cfg.recipe(RECIPE)
    assert recipe is not None
    cell.operator.place_casting(recipe)  # its markers are in the frames
    sent_before = live.stats.sent
    await asyncio.sleep(0.5)
    assert live.stats.sent == sent_before, "nobody subscribes: nothing is sent"
    viewer = await asyncio.to_thread(FoxgloveClient, live.port)
    try:
        viewer.subscribe(schemas.MARKERS)

        def first_markers() -> tuple[int, dict[str, Any]]:
            return next((t, m) for topic, t, m in viewer.messages(timeout=10)
                        if topic == schemas.MARKERS)

        t1, scene = await asyncio.to_thread(first_markers)
        t2, _ = await asyncio.to_thread(first_markers)
    finally:
        viewer.close()
    (entity,) = scene["entities"]
    assert entity["metadata"] == [{"key": "window", "value": "idle"}]
    assert len(entity["spheres"]) == len(recipe.markers.points()), "the casting's markers"
    assert t2 - t1 >= 0.9e9 / cell.cfg.live.markers_hz, "at most at the capped rate"
