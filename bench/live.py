"""Bench: the monitoring endpoints against the control path.

1. Scrape flood: a PlcClient polls a real PlcSim (Modbus TCP loopback, 20 ms poll, both in
   this process as in bench/io.py) while the metrics endpoint (watching that PLC driver)
   is flooded from another process: FLOOD_THREADS connections back to back, at most
   FLOOD_REQUESTS requests or PHASE_SECONDS, loopback only. Printed per phase (quiet, flood,
   flood with the render cache off): requests/s served, PLC poll round trip, pc_heartbeat
   slots missed (polls longer than the period), the longest pc_heartbeat gap the PLC saw
   (sampled every 2 ms in the sim) and PlcLost events. Target: no missed heartbeat.
2. Live view publish cost: ns per `publish()` with no client, with a client subscribed to
   everything, and with a client that never reads.
3. Live view CPU: this process's share of a core while a cell-like stream (100 Hz marker
   frames, scene updates at live.markers_hz, log lines) is encoded and published, with no
   client and with a viewer in another process subscribed to everything.

Run: `python bench/live.py` (about a minute).
"""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import orjson
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from websockets.typing import Subprotocol

from cellctl.config import LiveConfig, MetricsConfig, PlcConfig
from cellctl.io.plc_modbus import PlcClient, PlcLost, PlcRestored
from cellctl.live import LiveServer
from cellctl.logs import configure_logging
from cellctl.metrics import Metrics, MetricsServer, Sources, plc_figures
from cellctl.record import foxglove, schemas
from cellctl.record.payloads import encode
from cellctl.sim.plc import PlcSim

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import live_helpers

SUBPROTOCOL = Subprotocol("foxglove.sdk.v1")
PHASE_SECONDS = 10.0
FLOOD_THREADS = 8
FLOOD_REQUESTS = 20_000

#: the flood, run in another process so that its own CPU is not the controller's
FLOOD = """
import socket, sys, threading, time
port, threads, limit, seconds = map(float, sys.argv[1:])
end = time.monotonic() + seconds
done = [0, 0]
lock = threading.Lock()
def run():
    while time.monotonic() < end:
        with lock:
            if done[0] + done[1] >= limit:
                return
        try:
            with socket.create_connection(("127.0.0.1", int(port)), timeout=2) as s:
                s.sendall(b"GET /metrics HTTP/1.1\\r\\nHost: cell\\r\\n\\r\\n")
                while s.recv(65536):
                    pass
            ok = 0
        except OSError:
            ok = 1
        with lock:
            done[ok] += 1
workers = [threading.Thread(target=run) for _ in range(int(threads))]
for w in workers: w.start()
for w in workers: w.join()
print(done[0], done[1])
"""


def _ms(samples: Sequence[float]) -> str:
    if not samples:
        return "no samples"
    median, p99 = np.percentile(np.asarray(samples) * 1000.0, [50, 99])
    return f"median {median:5.2f} ms  p99 {p99:5.2f} ms  max {max(samples) * 1000:6.2f} ms"


class HeartbeatWatch:
    """What the PLC sees: when the pc_heartbeat register changes (sampled every 2 ms)."""

    def __init__(self, sim: PlcSim) -> None:
        self.sim = sim
        self.gaps: list[float] = []
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        last_value, last_change = self.sim.pc_heartbeat, time.monotonic()
        while True:
            await asyncio.sleep(0.002)
            value = self.sim.pc_heartbeat
            if value != last_value:
                now = time.monotonic()
                self.gaps.append(now - last_change)
                last_value, last_change = value, now

    def start(self) -> None:
        self.gaps.clear()
        self._task = asyncio.create_task(self._run())

    async def stop(self) -> None:
        assert self._task is not None
        self._task.cancel()
        await asyncio.gather(self._task, return_exceptions=True)


