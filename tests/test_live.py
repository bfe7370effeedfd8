"""The live Foxglove server, seen by real WebSocket clients speaking the Foxglove protocol
over loopback (websockets' client; raw sockets for a client that never reads)."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import orjson
import pytest
import structlog
import structlog.testing
from websockets.sync.client import ClientConnection, connect

from cellctl.config import LiveConfig
from cellctl.live import ListenError, LiveServer, gate, layout
from cellctl.record import foxglove, schemas
from cellctl.record.payloads import encode
from cellctl.transform import Transform

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # binary opcode of a message on a subscription


def _until(done: Callable[[], bool], timeout: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


class FoxgloveClient:
    """The client side of the protocol: channels from `advertise`, subscribe, decode data."""

    def __init__(self, port: int) -> None:
        self._stack = contextlib.ExitStack()
        self.ws: ClientConnection = self._stack.enter_context(connect(
            f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
            max_queue=None, close_timeout=1))  # a test reads what it needs, not everything
        self.server_info = self._json("serverInfo")
        self.channels: dict[str, dict[str, Any]] = {}
        while len(self.channels) < len(schemas.TOPICS):
            for channel in self._json("advertise")["channels"]:
                self.channels[channel["topic"]] = channel
        self.subscriptions: dict[int, str] = {}

    def _json(self, op: str) -> dict[str, Any]:
        while True:
            frame = self.ws.recv(timeout=5)
            if isinstance(frame, str) and json.loads(frame)["op"] == op:
                return json.loads(frame)  # type: ignore[no-any-return]

    def subscribe(self, *topics: str) -> None:
        subs = []
        for topic in topics:
            sub_id = len(self.subscriptions) + 1
            self.subscriptions[sub_id] = topic
            subs.append({"id": sub_id, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def messages(self, timeout: float = 5.0) -> Iterator[tuple[str, int, dict[str, Any]]]:
        """(topic, log time ns, decoded JSON) of each message that arrives."""
        deadline = time.monotonic() + timeout
        while True:
            frame = self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                sub_id, t_ns = struct.unpack_from("<IQ", frame, 1)
                yield self.subscriptions[sub_id], t_ns, json.loads(frame[13:])

    def close(self) -> None:
        self._stack.close()


@pytest.fixture
def server() -> Iterator[LiveServer]:
    live = LiveServer(LiveConfig(port=0, max_clients=3, markers_hz=10.0))
    live.start()
    yield live
    live.close()


@pytest.fixture
def client(server: LiveServer) -> Iterator[FoxgloveClient]:
    c = FoxgloveClient(server.port)
    yield c
    c.close()


def test_read_only_and_every_recorded_topic_advertised_with_its_schema(
        client: FoxgloveClient) -> None:
    assert client.server_info["capabilities"] == []  # no client publish, services, parameters
    for topic in schemas.TOPICS:
        channel = client.channels[topic.name]
        assert channel["encoding"] == "json"
        assert channel["schemaName"] == topic.schema_name
        assert channel["schemaEncoding"] == "jsonschema"
        assert json.loads(channel["schema"]) == topic.schema


def test_a_transform_and_a_log_line_reach_a_subscribed_client(
        server: LiveServer, client: FoxgloveClient) -> None:
    assert not server.wants(schemas.TF)
    client.subscribe(schemas.TF, schemas.LOG)
    _until(lambda: server.wants(schemas.TF) and server.wants(schemas.LOG), what="subscriptions")
    t_ns = 1_700_000_000_123_456_789
    home = Transform.from_oat(100.0, -20.0, 1500.0, 10.0, 170.0, 0.0)
    server.publish(schemas.TF, t_ns, encode(foxglove.frame_transforms(
        t_ns, [(foxglove.CAMERA, foxglove.HOME, home)])))
    server.publish(schemas.LOG, t_ns + 1, encode(foxglove.log_message(
        t_ns + 1, "warning", "cycle_started cycle_id=\"c-7\"")))
    got = {}
    for topic, log_ns, msg in client.messages():
        got[topic] = (log_ns, msg)
        if len(got) == 2:
            break
    tf_ns, tf = got[schemas.TF]
    assert tf_ns == t_ns
    (frame,) = tf["transforms"]
    assert (frame["parent_frame_id"], frame["child_frame_id"]) == ("camera", "home")
    assert frame["translation"] == pytest.approx({"x": 0.1, "y": -0.02, "z": 1.5})
    assert frame["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}
    log_ns, line = got[schemas.LOG]
    assert log_ns == t_ns + 1
    assert line["level"] == schemas.LOG_LEVELS.index("WARNING")
    assert line["message"] == "cycle_started cycle_id=\"c-7\""


def test_nothing_is_queued_for_a_topic_nobody_subscribes_to(
        server: LiveServer, client: FoxgloveClient) -> None:
    server.publish(schemas.MOCAP, 1, b"{}")
    assert server.stats.queued == 0 and server.stats.sent == 0


def test_a_late_subscriber_gets_the_calibration_the_solution_and_the_state(
        server: LiveServer) -> None:
    home = Transform.from_oat(1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
    valve = Transform.from_oat(500.0, 0.0, 0.0, 90.0, 0.0, 0.0)
    server.publish(schemas.TF, 1, encode(foxglove.frame_transforms(
        1, [(foxglove.CAMERA, foxglove.HOME, home)])))
    for t_ns in (2, 3):  # the second solution replaces the first, not the calibration
        server.publish(schemas.TF, t_ns, encode(foxglove.frame_transforms(
            t_ns, [(foxglove.CAMERA, foxglove.VALVE, valve),
                   (foxglove.VALVE, foxglove.PLATE_TARGET, valve)])))
    for dest in ("Measuring", "Moving"):
        server.publish(schemas.TRANSITION, 4, encode(
            {"cycle_id": "c-1", "source": "Idle", "dest": dest, "trigger": "start"}))
    server.publish(schemas.LOG, 5, encode(foxglove.log_message(5, "info", "not latched")))
    late = FoxgloveClient(server.port)
    try:
        late.subscribe(schemas.TF, schemas.TRANSITION, schemas.LOG)
        got: list[tuple[str, int, dict[str, Any]]] = []
        for message in late.messages():
            got.append(message)
            if len(got) == 3:
                break
        tf = sorted((t_ns, [f["child_frame_id"] for f in msg["transforms"]])
                    for topic, t_ns, msg in got if topic == schemas.TF)
        assert tf == [(1, ["home"]), (3, ["valve", "plate_target"])]
        (state,) = [msg["dest"] for topic, _, msg in got if topic == schemas.TRANSITION]
        assert state == "Moving"
    finally:
        late.close()


def test_marker_frames_only_while_subscribed_and_at_most_at_the_capped_rate(
        server: LiveServer, client: FoxgloveClient) -> None:
    assert not server.wants(schemas.MARKERS)
    client.subscribe(schemas.MARKERS)
    _until(lambda: server.wants(schemas.MARKERS), what="the /markers subscription")
    update = encode(foxglove.scene_update(1, "measure", [[1.0, 2.0, 3.0]], "measure"))
    server.publish(schemas.MARKERS, 1, update)
    assert not server.wants(schemas.MARKERS)  # 10 Hz: the next one is 100 ms away
    for _ in range(20):
        server.publish(schemas.MARKERS, 2, update)
    assert server.stats.throttled == 20
    topic, _, msg = next(client.messages())
    assert topic == schemas.MARKERS
    assert msg["entities"][0]["spheres"][0]["pose"]["position"]["x"] == pytest.approx(0.001)
    _until(lambda: server.wants(schemas.MARKERS), timeout=1.0, what="the rate cap to pass")


def test_a_full_queue_drops_the_oldest_and_counts_them() -> None:
    live = LiveServer(LiveConfig(port=0, queue_size=16))
    live.start()
    c = FoxgloveClient(live.port)
    try:
        c.subscribe(schemas.LOG)
        _until(lambda: live.wants(schemas.LOG), what="the /log subscription")
        n = 20_000
        for i in range(n):
            live.publish(schemas.LOG, i, b'{"message":"x"}')
        _until(lambda: live.stats.sent + live.stats.dropped == n, what="the queue to drain")
        stats = live.stats
        assert stats.dropped > 0
        assert stats.sent + stats.dropped == n
    finally:
        c.close()
        live.close()


def _stuck_client(port: int, channel_ids: list[int]) -> socket.socket:
    """A raw socket that does the WebSocket handshake, subscribes, and never reads again."""
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                  f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
                  ).encode())
    response = b""
    while b"\r\n\r\n" not in response:
        response += sock.recv(1)
    assert response.startswith(b"HTTP/1.1 101"), response
    subs = [{"id": i + 1, "channelId": c} for i, c in enumerate(channel_ids)]
    payload = json.dumps({"op": "subscribe", "subscriptions": subs}).encode()
    mask = os.urandom(4)
    header = bytes([0x81, 0x80 | 126]) + struct.pack(">H", len(payload))
    sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
    return sock


def test_a_client_that_never_reads_blocks_neither_publish_nor_other_clients(
        server: LiveServer, client: FoxgloveClient) -> None:
    stuck = _stuck_client(server.port, [client.channels[t.name]["id"] for t in schemas.TOPICS])
    try:
        _until(lambda: server.wants(schemas.LOG), what="the stuck client's subscription")
        client.subscribe(schemas.CYCLE)
        _until(lambda: server.wants(schemas.CYCLE), what="the reading client's subscription")
        line = orjson.dumps({"message": "x" * 4000})
        n = 3000  # 12 MB: far beyond the socket buffers, the gate's and the server's backlog
        def publisher() -> None:
            for i in range(n):
                server.publish(schemas.LOG, i, line)
                if i % 100 == 0:
                    time.sleep(0.001)  # a paced publisher, as the recorder's writer is

        thread = threading.Thread(target=publisher, daemon=True)
        thread.start()
        thread.join(timeout=60)  # a hang detector, not a speed target
        assert not thread.is_alive(), "publish() waited for the client that never reads"
        _until(lambda: server.stats.sent + server.stats.dropped == n,
               what="the sender to keep up")
        done = threading.Event()
        server.publish(schemas.CYCLE, n, encode({"cycle_id": "last", "result": "ok"}))
        for topic, _, msg in client.messages():
            if topic == schemas.CYCLE and msg["cycle_id"] == "last":
                done.set()
                break
        assert done.is_set()
        assert server.stats.clients == 2
    finally:
        stuck.close()
    _until(lambda: server.stats.clients == 1, what="the stuck client to be let go")


def test_connections_beyond_the_cap_are_refused_with_503() -> None:
    live = LiveServer(LiveConfig(port=0, max_clients=1))
    live.start()
    first = FoxgloveClient(live.port)
    try:
        with pytest.raises(Exception, match="503"):
            FoxgloveClient(live.port)
        assert live.stats.rejected == 1
        assert live.stats.clients == 1
    finally:
        first.close()
    _until(lambda: live.stats.clients == 0, what="the first client to leave")
    again = FoxgloveClient(live.port)  # a place came free
    again.close()
    live.close()


def test_a_port_in_use_is_an_error_naming_the_key() -> None:
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = taken.getsockname()[1]
    try:
        with pytest.raises(ListenError, match=rf"live\.port {port}: already in use"):
            LiveServer(LiveConfig(port=port)).start()
    finally:
        taken.close()


def test_publish_on_an_unknown_topic_is_dropped_not_raised(server: LiveServer) -> None:
    server.publish("/no/such/topic", 1, b"{}")
    assert server.stats.dropped == 1


def test_the_shipped_layout_is_the_generated_one_and_names_recorded_topics() -> None:
    shipped = Path(__file__).resolve().parent.parent / "docs" / "foxglove" / "cellctl.json"
    assert shipped.read_text(encoding="utf-8") == layout.layout_json(), (
        "regenerate: python -m cellctl.live.layout > docs/foxglove/cellctl.json")
    for path in layout.PATHS:
        assert path.split(".", 1)[0] in schemas.TOPIC_BY_NAME, path
    text = shipped.read_text(encoding="utf-8")
    for topic in (schemas.MARKERS, schemas.LOG, schemas.FAULT):
        assert f'"{topic}"' in text


def test_the_sdk_reports_a_bad_client_as_a_structured_warning(server: LiveServer) -> None:
    with structlog.testing.capture_logs() as logs:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as sock:
            sock.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")  # no WebSocket upgrade
            sock.recv(1024)
        _until(lambda: any("handshake" in e["event"] for e in logs), what="the SDK's line")
    (line,) = [e for e in logs if "handshake" in e["event"]]
    assert line["log_level"] == "warning"
    assert line["logger"].startswith("foxglove")


def test_connections_that_never_handshake_do_not_keep_the_places(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(gate, "HANDSHAKE_SECONDS", 0.2)
    live = LiveServer(LiveConfig(port=0, max_clients=2))
    live.start()
    idle = [socket.create_connection(("127.0.0.1", live.port)) for _ in range(2)]
    try:
        _until(lambda: live.stats.clients == 2, what="the idle connections")
        _until(lambda: live.stats.clients == 0, what="the idle connections to be dropped")
        viewer = FoxgloveClient(live.port)  # a place is free again
        time.sleep(0.4)  # past the handshake deadline: a real client is not dropped
        assert live.stats.clients == 1
        viewer.close()
    finally:
        for sock in idle:
            sock.close()
        live.close()


def _open_sockets() -> int:
    return sum(os.readlink(f"/proc/self/fd/{fd}").startswith("socket:")
               for fd in os.listdir("/proc/self/fd") if os.path.exists(f"/proc/self/fd/{fd}"))


def test_close_lets_go_of_every_socket_even_a_stuck_clients() -> None:
    warm = LiveServer(LiveConfig(port=0))  # the SDK keeps a few sockets process-wide
    warm.start()
    warm.close()
    before = _open_sockets()
    live = LiveServer(LiveConfig(port=0))
    live.start()
    viewer = FoxgloveClient(live.port)
    stuck = _stuck_client(live.port, [viewer.channels[schemas.LOG]["id"]])
    _until(lambda: live.wants(schemas.LOG), what="the stuck client's subscription")
    for i in range(2000):  # enough to park the stuck client's server side in the gate
        live.publish(schemas.LOG, i, b'{"message":"' + b"x" * 4000 + b'"}')
    _until(lambda: live.stats.sent == 2000, what="the sender")
    viewer.close()
    live.close()
    stuck.close()
    _until(lambda: _open_sockets() <= before, what="every socket to be closed")
