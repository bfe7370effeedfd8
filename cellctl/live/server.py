"""The live Foxglove view: the recording's messages, served as they happen.

The caller hands over what the recorder writes, `(topic, log_time_ns, json bytes)` with
the schemas of cellctl.record.schemas, through `publish()`, which never waits: it appends
to a bounded queue (full: the oldest message is dropped and counted) that a sender
thread hands to foxglove-sdk's WebSocket server. The server is read-only (no client
publishing, services or parameters), buffers at most `client_backlog` messages per client
(a slow client loses its oldest) and sits behind a gate that caps the clients
(cellctl.live.gate). `wants(topic)` tells the caller whether anybody listens, so that
nobody pays for encoding a view nobody watches; marker frames are also capped in rate.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import foxglove
import orjson
import structlog
from foxglove.websocket import ChannelView, Client, ServerListener, WebSocketServer

from cellctl.config import LiveConfig
from cellctl.live.gate import ClientGate
from cellctl.live.listen import listen
from cellctl.record import schemas

log = structlog.get_logger()

#: the sender takes the queue at most this often, as the recorder's writer does: a burst
#: costs one wake-up of the sender, the server and the gate, not one per message (a third
#: of the CPU at 0.02 s, bench/live.py), and a view 0.1 s late is still live
_COALESCE_SECONDS = 0.1
_UNKNOWN_LOG_SECONDS = 60.0


@dataclass(frozen=True)
class LiveStats:
    """A snapshot of the live server's counters (since start)."""

    sent: int        #: messages taken by the sender (handed to the WebSocket server)
    dropped: int     #: messages lost: queue full (the oldest go first), or an unknown topic
    throttled: int   #: marker frames left out by the rate cap
    queued: int      #: messages waiting for the sender now
    clients: int     #: clients connected now
    rejected: int    #: connections refused at the client cap


class _ToStructlog(logging.Handler):
    """foxglove-sdk logs (a client's failed handshake, a reset) through stdlib logging:
    pass them on as structured events, as cellctl's own lines are, not bare text. They
    are about a viewer, never about the cell: a warning at most."""

    def emit(self, record: logging.LogRecord) -> None:
        log.log(min(record.levelno, logging.WARNING), "foxglove-sdk: " + record.getMessage(),
                logger=record.name)


def _route_sdk_logs() -> None:
    sdk = logging.getLogger("foxglove")
    if not any(isinstance(h, _ToStructlog) for h in sdk.handlers):
        sdk.addHandler(_ToStructlog(logging.WARNING))
        sdk.propagate = False


class _Subscriptions(ServerListener):
    """Which clients subscribe to which topic: the SDK's listener callbacks keep it."""

    def __init__(self, on_subscribe: Callable[[str], None]) -> None:
        self._by_topic: dict[str, set[int]] = {}
        self._lock = threading.Lock()
        self._on_subscribe = on_subscribe

    def __contains__(self, topic: str) -> bool:
        return topic in self._by_topic  # a dict lookup: no lock needed to read

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self._by_topic.setdefault(channel.topic, set()).add(client.id)
        self._on_subscribe(channel.topic)

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            clients = self._by_topic.get(channel.topic, set())
            clients.discard(client.id)
            if not clients:
                self._by_topic.pop(channel.topic, None)


Message = tuple[str, int, bytes]

#: topics whose last message a new subscriber gets at once: the state, the last fault,
#: cycle, solution and calibration event, so that the panels are not empty until the next
LATCHED_TOPICS = frozenset({schemas.TRANSITION, schemas.FAULT, schemas.CYCLE,
                            schemas.SOLUTION, schemas.CALIBRATION})


def _latch_key(topic: str, data: bytes) -> tuple[str, ...] | None:
    """What a message replaces among the latched ones, None if it is not kept.

    /tf: the frames it sets (the calibration's `home` and a solution's `valve`,
    `tool_target`, `plate_target` come in different messages and are both kept; a /tf
    message is rare, a few per cycle, so decoding it costs nothing that matters).
    """
    if topic in LATCHED_TOPICS:
        return ()
    if topic == schemas.TF:
        try:
            transforms = orjson.loads(data)["transforms"]
            return tuple(sorted(str(t["child_frame_id"]) for t in transforms))
        except (orjson.JSONDecodeError, KeyError, TypeError):
            return None
    return None


