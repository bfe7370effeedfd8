"""Qualisys QTM real-time protocol source (package `qtm_rt`): 3D markers without labels.

QTM streams unlabelled 3D points in mm in the frame its own calibration set, which
is what docs/contracts.md section 3 asks for. The link is qtm_rt's protocol and
connection classes; the TCP connection is opened here rather than by
`qtm_rt.connect`, which leaves its socket open when the version handshake fails
or hangs (one leaked socket per reconnect attempt in a long-running service).
Port 22223 is QTM's little-endian RT port, the only byte order qtm_rt speaks.
"""

from __future__ import annotations

import asyncio
import struct

import numpy as np
from qtm_rt.packet import QRTPacket
from qtm_rt.protocol import QRTCommandException, QTMProtocol
from qtm_rt.qrt import QRTConnection

from cellctl.io.mocap import MocapSource

#: RT protocol version requested (qtm_rt's newest)
RT_VERSION = "1.25"


class QtmSource(MocapSource):
    """Streams `3DNoLabels` frames from QTM; frame numbers and timestamps are QTM's."""

    kind = "qtm"

    async def _session(self) -> None:
        loop = asyncio.get_running_loop()
        lost: asyncio.Future[Exception | None] = loop.create_future()

        def on_disconnect(exc: Exception | None) -> None:
            if not lost.done():
                lost.set_result(exc)

        transport, protocol = await loop.create_connection(
            lambda: QTMProtocol(loop=loop, on_disconnect=on_disconnect), self.host, self.port
        )
        try:
            self._touch()
            await protocol.set_version(RT_VERSION)
            connection = QRTConnection(protocol, timeout=self.stall_timeout)
            await connection.stream_frames(
                frames="allframes", components=["3dnolabels"], on_packet=self._on_packet
            )
            self._on_connected(rt_version=RT_VERSION)
            exc = await lost
            raise ConnectionError(f"QTM closed the connection{f': {exc}' if exc else ''}")
        except QRTCommandException as err:
            raise ConnectionError(f"QTM refused a command: {err}") from None
        finally:
            transport.close()

    def _on_packet(self, packet: QRTPacket) -> None:
        try:
            component = packet.get_3d_markers_no_label()
            if component is None:
                raise ValueError("no 3DNoLabels component in the data packet")
            points = np.array([(m.x, m.y, m.z) for m in component[1]], dtype=float)
        except (struct.error, ValueError) as err:
            self._decode_error(f"QTM data packet: {err}", bytes(packet.data))
            return
        self._deliver(packet.framenumber, packet.timestamp / 1e6, points.reshape(-1, 3))
