"""ASCII line links over TCP or a serial line, shared by the robot client and its simulator.

A link delivers every received line (bytes, terminator stripped) to a handler and
writes a line straight to the OS (`socket.send` / `os.write`) from the calling
coroutine: nothing is queued in user space unless the kernel buffer is full, so a
STOP leaves the moment it is written, whatever else is waiting for a reply.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections.abc import Callable
from typing import Protocol

import serial
import structlog

log = structlog.get_logger()

#: longest line accepted (bytes, without terminator); a longer one is cut and flagged
MAX_LINE = 1024
EOL = b"\r\n"
#: a bad line is logged (repr) up to this many bytes
LOGGED_BYTES = 120


class LineHandler(Protocol):
    """What a link reports to: each received line, and the end of the link (once)."""

    def line_received(self, raw: bytes) -> None: ...

    def link_lost(self, reason: str) -> None: ...


class LineSplitter:
    """Cuts a byte stream into lines at `\\n` (a trailing `\\r` is dropped).

    A run longer than MAX_LINE without a terminator is handed on as MAX_LINE + 1
    bytes (so the parser can tell it was cut) and the rest up to the next `\\n`
    is discarded.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._skipping = False

    def feed(self, data: bytes) -> list[bytes]:
        lines: list[bytes] = []
        self._buf += data
        while True:
            end = self._buf.find(b"\n")
            if end < 0:
                if not self._skipping and len(self._buf) > MAX_LINE:
                    lines.append(bytes(self._buf[: MAX_LINE + 1]))
                    self._skipping = True
                if self._skipping:
                    self._buf.clear()
                return lines
            line = bytes(self._buf[:end])
            del self._buf[: end + 1]
            if self._skipping:
                self._skipping = False
                continue
            lines.append(line.removesuffix(b"\r"))


class LineLink:
    """One open link: `write_line` goes to the OS now; `close` is idempotent."""

    def __init__(self, handler: LineHandler, description: str) -> None:
        self.handler = handler
        self.description = description
        self._splitter = LineSplitter()
        self._open = True

    @property
    def is_open(self) -> bool:
        return self._open

    def write_line(self, line: str) -> None:
        """Write `line` + CRLF; raises ValueError for non-ASCII, ConnectionError if closed."""
        self.write_raw(line.encode("ascii") + EOL)

    def write_raw(self, data: bytes) -> None:
        """Write bytes as they are (simulators use it to send garbage)."""
        if not self._open:
            raise ConnectionError(f"{self.description} is closed")
        self._write(data)

    def close(self) -> None:
        if self._open:
            self._open = False
            self._close()

    def _feed(self, data: bytes) -> None:
        for raw in self._splitter.feed(data):
            if not self._open:
                return
            try:
                self.handler.line_received(raw)
            except Exception as err:
                # a handler bug ends the link the same way on TCP and serial (asyncio would
                # close a TCP transport anyway; a serial reader would go on minus this chunk)
                shown = repr(raw[:LOGGED_BYTES])
                log.exception("line_handler_failed", link=self.description, raw=shown)
                self._lost(f"{self.description}: line handler failed: {err!r}")
                return

    def _lost(self, reason: str) -> None:
        if self._open:
            self._open = False
            self._close()
            self.handler.link_lost(reason)

    def _write(self, data: bytes) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError


class TcpLineLink(LineLink, asyncio.Protocol):
    """A TCP connection; the selector transport sends at once when its buffer is empty."""

    def __init__(self, handler: LineHandler, description: str = "tcp") -> None:
        super().__init__(handler, description)
        self._transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self._transport = transport
        peer = transport.get_extra_info("peername")
        if peer:
            self.description = f"tcp {peer[0]}:{peer[1]}"

    def data_received(self, data: bytes) -> None:
        self._feed(data)

    def eof_received(self) -> bool:
        self._lost(f"{self.description}: closed by the peer")
        return False

    def connection_lost(self, exc: Exception | None) -> None:
        self._lost(f"{self.description}: {exc or 'connection closed'}")

    def _write(self, data: bytes) -> None:
        assert self._transport is not None
        self._transport.write(data)

    def _close(self) -> None:
        if self._transport is not None:
            self._transport.abort()


class SerialLineLink(LineLink):
    """A serial device (or pty) driven by the event loop's reader on its file descriptor."""

    def __init__(
        self, handler: LineHandler, fd: int, description: str, on_close: Callable[[], None]
    ) -> None:
        super().__init__(handler, description)
        self._fd = fd
        self._on_close = on_close
        self._pending = bytearray()
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(fd, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as err:  # EIO: the other side of a pty went away
            self._lost(f"{self.description}: {err.strerror}")
            return
        if not data:
            self._lost(f"{self.description}: end of file")
            return
        self._feed(data)

    def _write(self, data: bytes) -> None:
        if self._pending:
            self._pending += data
            return
        try:
            sent = os.write(self._fd, data)
        except BlockingIOError:
            sent = 0
        except OSError as err:
            self._lost(f"{self.description}: write failed: {err.strerror}")
            raise ConnectionError(self.description) from err
        if sent < len(data):
            self._pending += data[sent:]
            self._loop.add_writer(self._fd, self._writable)

    def _writable(self) -> None:
        try:
            sent = os.write(self._fd, self._pending)
        except BlockingIOError:
            return
        except OSError as err:
            self._lost(f"{self.description}: write failed: {err.strerror}")
            return
        del self._pending[:sent]
        if not self._pending:
            self._loop.remove_writer(self._fd)

    def _close(self) -> None:
        self._loop.remove_reader(self._fd)
        self._loop.remove_writer(self._fd)
        self._on_close()


async def open_tcp(host: str, port: int, handler: LineHandler, timeout: float) -> TcpLineLink:
    """Connect; raises OSError (refused, unreachable) or TimeoutError."""
    loop = asyncio.get_running_loop()
    link = TcpLineLink(handler, f"tcp {host}:{port}")
    async with asyncio.timeout(timeout):
        await loop.create_connection(lambda: link, host, port)
    return link


def open_serial(path: str, baudrate: int, handler: LineHandler) -> SerialLineLink:
    """Open a serial device 8N1 without flow control; raises serial.SerialException."""
    port = serial.Serial(path, baudrate=baudrate, bytesize=8, parity="N", stopbits=1, timeout=0)
    port.reset_input_buffer()
    return SerialLineLink(handler, port.fileno(), f"serial {path}", port.close)


def open_fd(fd: int, handler: LineHandler, description: str) -> SerialLineLink:
    """Wrap a tty file descriptor the caller opened (e.g. a pty master); closing closes it."""
    os.set_blocking(fd, False)
    return SerialLineLink(handler, fd, description, lambda: _close_fd(fd))


def _close_fd(fd: int) -> None:
    with contextlib.suppress(OSError):
        os.close(fd)