async def _phase(label: str, plc: PlcClient, sim: PlcSim, server: MetricsServer | None) -> None:
    plc.round_trips.clear()
    watch = HeartbeatWatch(sim)
    watch.start()
    lost = 0
    requests_before = server.stats.requests if server else 0
    cpu0, t0 = time.process_time(), time.monotonic()
    flood = None
    if server is not None:
        flood = await asyncio.create_subprocess_exec(
            sys.executable, "-c", FLOOD, str(server.port), str(FLOOD_THREADS),
            str(FLOOD_REQUESTS), str(PHASE_SECONDS), stdout=subprocess.PIPE)
    end = t0 + PHASE_SECONDS
    while time.monotonic() < end:
        try:
            event = await asyncio.wait_for(plc.next_event(), max(0.01, end - time.monotonic()))
        except TimeoutError:
            break
        lost += isinstance(event, PlcLost)
    refused = 0
    if flood is not None:
        out, _ = await flood.communicate()
        refused = int(out.split()[1])
    wall = time.monotonic() - t0
    cpu = time.process_time() - cpu0
    await watch.stop()
    trips = list(plc.round_trips)
    period = plc.cfg.poll_period
    missed = sum(1 for t in trips if t > period)
    served = (server.stats.requests - requests_before) if server else 0
    print(f"{label}")
    if server is not None:
        print(f"  scrapes served {served / wall:6.0f}/s ({served} in {wall:.1f} s, "
              f"{refused} refused or failed), pages rendered {server.stats.renders}")
    print(f"  PLC poll round trip      : {_ms(trips)} (n={len(trips)})")
    print(f"  pc_heartbeat slots missed: {missed}   (polls > {period * 1000:.0f} ms)")
    print(f"  pc_heartbeat gap at PLC  : max {max(watch.gaps, default=0) * 1000:.1f} ms, "
          f"{sum(1 for g in watch.gaps if g > 2 * period)} gaps > 2 polls;  PlcLost: {lost}")
    print(f"  process CPU              : {100 * cpu / wall:.1f} % of a core "
          "(controller + simulated PLC)")


async def bench_flood() -> None:
    sim = PlcSim()
    sim.set_safety(True, True, True)
    await sim.start()
    plc = PlcClient(PlcConfig(port=sim.port))
    await plc.start()
    while not isinstance(await asyncio.wait_for(plc.next_event(), 5), PlcRestored):
        pass
    metrics = Metrics()
    metrics.watch(Sources(plc=lambda: plc_figures(plc)))
    try:
        await _phase("quiet (no scrapes)", plc, sim, None)
        default = MetricsConfig(port=0)
        unpaced = MetricsConfig(port=0, max_requests_per_second=1000)
        for label, cfg, render_seconds in (
                ("scrape flood, defaults", default, 1.0),
                ("scrape flood, no request pacing", unpaced, 1.0),
                ("scrape flood, no request pacing, render cache off", unpaced, 0.0)):
            server = MetricsServer(metrics, cfg, render_seconds=render_seconds)
            server.start()
            try:
                await _phase(f"{label} ({FLOOD_THREADS} flooding connections back to back; "
                             f"max_connections {cfg.max_connections}, max_requests_per_second "
                             f"{cfg.max_requests_per_second:g})", plc, sim, server)
            finally:
                server.close()
    finally:
        await plc.close()
        await sim.stop()


def _channel_ids(port: int) -> list[int]:
    """The ids of every advertised channel (the same for every client)."""
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:
        ids: list[int] = []
        while len(ids) < len(schemas.TOPICS):
            msg = orjson.loads(ws.recv(timeout=5))
            if msg["op"] == "advertise":
                ids += [c["id"] for c in msg["channels"]]
        return ids


def _subscribe_all(ids: list[int]) -> bytes:
    return orjson.dumps({"op": "subscribe",
                         "subscriptions": [{"id": i + 1, "channelId": c}
                                           for i, c in enumerate(ids)]})


def stuck_client(port: int) -> socket.socket:
    """Handshake, subscribe to every channel, never read again (tests/live_helpers.py's)."""
    return live_helpers.stuck_client(port, _channel_ids(port))


