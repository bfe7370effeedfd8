"""The live view's front door: caps the clients and relays each to the Foxglove server.

foxglove-sdk's server has no cap on clients and no connect hook, so it listens on an
ephemeral loopback port and this gate owns the configured one: it accepts up to
`max_clients` connections and relays their bytes both ways, one thread and a selector
for all of them. A connection beyond the cap gets an HTTP 503 and is closed before the
WebSocket handshake. Buffers are bounded each way: a client that stops reading stops the
gate reading from the server for it, so the server's own per-client backlog drops that
client's oldest messages, and nobody else waits.
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field

import structlog

log = structlog.get_logger()

#: bytes held per direction of a connection before the gate stops reading its source
BUFFER_BYTES = 256 * 1024
_CHUNK = 64 * 1024
#: a refused connection is read (and its request discarded) for this long at most,
#: and this many at once: a flood of connections costs no more
_REFUSED_LINGER = 5.0
_MAX_REFUSED = 16
_REFUSED = "refused"
#: how often deadlines are looked at while any is pending
_EXPIRY_TICK = 0.25
#: a connection whose WebSocket handshake is not done (no byte from the server) within
#: this long is dropped, so idle connections cannot hold the places of `max_clients`
HANDSHAKE_SECONDS = 5.0
_REFUSAL = (b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\n"
            b"Connection: close\r\nContent-Length: 22\r\n\r\ntoo many live clients\n")


@dataclass(eq=False)  # hashed by identity: a key of the handshake deadlines
class _Side:
    sock: socket.socket
    #: bytes read from the other side, waiting to be written to this one
    pending: bytearray = field(default_factory=bytearray)
    peer: _Side | None = None
    #: the selector events registered (0: parked, neither to read nor to write)
    events: int = 0
    closed: bool = False


@dataclass
class GateStats:
    clients: int = 0    #: connections relayed now
    accepted: int = 0   #: connections relayed since start
    rejected: int = 0   #: connections refused: the cap was reached


class ClientGate:
    """Relays up to `max_clients` connections from `listener` to `upstream_port` on loopback."""

    def __init__(self, listener: socket.socket, upstream_port: int, max_clients: int) -> None:
        self._listener = listener
        self._upstream = ("127.0.0.1", upstream_port)
        self._max_clients = max_clients
        self._selector = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._closing = False
        self._thread: threading.Thread | None = None
        #: refused connections being read to their end, with the time they are closed anyway
        self._refused: dict[socket.socket, float] = {}
        #: refused connections whose request has not been read whole yet: what came so far
        self._unanswered: dict[socket.socket, bytearray] = {}
        #: client sides whose server has not answered yet, with their handshake deadline
        self._handshakes: dict[_Side, float] = {}
        #: the client side of every connection relayed now (a parked socket is in no
        #: selector map, so close() finds it here)
        self._clients: set[_Side] = set()
        self.stats = GateStats()

    @property
    def port(self) -> int:
        return int(self._listener.getsockname()[1])

    def start(self) -> None:
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._thread = threading.Thread(target=self._run, name="cellctl-live-gate", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 2.0) -> None:
        """Stop accepting, drop every connection, close the listener."""
        self._closing = True
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        if self._thread is not None:
            self._thread.join(timeout)
        for side in list(self._clients):
            self._drop(side)
        for key in list(self._selector.get_map().values()):
            with contextlib.suppress(OSError):
                key.fileobj.close()  # type: ignore[union-attr]
        self._selector.close()
        self._wake_w.close()

    # -- the relay thread --------------------------------------------------------------------

    def _run(self) -> None:
        while not self._closing:
            waiting = self._refused or self._handshakes
            for key, events in self._selector.select(_EXPIRY_TICK if waiting else None):
                if self._closing:
                    return
                try:
                    if key.fileobj is self._listener:
                        self._accept()
                    elif key.data is _REFUSED:
                        self._drain_refused(key.fileobj)  # type: ignore[arg-type]
                    elif isinstance(key.data, _Side):
                        self._service(key.data, events)
                except Exception:  # the gate outlives any one connection's surprise
                    log.exception("live_gate_step_failed")
                    if isinstance(key.data, _Side):
                        self._drop(key.data)
            self._expire()

    def _accept(self) -> None:
        try:
            client, address = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as err:  # out of file descriptors: try again at the next connection
            log.warning("live_accept_failed", error=str(err))
            return
        client.setblocking(False)
        if self.stats.clients >= self._max_clients:
            self.stats.rejected += 1
            self._refuse(client)
            log.warning("live_client_refused_too_many",
                        peer=str(address[0]), max_clients=self._max_clients,
                        key="live.max_clients")
            return
        try:
            upstream = socket.create_connection(self._upstream, timeout=1.0)
        except OSError as err:
            client.close()
            log.error("live_server_not_answering", error=str(err))
            return
        upstream.setblocking(False)
        for sock in (client, upstream):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        a, b = _Side(client), _Side(upstream)
        a.peer, b.peer = b, a
        self._handshakes[a] = time.monotonic() + HANDSHAKE_SECONDS
        self._clients.add(a)
        self._interest(a)
        self._interest(b)
        self.stats.clients += 1
        self.stats.accepted += 1
        log.info("live_client_connected", peer=str(address[0]), clients=self.stats.clients)

    def _refuse(self, sock: socket.socket) -> None:
        """Read the client's request, answer 503 once it is whole, then read until the
        client hangs up: an answer sent before the request arrived, or a close with the
        request unread, resets the connection before the client reads the answer."""
        if len(self._refused) >= _MAX_REFUSED:
            self._close_refused(next(iter(self._refused)))
        self._refused[sock] = time.monotonic() + _REFUSED_LINGER
        self._unanswered[sock] = bytearray()
        self._selector.register(sock, selectors.EVENT_READ, _REFUSED)

    def _answer_refused(self, sock: socket.socket) -> None:
        if self._unanswered.pop(sock, None) is not None:
            with contextlib.suppress(OSError):
                sock.send(_REFUSAL)
                sock.shutdown(socket.SHUT_WR)

    def _drain_refused(self, sock: socket.socket) -> None:
        try:
            data = sock.recv(_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        request = self._unanswered.get(sock)
        if data and request is not None:
            request += data
            if b"\r\n\r\n" in request or len(request) > _CHUNK:
                self._answer_refused(sock)
        if not data:
            self._close_refused(sock)

    def _close_refused(self, sock: socket.socket) -> None:
        self._answer_refused(sock)  # best effort for a client that never finished asking
        del self._refused[sock]
        self._selector.unregister(sock)
        sock.close()

    def _expire(self) -> None:
        now = time.monotonic()
        for sock, deadline in list(self._refused.items()):
            if now > deadline:
                self._close_refused(sock)
        for side, deadline in list(self._handshakes.items()):
            if now > deadline:
                log.warning("live_client_dropped_no_handshake",
                            seconds=HANDSHAKE_SECONDS)
                self._drop(side)

    def _service(self, side: _Side, events: int) -> None:
        peer = side.peer
        assert peer is not None
        if side.closed:
            return
        try:
            if events & selectors.EVENT_WRITE and side.pending:
                del side.pending[:side.sock.send(side.pending)]
            if events & selectors.EVENT_READ and len(peer.pending) < BUFFER_BYTES:
                data = side.sock.recv(_CHUNK)
                if not data:
                    self._drop(side)
                    return
                peer.pending += data
                self._handshakes.pop(peer, None)  # the server answered: no deadline now
                del peer.pending[:peer.sock.send(peer.pending)]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:  # reset, broken pipe: the connection is over
            self._drop(side)
            return
        self._interest(side)
        self._interest(peer)

    def _interest(self, side: _Side) -> None:
        """Read while the peer's buffer has room, write while something waits; neither:
        the socket is parked (a client that does not read parks its server side)."""
        assert side.peer is not None
        wanted = selectors.EVENT_WRITE if side.pending else 0
        if len(side.peer.pending) < BUFFER_BYTES:
            wanted |= selectors.EVENT_READ
        if wanted == side.events:
            return
        if side.events == 0:
            self._selector.register(side.sock, wanted, side)
        elif wanted == 0:
            self._selector.unregister(side.sock)
        else:
            self._selector.modify(side.sock, wanted, side)
        side.events = wanted

    def _drop(self, side: _Side) -> None:
        if side.closed:
            return
        for s in (side, side.peer):
            assert s is not None
            self._handshakes.pop(s, None)
            self._clients.discard(s)
            s.closed = True
            if s.events:
                self._selector.unregister(s.sock)
                s.events = 0
            with contextlib.suppress(OSError):
                s.sock.close()
        self.stats.clients -= 1
        log.info("live_client_left", clients=self.stats.clients)