class LiveServer:
    """Serves cell topics to Foxglove over WebSocket; `publish()` and `wants()` from any thread."""

    def __init__(self, cfg: LiveConfig, topics: Iterable[schemas.Topic] = schemas.TOPICS,
                 name: str = "cellctl") -> None:
        self._cfg = cfg
        self._topics = {t.name: t for t in topics}
        self._name = name
        self._queue: deque[Message] = deque(maxlen=cfg.queue_size)
        #: the last message of each latched kind, sent again to a client that subscribes
        #: later (as ROS latches a topic): see `_latch_key`
        self._latched: dict[tuple[str, tuple[str, ...]], Message] = {}
        self._rate_ns = {schemas.MARKERS: int(1e9 / cfg.markers_hz)}
        self._last_ns: dict[str, int] = {}
        self._subs = _Subscriptions(self._resend_latched)
        self._wake = threading.Event()
        self._lock = threading.Lock()
        self._dropped = 0
        self._throttled = 0
        self._sent = 0
        self._unknown_logged = -_UNKNOWN_LOG_SECONDS
        self._running = False
        self._thread: threading.Thread | None = None
        self._server: WebSocketServer | None = None
        self._gate: ClientGate | None = None
        self._channels: dict[str, foxglove.Channel] = {}
        self._context: foxglove.Context | None = None

    # -- life cycle ------------------------------------------------------------------------

    def start(self) -> None:
        """Listen on `live.host`/`live.port`; raises ListenError (naming the key) if it cannot."""
        listener = listen(self._cfg.host, self._cfg.port, "live", backlog=self._cfg.max_clients)
        _route_sdk_logs()
        try:
            # our channels reach this server only; the context lives as long as they do
            self._context = context = foxglove.Context()
            self._channels = {
                topic.name: foxglove.Channel(
                    topic.name, message_encoding=schemas.MESSAGE_ENCODING, context=context,
                    schema=foxglove.Schema(name=topic.schema_name,
                                           encoding=schemas.SCHEMA_ENCODING,
                                           data=topic.schema_bytes()))
                for topic in self._topics.values()
            }
            # read-only: no capabilities (no client publish, services, parameters)
            self._server = foxglove.start_server(
                name=self._name, host="127.0.0.1", port=0, capabilities=[],
                server_listener=self._subs, context=context,
                message_backlog_size=self._cfg.client_backlog)
            self._gate = ClientGate(listener, self._server.port, self._cfg.max_clients)
            self._gate.start()
        except BaseException:
            listener.close()
            if self._server is not None:
                self._server.stop()
            raise
        self._running = True
        self._thread = threading.Thread(target=self._run, name="cellctl-live", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop serving; what is still queued is dropped (a live view has no backlog to keep)."""
        self._running = False
        self._wake.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if self._gate is not None:
            self._gate.close()
        if self._server is not None:
            self._server.stop()
        for channel in self._channels.values():
            with contextlib.suppress(Exception):
                channel.close()

    @property
    def port(self) -> int:
        """The port clients connect to (`live.port`, or the one picked for port 0)."""
        if self._gate is None:
            raise RuntimeError("the live server is not started")
        return self._gate.port

    @property
    def stats(self) -> LiveStats:
        gate = self._gate.stats if self._gate is not None else None
        with self._lock:
            return LiveStats(sent=self._sent, dropped=self._dropped, throttled=self._throttled,
                             queued=len(self._queue),
                             clients=gate.clients if gate else 0,
                             rejected=gate.rejected if gate else 0)

    # -- the caller's side (any thread, never blocks) --------------------------------------

    def wants(self, topic: str) -> bool:
        """True when a client subscribes to `topic` and its rate cap lets a message through
        now: the caller may skip building a message when this is False."""
        if topic not in self._subs:
            return False
        period = self._rate_ns.get(topic)
        return period is None or time.monotonic_ns() - self._last_ns.get(topic, 0) >= period

    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """Queue one message (JSON bytes of `topic`'s schema); returns at once.

        Nobody subscribed to `topic`: nothing is queued (a latched kind is still kept
        for a client that subscribes later).
        """
        if topic not in self._topics:
            self._unknown(topic)
            return
        message = (topic, log_time_ns, data)
        key = _latch_key(topic, data)
        if key is not None:
            self._latched[(topic, key)] = message
        if not self._running or topic not in self._subs:
            return
        period = self._rate_ns.get(topic)
        if period is not None:
            now = time.monotonic_ns()
            if now - self._last_ns.get(topic, 0) < period:
                with self._lock:
                    self._throttled += 1
                return
            self._last_ns[topic] = now
        self._enqueue(message)

    def _enqueue(self, message: Message) -> None:
        with self._lock:  # the sender takes the queue under it too: the count is exact
            if len(self._queue) == self._queue.maxlen:  # the deque drops the oldest itself
                self._dropped += 1
            self._queue.append(message)
        self._wake.set()

    def _unknown(self, topic: str) -> None:
        with self._lock:
            self._dropped += 1
            now = time.monotonic()
            due = now - self._unknown_logged >= _UNKNOWN_LOG_SECONDS
            if due:
                self._unknown_logged = now
        if due:
            log.error("live_unknown_topic_dropped", topic=topic)

    def _resend_latched(self, topic: str) -> None:
        for (latched_topic, _), message in list(self._latched.items()):
            if latched_topic == topic:
                self._enqueue(message)

    # -- the sender thread -----------------------------------------------------------------

    def _run(self) -> None:
        while self._running:
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                batch = list(self._queue)
                self._queue.clear()
            for topic, t_ns, data in batch:
                if not self._running:
                    return
                try:
                    self._channels[topic].log(data, log_time=t_ns)
                except Exception:  # the view is not worth a dead sender
                    log.exception("live_send_failed", topic=topic)
                with self._lock:
                    self._sent += 1
            time.sleep(_COALESCE_SECONDS)
