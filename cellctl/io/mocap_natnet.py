"""OptiTrack NatNet source: unicast over our own asyncio UDP link, `natnet`'s packet decoders.

`natnet.NatNetClient` (0.3.0) is not used: it prints to stdout (the service's JSON
log stream), a malformed packet raises inside its receive thread and silently ends
the stream (nothing counted, no bytes logged), its connect blocks in a sleep loop,
and it sends a keep-alive before every receive. Its decoders (`DataFrame`,
`ServerInfo`) read unlabelled and labelled markers correctly and are used here.

Unicast: cellctl sends NAT_CONNECT to the command port (default 1510) and a
keep-alive every KEEPALIVE_PERIOD from one UDP socket; the server answers
NAT_SERVERINFO and streams frames of data to that socket. (Multicast on the data
port 1511 would need a group address that MocapConfig has no key for.)

Markers: NatNet >= 2.3 lists every reconstructed marker in the labelled-marker list,
unlabelled ones with model id 0. An occluded entry (param bit 0) holds a predicted
position, not a measurement, and is skipped. Older streams: the "other markers"
list. NatNet positions are metres; they are scaled to mm.
"""

from __future__ import annotations

import asyncio
import socket
import struct

import numpy as np
from natnet import DataFrame, ServerInfo, Version
from natnet.packet_buffer import PacketBuffer

from cellctl.io.mocap import MocapSource
from cellctl.transform import FloatArray

# The NatNet protocol's numbers (NatNet SDK), one home for the driver and cellctl.sim.
NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_FRAMEOFDATA = 7
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100
#: labelled-marker param bits: position predicted, not measured; marker not in an asset
PARAM_OCCLUDED = 0x01
PARAM_UNLABELED = 0x10
#: NatNet positions are metres
METRES_TO_MM = 1000.0
#: seconds between keep-alives (and between NAT_CONNECT retries until the server answers)
KEEPALIVE_PERIOD = 0.5


def packet(message_id: int, payload: bytes = b"") -> bytes:
    """A NatNet message: uint16 id, uint16 payload size, payload."""
    return struct.pack("<HH", message_id, len(payload)) + payload


def decode_frame(data: bytes, version: Version) -> tuple[int, float, FloatArray]:
    """A NAT_FRAMEOFDATA packet -> (frame, t, markers (N, 3) in mm); ValueError if broken."""
    try:
        _, size = struct.unpack_from("<HH", data)
        if size != len(data) - 4:
            raise ValueError(f"header says {size} payload bytes, the packet has {len(data) - 4}")
        buffer = PacketBuffer(data)
        buffer.pointer = 4
        frame = DataFrame.read_from_buffer(buffer, version)
    except struct.error as err:  # ran past the end: truncated, or counts that are garbage
        raise ValueError(f"truncated or malformed frame of data: {err}") from None
    if frame.labeled_markers is not None:
        positions = [m.pos for m in frame.labeled_markers if not (m.param or 0) & PARAM_OCCLUDED]
    else:
        positions = list(frame.unlabeled_marker_pos)
    points = np.array(positions, dtype=float).reshape(-1, 3) * METRES_TO_MM
    return int(frame.prefix.frame_number), float(frame.suffix.timestamp), points


class _Link(asyncio.DatagramProtocol):
    def __init__(self, source: NatNetSource, server_ip: str, closed: asyncio.Future[None]):
        self.source = source
        self.server_ip = server_ip
        self.closed = closed

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        if addr[0] == self.server_ip:  # Motive may send from another port than 1510
            self.source._on_datagram(data)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.closed.done():
            self.closed.set_result(None)


class NatNetSource(MocapSource):
    """Frames of data from Motive (or any NatNet server) in unicast mode."""

    kind = "natnet"
    #: the server's NatNet version, from its NAT_SERVERINFO (None until it answered)
    _version: Version | None = None

    async def _session(self) -> None:
        loop = asyncio.get_running_loop()
        infos = await loop.getaddrinfo(
            self.host, self.port, family=socket.AF_INET, type=socket.SOCK_DGRAM
        )
        server = infos[0][4]
        closed: asyncio.Future[None] = loop.create_future()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Link(self, str(server[0]), closed), local_addr=("0.0.0.0", 0)
        )
        self._version = None
        try:
            while not closed.done():
                if self._version is None:
                    transport.sendto(packet(NAT_CONNECT, b"Ping\0"), server)
                else:
                    transport.sendto(packet(NAT_KEEPALIVE, b"\0"), server)
                await asyncio.wait({closed}, timeout=KEEPALIVE_PERIOD)
            raise ConnectionError("UDP socket closed")
        finally:
            if self._version is not None:
                transport.sendto(packet(NAT_DISCONNECT, b"\0"), server)
            transport.close()

    def _on_datagram(self, data: bytes) -> None:
        self._touch()
        message_id = int.from_bytes(data[:2], "little")
        if message_id == NAT_SERVERINFO and self._version is None:
            try:
                buffer = PacketBuffer(data)
                buffer.pointer = 4
                info = ServerInfo.read_from_buffer(buffer, None)
            except (struct.error, ValueError) as err:
                self._decode_error(f"NatNet server info: {err}", data)
                return
            self._version = info.nat_net_protocol_version
            self._on_connected(
                server=info.application_name,
                server_version=str(info.server_version),
                natnet_version=str(self._version),
            )
        elif message_id == NAT_FRAMEOFDATA and self._version is not None:
            try:
                frame, t, points = decode_frame(data, self._version)
            except ValueError as err:
                self._decode_error(f"NatNet frame of data: {err}", data)
                return
            self._deliver(frame, t, points)
