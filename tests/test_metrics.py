"""The Prometheus endpoint, scraped over HTTP and read with prometheus_client's own parser;
the PLC figures come from a real PlcClient polling a real PlcSim."""

from __future__ import annotations

import asyncio
import http.client
import socket
import threading
import time
from collections.abc import Iterator

import pytest
from prometheus_client.parser import text_string_to_metric_families

from cellctl.config import LiveConfig, MetricsConfig, PlcConfig, parse_config
from cellctl.contract import State
from cellctl.faults import FaultCode
from cellctl.io.plc_modbus import PlcClient, PlcRestored
from cellctl.live import ListenError, LiveServer, is_loopback
from cellctl.live.endpoints import start_endpoints
from cellctl.metrics import (
    LinkFigures,
    Metrics,
    MetricsServer,
    RecorderFigures,
    Sources,
    live_figures,
    plc_figures,
)
from cellctl.sim.plc import PlcSim

Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


def _get(port: int, path: str = "/metrics", method: str = "GET") -> tuple[int, str]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.request(method, path)
        response = conn.getresponse()
        return response.status, response.read().decode()
    finally:
        conn.close()


def scrape(port: int) -> Samples:
    status, text = _get(port)
    assert status == 200
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


@pytest.fixture
def metrics() -> Iterator[tuple[Metrics, MetricsServer]]:
    m = Metrics()
    server = MetricsServer(m, MetricsConfig(port=0, max_requests_per_second=1000),
                           render_seconds=0.0)
    server.start()
    yield m, server
    server.close()


def test_event_metrics_match_what_was_fed(metrics: tuple[Metrics, MetricsServer]) -> None:
    m, server = metrics
    for residual in (0.2, 0.3, 0.7):
        m.cycle_ended("ok", residual_mm=residual, error_mm=residual / 2)
    m.cycle_ended("fault")
    m.fault(FaultCode.MARKERS_INVALID)
    m.fault(FaultCode.MARKERS_INVALID)
    m.fault(FaultCode.ROBOT_TIMEOUT)
    m.set_state(State.Measuring)
    m.calibrated(1_765_000_000.0, drift_mm=0.25)
    m.plc_lost()
    got = scrape(server.port)
    assert got[("cellctl_cycles_total", (("result", "ok"),))] == 3
    assert got[("cellctl_cycles_total", (("result", "fault"),))] == 1
    assert got[("cellctl_cycles_total", (("result", "aborted"),))] == 0
    assert got[("cellctl_faults_total", (("code", "MARKERS_INVALID"),))] == 2
    assert got[("cellctl_faults_total", (("code", "ROBOT_TIMEOUT"),))] == 1
    assert got[("cellctl_faults_total", (("code", "ESTOP"),))] == 0
    assert got[("cellctl_state", (("cellctl_state", "Measuring"),))] == 1
    assert got[("cellctl_state", (("cellctl_state", "Idle"),))] == 0
    assert got[("cellctl_positioning_residual_meters_count", ())] == 3
    assert got[("cellctl_positioning_residual_meters_sum", ())] == pytest.approx(1.2e-3)
    assert got[("cellctl_positioning_residual_meters_bucket", (("le", "0.00025"),))] == 1
    assert got[("cellctl_positioning_residual_meters_bucket", (("le", "0.0005"),))] == 2
    assert got[("cellctl_positioning_error_meters_sum", ())] == pytest.approx(0.6e-3)
    assert got[("cellctl_calibration_timestamp_seconds", ())] == 1_765_000_000.0
    assert got[("cellctl_calibration_drift_meters", ())] == pytest.approx(0.25e-3)
    assert got[("cellctl_plc_losses_total", ())] == 1


