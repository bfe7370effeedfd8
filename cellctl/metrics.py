"""The Prometheus endpoint: what plant IT watches the cell by, without touching its loop.

Two kinds of figures, each fed the cheapest way:
- events the drivers do not count (cycles by result, faults by code, the state, the
  positioning histograms, the calibration) come through a typed API the runtime calls
  once per event (`cycle_ended`, `fault`, `set_state`, `calibrated`): a counter
  increment, no I/O;
- what the drivers, the recorder and the live view already count is read from their
  stats at scrape time (`watch`): nothing at all on the control path.

The server is small and bounded: `max_connections` threads, each accepting from one
listening socket with a backlog of the same size, one request per connection and a
short socket timeout; at most `max_requests_per_second` connections are taken a second
(the rest wait in the kernel's backlog or are refused there) and the page is rendered at
most once a second. A flood of scrapes therefore costs a bounded, small share of the
interpreter that the PLC poll thread shares (bench/live.py measures it).
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import structlog
from prometheus_client import CollectorRegistry, Counter, Enum, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.exposition import CONTENT_TYPE_LATEST, generate_latest
from prometheus_client.registry import Collector

from cellctl.config import MetricsConfig
from cellctl.contract import State
from cellctl.faults import FaultCode
from cellctl.io.mocap import MocapSource
from cellctl.io.plc_modbus import PlcClient
from cellctl.io.robot import RobotClient
from cellctl.live import LiveServer, listen

log = structlog.get_logger()

M_PER_MM = 1e-3
CycleResult = Literal["ok", "fault", "aborted"]
#: positioning residuals and errors (m): 10 um to 5 mm, the range between marker noise
#: and a refused solve
POSITION_BUCKETS_M = (1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3)
#: quantiles of the PLC poll round trip over the driver's recent window
ROUND_TRIP_QUANTILES = (0.5, 0.99, 1.0)
#: a scrape within this long of the previous render gets the same page
RENDER_SECONDS = 1.0
#: a connection that has not sent its request within this long is closed
REQUEST_TIMEOUT = 2.0
_MAX_REQUEST = 8192


# -- figures read at scrape time -------------------------------------------------------------

@dataclass(frozen=True)
class PlcFigures:
    up: bool
    round_trips_s: Sequence[float]  #: recent poll round trips, oldest first
    missed_heartbeats: int  #: pc_heartbeat slots skipped (overrun polls) since start


@dataclass(frozen=True)
class LinkFigures:
    up: bool
    reconnects: int  #: times the link was lost and had to be made again


@dataclass(frozen=True)
class RecorderFigures:
    queue_depth: int
    dropped_events: int
    written_bytes: int


@dataclass(frozen=True)
class LiveFigures:
    clients: int
    dropped_messages: int
    rejected_connections: int


def plc_figures(client: PlcClient) -> PlcFigures:
    return PlcFigures(client.connected, tuple(client.round_trips), client.missed_heartbeats)


def robot_figures(client: RobotClient) -> LinkFigures:
    return LinkFigures(client.connected, client.stats.losses)


def mocap_figures(source: MocapSource) -> LinkFigures:
    stats = source.stats
    return LinkFigures(stats.connected, stats.reconnects)


def live_figures(server: LiveServer) -> LiveFigures:
    stats = server.stats
    return LiveFigures(stats.clients, stats.dropped, stats.rejected)


@dataclass(frozen=True)
class Sources:
    """Where the scrape-time figures come from; a part the cell does not run is None."""

    plc: Callable[[], PlcFigures] | None = None
    robot: Callable[[], LinkFigures] | None = None
    mocap: Callable[[], LinkFigures] | None = None
    recorder: Callable[[], RecorderFigures] | None = None
    live: Callable[[], LiveFigures] | None = None


def _quantile(ordered: Sequence[float], q: float) -> float:
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


class _SourcesCollector(Collector):
    def __init__(self) -> None:
        self.sources = Sources()

    def describe(self) -> Iterable[Metric]:
        return ()  # families vary with the sources: collected only when scraped

    def collect(self) -> Iterable[Metric]:
        s = self.sources
        if s.plc is not None:
            yield from _plc_metrics(s.plc())
        for name, source in (("robot", s.robot), ("mocap", s.mocap)):
            if source is not None:
                link = source()
                yield _gauge(f"cellctl_{name}_link_up", f"1 while the {name} link is up",
                             float(link.up))
                yield _counter(f"cellctl_{name}_reconnects", f"{name} link losses since start",
                               link.reconnects)
        if s.recorder is not None:
            rec = s.recorder()
            yield _gauge("cellctl_recorder_queue_depth", "events waiting for the writer",
                         rec.queue_depth)
            yield _counter("cellctl_recorder_dropped_events", "events the recorder lost",
                           rec.dropped_events)
            yield _counter("cellctl_recorder_written_bytes", "bytes written to recordings",
                           rec.written_bytes)
        if s.live is not None:
            live = s.live()
            yield _gauge("cellctl_live_clients", "live view clients connected", live.clients)
            yield _counter("cellctl_live_dropped_messages",
                           "live view messages dropped (queue full)", live.dropped_messages)
            yield _counter("cellctl_live_rejected_connections",
                           "live view connections refused at live.max_clients",
                           live.rejected_connections)


def _plc_metrics(plc: PlcFigures) -> Iterator[Metric]:
    yield _gauge("cellctl_plc_link_up", "1 while the PLC link is up and its heartbeat moves",
                 float(plc.up))
    trips = sorted(plc.round_trips_s)
    family = GaugeMetricFamily("cellctl_plc_poll_round_trip_seconds",
                               "PLC poll round trip (read + write) over the recent polls",
                               labels=["quantile"])
    for q in ROUND_TRIP_QUANTILES if trips else ():
        family.add_metric([str(q)], _quantile(trips, q))
    yield family
    yield _counter("cellctl_plc_missed_heartbeats",
                   "pc_heartbeat slots skipped since start (polls that overran plc.poll_period)",
                   plc.missed_heartbeats)


def _gauge(name: str, doc: str, value: float) -> GaugeMetricFamily:
    return GaugeMetricFamily(name, doc, value=value)


def _counter(name: str, doc: str, value: float) -> CounterMetricFamily:
    return CounterMetricFamily(name, doc, value=value)


# -- the metrics and their typed updates -----------------------------------------------------

class Metrics:
    """The cell's Prometheus metrics; every update is a few microseconds, from any thread."""

    def __init__(self) -> None:
        self.registry = r = CollectorRegistry()
        self._cycles = Counter("cellctl_cycles", "cycles ended, by result", ["result"],
                               registry=r)
        self._faults = Counter("cellctl_faults", "faults raised, by fault code name", ["code"],
                               registry=r)
        self._state = Enum("cellctl_state", "the cell's state", states=[s.name for s in State],
                           registry=r)
        self._residual = Histogram("cellctl_positioning_residual_meters",
                                   "RMS marker residual of each cycle's solve", registry=r,
                                   buckets=POSITION_BUCKETS_M)
        self._error = Histogram("cellctl_positioning_error_meters",
                                "achieved positioning error of each cycle (closed loop)",
                                registry=r, buckets=POSITION_BUCKETS_M)
        self._calibrated = Gauge("cellctl_calibration_timestamp_seconds",
                                 "when the calibration in use was made (Unix time)", registry=r)
        self._drift = Gauge("cellctl_calibration_drift_meters",
                            "drift of the home frame measured against the calibration",
                            registry=r)
        self._plc_losses = Counter("cellctl_plc_losses", "PLC lost (link or heartbeat)",
                                   registry=r)
        for result in ("ok", "fault", "aborted"):
            self._cycles.labels(result)  # every series exists from the start, at 0
        for code in FaultCode:
            if code is not FaultCode.NONE:
                self._faults.labels(code.name)
        self._sources = _SourcesCollector()
        r.register(self._sources)

    def watch(self, sources: Sources) -> None:
        """Read these figures at every scrape (replaces the previous sources)."""
        self._sources.sources = sources

    def cycle_ended(self, result: CycleResult, residual_mm: float | None = None,
                    error_mm: float | None = None) -> None:
        self._cycles.labels(result).inc()
        if residual_mm is not None:
            self._residual.observe(residual_mm * M_PER_MM)
        if error_mm is not None:
            self._error.observe(error_mm * M_PER_MM)

    def fault(self, code: FaultCode) -> None:
        self._faults.labels(code.name).inc()

    def set_state(self, state: State) -> None:
        self._state.state(state.name)

    def calibrated(self, created_unix: float, drift_mm: float | None = None) -> None:
        self._calibrated.set(created_unix)
        if drift_mm is not None:
            self._drift.set(drift_mm * M_PER_MM)

    def drift(self, drift_mm: float) -> None:
        """The calibration drift seen at the last check at home (a cell with tool markers)."""
        self._drift.set(drift_mm * M_PER_MM)

    def plc_lost(self) -> None:
        self._plc_losses.inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)


