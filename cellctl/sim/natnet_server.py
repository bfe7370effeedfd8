"""The OptiTrack NatNet protocol, server side, unicast: what Motive does for a unicast client.

Written from the NatNet SDK's Python sample and the `natnet` package's decoders.
Messages are little-endian: uint16 id, uint16 payload size, payload. A client sends
NAT_CONNECT to the command port and gets NAT_SERVERINFO back (256-byte application
name, server version, NatNet version, then clock frequency, data port, multicast
flag and group); from then on every frame of data goes to the address the connect
came from, as long as keep-alives keep arriving. Frames carry every marker twice,
as Motive does: in the legacy "other markers" list and in the labelled-marker list
(model id 0, "unlabelled" flag), in metres. Streams NatNet 3.x or 4.x (4.1 adds a
byte count after every list count, and assets).
"""

from __future__ import annotations

import asyncio
import struct
import time

from cellctl.io.mocap_natnet import (
    METRES_TO_MM,
    NAT_CONNECT,
    NAT_DISCONNECT,
    NAT_FRAMEOFDATA,
    NAT_KEEPALIVE,
    NAT_MODELDEF,
    NAT_REQUEST_MODELDEF,
    NAT_SERVERINFO,
    NAT_UNRECOGNIZED_REQUEST,
    PARAM_UNLABELED,
    packet,
)
from cellctl.sim.mocap import StreamSim
from cellctl.sim.scene import Scene
from cellctl.transform import FloatArray

#: a client not heard from for this long (s) gets no more frames
CLIENT_TIMEOUT = 3.0
CLOCK_HZ = 10_000_000
MARKER_SIZE_M = 0.014


def parse_version(text: str) -> tuple[int, int]:
    """'4.1' -> (4, 1); ValueError outside the streams served here (3.0 and later)."""
    try:
        major, minor = (int(p) for p in text.split("."))
    except ValueError:
        raise ValueError(f"NatNet version must look like 4.1, got {text!r}") from None
    if (major, minor) < (3, 0) or major > 4:
        raise ValueError(f"NatNet version {text} not served (3.0 to 4.x)")
    return major, minor



def server_info(version: tuple[int, int], data_port: int) -> bytes:
    """NAT_SERVERINFO as Motive sends it (Motive 2.x streams NatNet 3, Motive 3.x NatNet 4)."""
    app = (3 if version >= (4, 0) else 2, 1, 0, 0)
    payload = b"Motive".ljust(256, b"\0") + bytes(app) + bytes((*version, 0, 0))
    payload += struct.pack("<QH?4s", CLOCK_HZ, data_port, False, bytes(4))
    return packet(NAT_SERVERINFO, payload)


def frame_of_data(
    frame: int,
    t: float,
    points_m: FloatArray,
    version: tuple[int, int],
    params: list[int] | None = None,
) -> bytes:
    """NAT_FRAMEOFDATA with the points (metres) as unlabelled markers; `params` per marker."""
    sized = version >= (4, 1)

    def block(count: int, data: bytes = b"") -> bytes:
        size = struct.pack("<I", len(data)) if sized else b""
        return struct.pack("<I", count) + size + data

    pts = points_m.tolist()
    flags = params if params is not None else [PARAM_UNLABELED] * len(pts)
    legacy = b"".join(struct.pack("<3f", *p) for p in pts)
    labelled = b"".join(
        struct.pack("<I3ffHf", i + 1, *p, MARKER_SIZE_M, flag, 0.0002)
        for i, (p, flag) in enumerate(zip(pts, flags, strict=True))
    )
    body = struct.pack("<I", frame) + block(0) + block(len(pts), legacy) + block(0) + block(0)
    if sized:
        body += block(0)  # assets
    body += block(len(pts), labelled) + block(0) + block(0)  # force plates, devices
    stamp = round(t * CLOCK_HZ)
    body += struct.pack("<IId3Q", 0, 0, t, stamp, stamp, stamp)
    if version >= (4, 0):
        body += struct.pack("<II", int(t), int((t % 1.0) * 2**32))  # precision timestamp
    body += struct.pack("<H", 0)
    return packet(NAT_FRAMEOFDATA, body)


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, sim: NatNetSim) -> None:
        self.sim = sim

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        self.sim._request(data, (str(addr[0]), int(addr[1])))


class NatNetSim(StreamSim):
    """Serves the scene as Motive would to unicast clients, on its command port."""

    protocol = "natnet"
    default_port = 1510

    def __init__(
        self,
        scene: Scene,
        host: str = "127.0.0.1",
        port: int = 0,
        rate_hz: float = 100.0,
        seed: int = 0,
        version: tuple[int, int] = (4, 1),
    ) -> None:
        super().__init__(scene, host, port, rate_hz, seed)
        parse_version(f"{version[0]}.{version[1]}")
        self.version = version
        self._clients: dict[tuple[str, int], float] = {}
        self._transport: asyncio.DatagramTransport | None = None

    @property
    def clients(self) -> int:
        return len(self._clients)

    async def _open(self) -> int:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Endpoint(self), local_addr=(self.host, self.port)
        )
        return int(self._transport.get_extra_info("sockname")[1])

    async def _close(self) -> None:
        self.drop_clients()
        if self._transport is not None:
            self._transport.close()

    def drop_clients(self) -> None:
        self._clients.clear()

    def _reply(self, data: bytes, addr: tuple[str, int]) -> None:
        if self._transport is not None:
            self._transport.sendto(data, addr)

    def _request(self, data: bytes, addr: tuple[str, int]) -> None:
        if len(data) < 4:
            return
        message_id = int.from_bytes(data[:2], "little")
        if message_id == NAT_CONNECT:
            self._clients[addr] = time.monotonic()
            self._reply(server_info(self.version, self.port), addr)
        elif message_id == NAT_KEEPALIVE:
            if addr in self._clients:
                self._clients[addr] = time.monotonic()
        elif message_id == NAT_DISCONNECT:
            self._clients.pop(addr, None)
        elif message_id == NAT_REQUEST_MODELDEF:
            self._reply(packet(NAT_MODELDEF, struct.pack("<I", 0)), addr)
        else:
            self._reply(packet(NAT_UNRECOGNIZED_REQUEST, b""), addr)

    def _send(self, data: bytes) -> None:
        cutoff = time.monotonic() - CLIENT_TIMEOUT
        for addr, seen in list(self._clients.items()):
            if seen < cutoff:
                del self._clients[addr]
            else:
                self._reply(data, addr)

    def _send_frame(self, frame: int, t: float, points: FloatArray) -> None:
        self._send(frame_of_data(frame, t, points / METRES_TO_MM, self.version))

    def _send_garbage(self, frame: int, t: float) -> None:
        body = struct.pack("<I", frame) + b"\xff" * 40  # list counts of 4 billion
        self._send(packet(NAT_FRAMEOFDATA, body))