def _viewer(port: int, stop: threading.Event) -> threading.Thread:
    """A client that subscribes to every channel and reads everything."""
    ids = _channel_ids(port)

    def run() -> None:
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                     max_queue=None) as ws:
            ws.send(_subscribe_all(ids).decode())
            while not stop.is_set():
                try:
                    ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                except ConnectionClosed:  # the server closed at the end of the bench
                    return

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def bench_publish() -> None:
    frame = {"cycle_id": "c-1", "window": "measure", "frame": 1, "t_source": 0.0,
             "t_receive": 0.0, "markers": np.random.default_rng(0).normal(size=(7, 3)) * 100}
    frame_bytes = encode(frame)
    n = 20_000
    print(f"\nlive view: publish() of a {len(frame_bytes)} B marker frame (n={n}, a burst of "
          "tens of thousands a second: beyond live.queue_size per 0.1 s round the oldest "
          "are dropped, by design)")
    for label in ("no client", "one client subscribed to everything", "one client never reads"):
        live = LiveServer(LiveConfig(port=0))
        live.start()
        stop = threading.Event()
        stuck = None
        if label.startswith("one client sub"):
            _viewer(live.port, stop)
        elif label.startswith("one client never"):
            stuck = stuck_client(live.port)
        deadline = time.monotonic() + 5
        while label != "no client" and not live.wants(schemas.MOCAP):
            if time.monotonic() > deadline:
                raise SystemExit("bench: the client did not subscribe")
            time.sleep(0.01)
        costs = []
        for i in range(n):
            t0 = time.perf_counter_ns()
            live.publish(schemas.MOCAP, i, frame_bytes)
            costs.append(time.perf_counter_ns() - t0)
            if i % 50 == 0:
                time.sleep(0.0005)  # let the sender run, as a cell's pace would
        median, p99 = np.percentile(costs, [50, 99])
        time.sleep(0.2)
        s = live.stats
        print(f"  {label:36s}: median {median:6.0f} ns  p99 {p99:7.0f} ns  max "
              f"{max(costs) / 1000:7.1f} us;  sent {s.sent}, dropped {s.dropped}")
        stop.set()
        if stuck is not None:
            stuck.close()
        live.close()


#: a viewer in another process, so that its CPU is not counted as the controller's
VIEWER = """
import json, sys, time
from websockets.sync.client import connect
port, seconds, topics = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_queue=None) as ws:
    ids = []
    while len(ids) < topics:
        msg = json.loads(ws.recv(timeout=5))
        if msg["op"] == "advertise":
            ids += [c["id"] for c in msg["channels"]]
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": i + 1, "channelId": c} for i, c in enumerate(ids)]}))
    end, got = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        try:
            ws.recv(timeout=0.2)
            got += 1
        except TimeoutError:
            pass
print(got)
"""


def bench_stream() -> None:
    """Process CPU while a cell-like stream is published for 5 s, without and with a
    viewer (in another process) subscribed to everything: the difference is the view's."""
    rng = np.random.default_rng(0)
    line = encode(foxglove.log_message(0, "info", "cycle_started cycle_id=c-1 valve_code=3"))
    seconds = 5.0
    print("\nlive view: a cell-like stream for 5 s (100 marker frames/s of 7 markers, scene "
          "updates at live.markers_hz, 10 log lines/s)")
    for with_viewer in (False, True):
        live = LiveServer(LiveConfig(port=0))
        live.start()
        viewer = None
        if with_viewer:
            viewer = subprocess.Popen(
                [sys.executable, "-c", VIEWER, str(live.port), str(seconds + 1.0),
                 str(len(schemas.TOPICS))], stdout=subprocess.PIPE)
            deadline = time.monotonic() + 10
            while not live.wants(schemas.MOCAP):
                if time.monotonic() > deadline:
                    raise SystemExit("bench: the viewer did not subscribe")
                time.sleep(0.01)
        cpu0, t0 = time.process_time(), time.monotonic()
        i = 0
        while time.monotonic() - t0 < seconds:
            i += 1
            markers = rng.normal(size=(7, 3)) * 100
            live.publish(schemas.MOCAP, i, encode({
                "cycle_id": "c-1", "window": "measure", "frame": i, "t_source": 0.0,
                "t_receive": 0.0, "markers": markers}))
            if live.wants(schemas.MARKERS):
                live.publish(schemas.MARKERS, i, encode(foxglove.scene_update(
                    i, "measure", markers.tolist(), "measure")))
            if i % 10 == 0:
                live.publish(schemas.LOG, i, line)
            time.sleep(0.01)
        share = 100 * (time.process_time() - cpu0) / (time.monotonic() - t0)
        received = ""
        if viewer is not None:
            out, _ = viewer.communicate(timeout=30)
            received = f", the viewer received {int(out)} messages"
        label = "one viewer subscribed to everything" if with_viewer else "no client"
        print(f"  {label:36s}: {share:4.1f} % of a core for this process (the encoding "
              f"above included){received}; sent {live.stats.sent}, dropped "
              f"{live.stats.dropped}")
        live.close()


if __name__ == "__main__":
    configure_logging("error")
    asyncio.run(bench_flood())
    bench_publish()
    bench_stream()
