"""Motion-capture marker frames (docs/contracts.md section 3): the source interface and JSON lines.

A `MocapSource` keeps one connection to the mocap system alive in a background
task (reconnecting with exponential backoff: none of the vendor clients does), and
hands out `MarkerFrame`s. Only the newest frames matter, so it buffers a few and
drops the oldest when nobody reads: a slow consumer never grows memory. Points that
are NaN, infinite or beyond `max_abs_coordinate` are dropped one by one; an
undecodable message is counted and logged with its bytes. Every wait has a timeout
and ends in `MocapLost`. The driver knows no states.

Frames are needed only in windows (`collect`) and by `next_frame`; the cell is idle
most of the time. So the JSON-lines source, once nobody has asked for frames for
`ACTIVE_LINGER` s, reads its socket every `IDLE_READ` s instead of at every frame (a
wake-up per frame is most of an idle controller's CPU), counts those frames by their
frame number only and decodes one lazily when `next_frame` takes it. A call to
`collect` or `next_frame` first reads what is waiting on the socket (older than the
call), then reads every frame again as it arrives.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import re
import socket
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Coroutine
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np
import structlog

from cellctl.config import MocapConfig
from cellctl.faults import CellFault, FaultCode
from cellctl.io.backoff import Backoff
from cellctl.transform import FloatArray

log = structlog.get_logger()

#: frames kept for `next_frame`; older ones are dropped (and counted)
BUFFER_FRAMES = 16
#: a link that delivers nothing for this many frame timeouts (at least 1 s) is dropped
#: and opened again: it also bounds a connect or handshake that never answers
STALL_FACTOR = 4.0
#: longest JSON line accepted (bytes)
MAX_LINE = 1 << 20
#: decode errors logged one by one before logging falls back to once a second
LOGGED_ERRORS = 10
#: bytes of an undecodable message shown in the log
LOGGED_BYTES = 200
#: JSON lines: nobody asked for frames for this long (s): read the socket every IDLE_READ s
ACTIVE_LINGER = 1.0
IDLE_READ = 0.25
#: bytes read from the socket at once
RECV_BYTES = 1 << 16
#: the frame number of a JSON line, found without decoding the line
_FRAME_NUMBER = re.compile(rb'"frame"\s*:\s*(\d+)')


class MocapLost(CellFault):
    """No marker frames from the motion-capture system in time."""

    code = FaultCode.MOCAP_LOST


@dataclass(frozen=True, eq=False)
class MarkerFrame:
    """One camera frame: unlabelled marker positions in {C}, mm, shape (N, 3), read-only."""

    frame: int
    #: capture time on the mocap system's clock (s)
    t_source: float
    #: `time.monotonic()` when cellctl received it
    t_receive: float
    markers: FloatArray


@dataclass
class MocapStats:
    """Counters of a source since it was created (a snapshot when read from `stats`)."""

    received: int = 0
    #: times the frame number jumped forward by more than one
    gaps: int = 0
    #: frame numbers skipped over by those jumps
    frames_missed: int = 0
    #: frames dropped from the buffer because nobody read them in time
    dropped_frames: int = 0
    #: points dropped as NaN, infinite or absurd
    dropped_points: int = 0
    decode_errors: int = 0
    #: successful connections after the first
    reconnects: int = 0
    connected: bool = False
    last_frame: int | None = None


@dataclass
class _Collector:
    n: int
    done: asyncio.Future[None]
    frames: list[MarkerFrame] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class _Undecoded:
    """A buffered frame not decoded yet (JSON lines read while nobody asked for frames)."""

    line: bytes
    t_receive: float


class MocapSource(ABC):
    """A marker-frame stream; subclasses implement one wire protocol in `_session`."""

    kind: ClassVar[str]

    def __init__(self, cfg: MocapConfig, buffer_frames: int = BUFFER_FRAMES) -> None:
        self.cfg = cfg
        self.host = cfg.host
        self.port = cfg.effective_port
        self.stall_timeout = max(STALL_FACTOR * cfg.frame_timeout, 1.0)
        self._buffer: deque[MarkerFrame | _Undecoded] = deque(maxlen=buffer_frames)
        self._arrived = asyncio.Event()
        self._collectors: list[_Collector] = []
        self._waiting = 0  # next_frame calls waiting
        self._last_demand = -math.inf  # monotonic time frames were last asked for
        self._stats = MocapStats()
        self._ever_connected = False
        self._last_activity = time.monotonic()
        self._last_error_log = 0.0
        self._task: asyncio.Task[None] | None = None
        self._log = log.bind(mocap=self.kind, endpoint=self.endpoint)

    @property
    def endpoint(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def connected(self) -> bool:
        return self._stats.connected

    @property
    def stats(self) -> MocapStats:
        return replace(self._stats)

    @property
    def buffered(self) -> int:
        """Frames waiting for `next_frame`."""
        return len(self._buffer)

    @property
    def latest(self) -> MarkerFrame | None:
        """The newest frame received if it is decoded (a lazily reading source decodes
        its newest at every read), None else; asks for no frames, so a lazy source stays
        lazy: for a view of the markers between windows, never for a measurement."""
        entry = self._buffer[-1] if self._buffer else None
        return entry if isinstance(entry, MarkerFrame) else None

    async def start(self) -> None:
        """Start connecting in the background; returns at once (frames follow when connected)."""
        if self._task is None:
            self._task = asyncio.create_task(self._supervise(), name=f"mocap-{self.kind}")

    async def close(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._stats.connected = False

    async def next_frame(self, timeout: float | None = None) -> MarkerFrame:
        """The oldest buffered frame, or the next to arrive; MocapLost after `timeout` s.

        `timeout` defaults to `frame_timeout`. Use `collect` for frames that are
        guaranteed to be newer than the call.
        """
        limit = self.cfg.frame_timeout if timeout is None else timeout
        deadline = time.monotonic() + limit
        self._demand()
        self._waiting += 1
        try:
            while True:
                while self._buffer:
                    frame = self._decoded(self._buffer.popleft())
                    if frame is not None:
                        return frame
                self._arrived.clear()
                try:
                    async with asyncio.timeout(deadline - time.monotonic()):
                        await self._arrived.wait()
                except TimeoutError:
                    raise MocapLost(
                        f"no marker frame from {self.kind} {self.endpoint} within {limit:.2f} s "
                        f"({'connected' if self.connected else 'not connected'})"
                    ) from None
        finally:
            self._waiting -= 1
            self._last_demand = time.monotonic()

    async def collect(self, n: int, timeout: float,
                      into: list[MarkerFrame] | None = None) -> list[MarkerFrame]:
        """The next `n` frames received after this call; MocapLost if not all within `timeout`.

        `into`: the list to fill (and return), so that a caller cancelled or timed out
        meanwhile still has the frames that did arrive (an aborted window is recorded)."""
        if n < 1:
            raise ValueError(f"collect needs n >= 1, got {n}")
        collector = _Collector(n, asyncio.get_running_loop().create_future(),
                               [] if into is None else into)
        self._demand()  # first: what it reads now arrived before the call
        self._collectors.append(collector)
        try:
            async with asyncio.timeout(timeout):
                await collector.done
        except TimeoutError:
            raise MocapLost(
                f"{len(collector.frames)} of {n} marker frames from {self.kind} "
                f"{self.endpoint} within {timeout:.2f} s "
                f"({'connected' if self.connected else 'not connected'})"
            ) from None
        finally:
            self._collectors.remove(collector)
            self._last_demand = time.monotonic()
        return collector.frames

    @property
    def _wanted(self) -> bool:
        """Somebody waits for frames, or did so less than ACTIVE_LINGER s ago."""
        return bool(self._collectors or self._waiting
                    or time.monotonic() - self._last_demand < ACTIVE_LINGER)

    def _demand(self) -> None:
        """Frames are asked for (a source that reads lazily catches up here, at once)."""
        self._last_demand = time.monotonic()

    def _decoded(self, entry: MarkerFrame | _Undecoded) -> MarkerFrame | None:
        """A buffered frame, decoded if need be; None when it does not decode (logged)."""
        assert isinstance(entry, MarkerFrame), "only a lazily reading source buffers lines"
        return entry

    # --- for the protocol implementations -----------------------------------------

    @abstractmethod
    async def _session(self) -> None:
        """Connect, call `_on_connected`, then feed `_deliver` until the link ends (raise)."""

    def _touch(self) -> None:
        """Something arrived: the link is alive."""
        self._last_activity = time.monotonic()

    def _on_connected(self, **info: Any) -> None:
        if self._ever_connected:
            self._stats.reconnects += 1
        self._ever_connected = True
        self._stats.connected = True
        self._log.info("mocap_connected", reconnects=self._stats.reconnects, **info)

    def _deliver(self, frame_no: int, t_source: float, points: FloatArray) -> None:
        """Filter one decoded frame's points and hand the frame to buffer and collectors."""
        self._touch()
        frame = self._frame(frame_no, t_source, points, time.monotonic())
        self._count(frame_no)
        self._keep(frame)
        for c in self._collectors:
            if not c.done.done():
                c.frames.append(frame)
                if len(c.frames) == c.n:
                    c.done.set_result(None)

    def _frame(self, frame_no: int, t_source: float, points: FloatArray,
               t_receive: float) -> MarkerFrame:
        """The frame with its bad points dropped (and counted)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        good = (np.abs(pts) <= self.cfg.max_abs_coordinate).all(axis=1)  # False for NaN
        if not good.all():
            self._stats.dropped_points += int(len(pts) - good.sum())
            pts = pts[good]
        pts.flags.writeable = False
        return MarkerFrame(frame_no, t_source, t_receive, pts)

    def _count(self, frame_no: int) -> None:
        """A frame arrived: received, last frame number, gaps."""
        last = self._stats.last_frame
        if last is not None and frame_no > last + 1:
            self._stats.gaps += 1
            self._stats.frames_missed += frame_no - last - 1
        elif last is not None and frame_no <= last:
            self._log.info("mocap_frame_number_restarted", frame=frame_no, previous=last)
        self._stats.last_frame = frame_no
        self._stats.received += 1

    def _keep(self, entry: MarkerFrame | _Undecoded) -> None:
        if len(self._buffer) == self._buffer.maxlen:
            self._stats.dropped_frames += 1
        self._buffer.append(entry)
        self._arrived.set()

    def _decode_error(self, reason: str, raw: bytes) -> None:
        """Count an undecodable message; log it with its bytes (once a second in a storm)."""
        self._touch()
        self._stats.decode_errors += 1
        now = time.monotonic()
        if self._stats.decode_errors <= LOGGED_ERRORS or now - self._last_error_log >= 1.0:
            self._last_error_log = now
            self._log.warning(
                "mocap_decode_error",
                reason=reason,
                raw=repr(raw[:LOGGED_BYTES]),
                length=len(raw),
                decode_errors=self._stats.decode_errors,
            )

    # --- connection supervision ---------------------------------------------------

    async def _supervise(self) -> None:
        backoff = Backoff(self.cfg.reconnect_min, self.cfg.reconnect_max)
        while True:
            received = self._stats.received
            try:
                await self._watch(self._session())
            except (OSError, EOFError) as err:  # incl. ConnectionError, TimeoutError
                self._log.warning("mocap_link_down", error=str(err) or type(err).__name__)
            except Exception:  # a bug in a protocol module must not end the reconnect loop
                self._log.exception("mocap_session_failed")
            self._stats.connected = False
            if self._stats.received > received:
                backoff.reset()
            await asyncio.sleep(backoff.next_delay())

    async def _watch(self, session: Coroutine[Any, Any, None]) -> None:
        """Run a session; end it when nothing has arrived for `stall_timeout` s."""
        self._touch()
        task = asyncio.ensure_future(session)
        try:
            while True:
                left = self._last_activity + self.stall_timeout - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"nothing received for {self.stall_timeout:.1f} s")
                done, _ = await asyncio.wait({task}, timeout=left)
                if done:
                    task.result()
                    raise ConnectionError("link closed")
        finally:
            if not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            elif not task.cancelled():
                task.exception()  # ended as we were cancelled: retrieved, not "never retrieved"


def parse_jsonl_frame(line: bytes) -> tuple[int, float, FloatArray]:
    """One contract line -> (frame, t, points (N, 3)); raises ValueError saying what is wrong.

    A coordinate may be null (or NaN): that point is kept as NaN here and dropped
    (and counted) by the source. Keys beyond the contract's are ignored.
    """
    try:
        obj = json.loads(line)
    except (ValueError, RecursionError) as err:
        raise ValueError(f"not JSON: {err}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"expected a JSON object, got {type(obj).__name__}")
    frame, t, markers = obj.get("frame"), obj.get("t"), obj.get("markers")
    if not isinstance(frame, int) or isinstance(frame, bool) or frame < 0:
        raise ValueError(f"'frame' must be a non-negative integer, got {frame!r}")
    if not isinstance(t, int | float) or isinstance(t, bool):
        raise ValueError(f"'t' must be a number, got {t!r}")
    if not _finite(t):
        raise ValueError(f"'t' must be a finite number, got {t!r:.40}")
    if not isinstance(markers, list):
        raise ValueError(f"'markers' must be a list, got {type(markers).__name__}")
    for i, m in enumerate(markers):
        if not (
            isinstance(m, list)
            and len(m) == 3
            and all(
                v is None or (isinstance(v, int | float) and not isinstance(v, bool)) for v in m
            )
        ):
            raise ValueError(f"marker {i} must be [x, y, z] numbers, got {m!r}")
    try:
        points = np.array(markers, dtype=float).reshape(-1, 3)
    except OverflowError:  # an integer literal beyond any float, e.g. 10**400
        raise ValueError("a marker coordinate is beyond any float") from None
    return frame, float(t), points


def _finite(value: int | float) -> bool:
    """float() of a huge JSON integer overflows: that is not finite either."""
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


class JsonlSource(MocapSource):
    """The generic source: JSON lines over TCP, cellctl connects (docs/contracts.md section 3).

    It owns its socket, so that it can leave it unread while nobody asks for frames and
    read what is waiting at once when somebody does (`_demand`).
    """

    kind = "jsonl"

    def __init__(self, cfg: MocapConfig, buffer_frames: int = BUFFER_FRAMES) -> None:
        super().__init__(cfg, buffer_frames)
        self._sock: socket.socket | None = None
        self._partial = b""  # the start of a line not complete yet
        self._overlong = False  # inside a line longer than MAX_LINE: skip to its end
        self._idle = False  # the session waits between two reads of the socket
        self._active: asyncio.Future[None] | None = None  # reading frames as they arrive
        self._asked = asyncio.Event()  # frames were asked for meanwhile
        self._eof = False

    async def _session(self) -> None:
        loop = asyncio.get_running_loop()
        sock = await self._connect(loop)
        self._sock, self._partial, self._overlong, self._eof = sock, b"", False, False
        try:
            self._on_connected()
            while True:
                if self._wanted:  # read as frames arrive, until nobody wants them
                    self._active = loop.create_future()
                    loop.add_reader(sock.fileno(), self._readable)
                    try:
                        await self._active
                    finally:
                        loop.remove_reader(sock.fileno())
                    continue
                self._idle = True
                self._asked.clear()
                try:  # asyncio.timeout, not wait_for: that can swallow a cancellation (3.11)
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(IDLE_READ):
                            await self._asked.wait()
                finally:
                    self._idle = False
                if self._eof or (not self._wanted and not self._read_waiting(fresh=False)):
                    raise ConnectionError("connection closed by the mocap system")
        finally:
            self._sock = None
            sock.close()

    async def _connect(self, loop: asyncio.AbstractEventLoop) -> socket.socket:
        error: OSError = OSError(f"no address for {self.endpoint}")
        for family, kind, proto, _, address in await loop.getaddrinfo(
                self.host, self.port, type=socket.SOCK_STREAM):
            sock = socket.socket(family, kind, proto)
            sock.setblocking(False)
            try:
                await loop.sock_connect(sock, address)
            except OSError as err:
                sock.close()
                error = err
                continue
            except BaseException:
                sock.close()
                raise
            return sock
        raise error

    def _demand(self) -> None:
        """Read what waits on the socket now, as frames older than the call, then wake the
        session so that it reads every frame as it arrives."""
        super()._demand()
        if not self._idle or self._asked.is_set():
            return  # frames are read as they arrive already
        try:
            self._eof = not self._read_waiting(fresh=False)
        except OSError:  # reset by the peer: the session reconnects, never the caller's error
            self._eof = True
        self._asked.set()

    def _readable(self) -> None:
        """The socket has data while frames are wanted: read and deliver them all."""
        done = self._active
        if done is None or done.done():
            return
        try:
            if not self._read_waiting(fresh=True):
                done.set_exception(ConnectionError("connection closed by the mocap system"))
            elif not self._wanted:
                done.set_result(None)  # nobody wants frames any more: read lazily
        except Exception as err:  # reset by the peer, or a bug: the session ends with it
            done.set_exception(err)

    def _read_waiting(self, fresh: bool) -> bool:
        """Read everything the socket holds, without waiting; False at end of stream."""
        sock = self._sock
        assert sock is not None
        while True:
            try:
                data = sock.recv(RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return True
            if not data:
                return False
            self._lines(data, fresh)

    def _lines(self, data: bytes, fresh: bool) -> None:
        """Split into lines; `fresh` ones are decoded and delivered, others counted and kept."""
        self._touch()
        lines = (self._partial + data).split(b"\n")
        self._partial = lines.pop()
        if len(self._partial) > MAX_LINE:
            if not self._overlong:
                self._decode_error(f"line longer than {MAX_LINE} bytes",
                                   self._partial[:LOGGED_BYTES])
            self._partial, self._overlong = b"", True
        kept = False
        for line in lines:
            if self._overlong:  # the rest of the line reported above
                self._overlong = False
                continue
            if not line.strip():
                continue
            if fresh:
                self._decode_and_deliver(line)
                continue
            number = _FRAME_NUMBER.search(line)
            body = line.strip()
            if number is None or body[:1] != b"{" or body[-1:] != b"}":
                self._decode_and_deliver(line)  # garbled: decoded now, so reported now
                continue
            self._count(int(number[1]))
            self._keep(_Undecoded(line, time.monotonic()))
            kept = True
        if kept:  # check the newest line now: a broken stream is reported while idle too
            newest = self._decoded(self._buffer[-1])
            if newest is None:
                self._buffer.pop()
            else:
                self._buffer[-1] = newest

    def _decode_and_deliver(self, line: bytes) -> None:
        try:
            frame, t, points = parse_jsonl_frame(line)
        except ValueError as err:
            self._decode_error(str(err), line)
            return
        self._deliver(frame, t, points)

    def _decoded(self, entry: MarkerFrame | _Undecoded) -> MarkerFrame | None:
        if isinstance(entry, MarkerFrame):
            return entry
        try:
            frame, t, points = parse_jsonl_frame(entry.line)
        except ValueError as err:
            self._decode_error(str(err), entry.line)
            return None
        return self._frame(frame, t, points, entry.t_receive)


def open_source(cfg: MocapConfig) -> MocapSource:
    """The source `cfg.source` names (jsonl, qtm, natnet), not started yet."""
    if cfg.source == "qtm":
        from cellctl.io.mocap_qtm import QtmSource

        return QtmSource(cfg)
    if cfg.source == "natnet":
        from cellctl.io.mocap_natnet import NatNetSource

        return NatNetSource(cfg)
    return JsonlSource(cfg)
