"""A Foxglove WebSocket client for the tests (the protocol spoken by hand with
`websockets`), and a client that subscribes and never reads again. The tests import it
as `live_helpers` (pytest puts tests/ on the path)."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import socket
import struct
import time
from collections.abc import Iterator
from typing import Any

from websockets.sync.client import ClientConnection, connect

from cellctl.record import schemas

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # binary opcode of a message on a subscription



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


def stuck_client(port: int, channel_ids: list[int]) -> socket.socket:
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