async def test_driver_figures_are_read_at_scrape_time(
        metrics: tuple[Metrics, MetricsServer]) -> None:
    m, server = metrics
    sim = PlcSim()
    sim.set_safety(True, True, True)
    await sim.start()
    plc = PlcClient(PlcConfig(host="127.0.0.1", port=sim.port))
    live = LiveServer(LiveConfig(port=0))
    live.start()
    await plc.start()
    try:
        while not isinstance(await asyncio.wait_for(plc.next_event(), 5), PlcRestored):
            pass
        viewer = socket.create_connection(("127.0.0.1", live.port))
        deadline = time.monotonic() + 5
        while live.stats.clients != 1 and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        m.watch(Sources(
            plc=lambda: plc_figures(plc),
            robot=lambda: LinkFigures(up=True, reconnects=2),
            mocap=lambda: LinkFigures(up=False, reconnects=0),
            recorder=lambda: RecorderFigures(queue_depth=7, dropped_events=1,
                                             written_bytes=123_456),
            live=lambda: live_figures(live),
        ))
        got = await asyncio.to_thread(scrape, server.port)
        viewer.close()
    finally:
        await plc.close()
        await sim.stop()
        live.close()
    assert got[("cellctl_plc_link_up", ())] == 1
    median = got[("cellctl_plc_poll_round_trip_seconds", (("quantile", "0.5"),))]
    worst = got[("cellctl_plc_poll_round_trip_seconds", (("quantile", "1.0"),))]
    assert 0 < median <= worst < 1.0
    assert 0 <= got[("cellctl_plc_missed_heartbeats_total", ())] <= plc.missed_heartbeats
    assert got[("cellctl_robot_link_up", ())] == 1
    assert got[("cellctl_robot_reconnects_total", ())] == 2
    assert got[("cellctl_mocap_link_up", ())] == 0
    assert got[("cellctl_recorder_queue_depth", ())] == 7
    assert got[("cellctl_recorder_dropped_events_total", ())] == 1
    assert got[("cellctl_recorder_written_bytes_total", ())] == 123_456
    assert got[("cellctl_live_clients", ())] == 1
    assert got[("cellctl_live_rejected_connections_total", ())] == 0


def test_the_page_is_rendered_at_most_once_a_second() -> None:
    m = Metrics()
    server = MetricsServer(m, MetricsConfig(port=0, max_requests_per_second=1000))
    server.start()
    try:
        for _ in range(20):
            scrape(server.port)
        assert server.stats.requests == 20
        assert server.stats.renders == 1
    finally:
        server.close()


def test_only_get_metrics_is_served(metrics: tuple[Metrics, MetricsServer]) -> None:
    _, server = metrics
    assert _get(server.port, "/other")[0] == 404
    assert _get(server.port, "/metrics", method="POST")[0] == 405


def test_a_port_in_use_is_an_error_naming_the_key() -> None:
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = taken.getsockname()[1]
    try:
        with pytest.raises(ListenError, match=rf"metrics\.port {port}: already in use"):
            MetricsServer(Metrics(), MetricsConfig(port=port)).start()
    finally:
        taken.close()


def test_config_sections_default_to_off_on_loopback_and_reject_unknown_keys() -> None:
    config = parse_config({})
    assert not config.live.enabled and not config.metrics.enabled
    assert (config.live.host, config.live.port) == ("127.0.0.1", 8765)
    assert (config.metrics.host, config.metrics.port) == ("127.0.0.1", 9108)
    config = parse_config({"live": {"enabled": True, "port": 9000, "max_clients": 2},
                           "metrics": {"enabled": True, "host": "0.0.0.0"}})
    assert config.live.port == 9000 and config.live.max_clients == 2
    assert config.metrics.host == "0.0.0.0"
    with pytest.raises(Exception, match=r"live\.prot"):
        parse_config({"live": {"prot": 1}})


def test_loopback_addresses() -> None:
    assert all(map(is_loopback, ("127.0.0.1", "127.1.2.3", "::1", "localhost")))
    assert not any(map(is_loopback, ("0.0.0.0", "::", "10.0.0.5", "cell-pc")))


def test_endpoints_start_what_the_config_enables_and_nothing_when_one_port_is_taken() -> None:
    off = start_endpoints(parse_config({}))
    assert off.live is None and off.metrics_server is None
    off.metrics.cycle_ended("ok")  # updates work with nothing served
    both = start_endpoints(parse_config({"live": {"enabled": True, "port": 0},
                                         "metrics": {"enabled": True, "port": 0}}))
    try:
        assert both.live is not None and both.metrics_server is not None
        both.metrics.cycle_ended("aborted")
        got = scrape(both.metrics_server.port)
        assert got[("cellctl_cycles_total", (("result", "aborted"),))] == 1
        live_port = both.live.port
        with pytest.raises(ListenError, match=rf"live\.port {live_port}"):
            start_endpoints(parse_config({"live": {"enabled": True, "port": live_port},
                                          "metrics": {"enabled": True, "port": 0}}))
        serving = [t for t in threading.enumerate() if t.name.startswith("cellctl-metrics")]
        assert len(serving) == MetricsConfig().max_connections  # only `both`'s are left
    finally:
        both.close()
