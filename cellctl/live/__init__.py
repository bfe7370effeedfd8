"""Live monitoring endpoints: the Foxglove WebSocket view (and the listening sockets that
it and cellctl.metrics share)."""

from cellctl.live.listen import ListenError, is_loopback, listen
from cellctl.live.server import LiveServer, LiveStats

__all__ = ["ListenError", "LiveServer", "LiveStats", "is_loopback", "listen"]