# -- the bounded HTTP server -----------------------------------------------------------------

@dataclass
class ServerStats:
    requests: int = 0  #: requests answered (any status)
    renders: int = 0   #: times the page was rendered (at most one a RENDER_SECONDS)


class MetricsServer:
    """Serves `GET /metrics` on `[metrics]` host/port with `max_connections` threads."""

    def __init__(self, metrics: Metrics, cfg: MetricsConfig,
                 render_seconds: float = RENDER_SECONDS) -> None:
        self._metrics = metrics
        self._render_seconds = render_seconds
        self._cfg = cfg
        self._sock: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._closing = threading.Event()
        self._page = b""
        self._rendered = -render_seconds
        self._next_slot = 0.0
        self._lock = threading.Lock()
        self.stats = ServerStats()

    @property
    def port(self) -> int:
        if self._sock is None:
            raise RuntimeError("the metrics server is not started")
        return int(self._sock.getsockname()[1])

    def start(self) -> None:
        """Listen; raises ListenError naming `metrics.port`/`metrics.host` if it cannot."""
        self._sock = sock = listen(self._cfg.host, self._cfg.port, "metrics",
                                   backlog=self._cfg.max_connections)
        sock.setblocking(True)  # idle threads sleep in accept(); close() wakes them
        for i in range(self._cfg.max_connections):
            thread = threading.Thread(target=self._serve, name=f"cellctl-metrics-{i}",
                                      daemon=True)
            thread.start()
            self._threads.append(thread)

    def close(self) -> None:
        self._closing.set()
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.shutdown(socket.SHUT_RDWR)  # wakes the threads in accept()
        for thread in self._threads:
            thread.join(2 * REQUEST_TIMEOUT)
        if self._sock is not None:
            self._sock.close()

    def _pace(self) -> None:
        """Take the next of `max_requests_per_second` slots (waiting for it): beyond the
        rate, connections wait in the listen backlog and then the kernel refuses them,
        at no cost to this process."""
        with self._lock:
            now = time.monotonic()
            slot = max(now, self._next_slot)
            self._next_slot = slot + 1.0 / self._cfg.max_requests_per_second
        if slot > now:
            self._closing.wait(slot - now)

    def _serve(self) -> None:
        assert self._sock is not None
        while not self._closing.is_set():
            self._pace()
            try:
                conn, _ = self._sock.accept()
            except OSError:
                if self._closing.is_set():
                    return
                time.sleep(0.1)  # out of descriptors: do not spin
                continue
            with conn:
                try:
                    self._answer(conn)
                except OSError:
                    pass  # the client went away or was too slow
                except Exception:
                    log.exception("metrics_request_failed")

    def _answer(self, conn: socket.socket) -> None:
        conn.settimeout(REQUEST_TIMEOUT)
        request = b""
        while b"\r\n\r\n" not in request and len(request) < _MAX_REQUEST:
            chunk = conn.recv(4096)
            if not chunk:
                return
            request += chunk
        method, _, rest = request.partition(b" ")
        path = rest.split(b" ", 1)[0].split(b"?", 1)[0]
        if method != b"GET":
            status, body, kind = "405 Method Not Allowed", b"GET only\n", "text/plain"
        elif path not in (b"/metrics", b"/"):
            status, body, kind = "404 Not Found", b"see /metrics\n", "text/plain"
        else:
            status, body, kind = "200 OK", self._current_page(), CONTENT_TYPE_LATEST
        with self._lock:
            self.stats.requests += 1
        head = (f"HTTP/1.1 {status}\r\nContent-Type: {kind}\r\n"
                f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n").encode()
        conn.sendall(head + body)
        with contextlib.suppress(OSError):
            conn.shutdown(socket.SHUT_WR)

    def _current_page(self) -> bytes:
        with self._lock:
            now = time.monotonic()
            if now - self._rendered >= self._render_seconds:
                self._page = self._metrics.render()
                self._rendered = now
                self.stats.renders += 1
            return self._page
