"""Robot driver: the contract's line protocol (docs/contracts.md section 2) over TCP or serial.

Modelled on compas_rrc's client: every command gets a sequence number and futures
tied to it; `ERR` is raised as an exception from the future. The driver knows no
cell states. It never re-sends a motion by itself (cellctl never resumes an
interrupted motion) and it writes STOP to the wire at once, whatever is pending.
Timing rules are documented in docs/robot/README.md.
"""

from __future__ import annotations

import asyncio
import itertools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import structlog

from cellctl.config import RobotConfig
from cellctl.faults import CellFault, FaultCode
from cellctl.io.backoff import Backoff
from cellctl.io.lines import LOGGED_BYTES, MAX_LINE, LineLink, open_serial, open_tcp
from cellctl.transform import Oat

log = structlog.get_logger()

Direction = Literal["tx", "rx"]
LineCallback = Callable[[Direction, str], None]
FaultCallback = Callable[[CellFault], None]

#: decimals of every number cellctl writes (mm, degrees, mm/s)
DECIMALS = 3
#: replies to sequence numbers retired this recently are "late", not protocol errors
RETIRED_MEMORY = 256
#: a POSE angle (or MOVE angle) beyond this (degrees) is absurd
MAX_ANGLE_DEG = 360.0


class RobotLost(CellFault):
    """The link is gone or the robot stopped answering (socket, PONG, ACK, garbage)."""

    code = FaultCode.ROBOT_LOST


class RobotError(CellFault):
    """The robot answered `ERR SEQ CODE TEXT`."""

    code = FaultCode.ROBOT_ERROR

    def __init__(self, reason: str, robot_code: int, text: str) -> None:
        super().__init__(reason)
        self.robot_code = robot_code
        self.text = text


class RobotTimeout(CellFault):
    """A motion did not report DONE within its time limit."""

    code = FaultCode.ROBOT_TIMEOUT


class RobotStopped(CellFault):
    """The motion was discarded by an acknowledged STOP. Never a root cause: whoever
    called `stop()` already holds the real fault."""

    code = FaultCode.INTERNAL


@dataclass
class RobotStats:
    lines_tx: int = 0
    lines_rx: int = 0
    pings: int = 0
    #: garbled, unknown, out-of-sequence or mismatched lines (all of them, ever)
    protocol_errors: int = 0
    #: replies to a request that had already timed out, been stopped or whose waiter
    #: gave up (cancelled the future)
    late_replies: int = 0
    losses: int = 0


@dataclass(frozen=True)
class Motion:
    """A MOVE or HOME in flight. `done` raises RobotError / RobotTimeout / RobotLost /
    RobotStopped; `time_limit` (s, from sending) is when RobotTimeout fires."""

    seq: int
    line: str
    target: Oat
    time_limit: float
    ack: asyncio.Future[None]
    done: asyncio.Future[None]


@dataclass
class _Request:
    seq: int
    verb: str
    line: str
    reply: asyncio.Future[Any]
    done: asyncio.Future[None] | None = None
    target: Oat | None = None
    #: MOVE/HOME/STOP: the ACK came (`reply.done()` cannot tell: its waiter may cancel it)
    acked: bool = False
    #: fires when no reply came within ack_timeout (-> RobotLost)
    ack_timer: asyncio.TimerHandle | None = None
    #: motions only: fires at the motion's time limit (-> RobotTimeout)
    limit_timer: asyncio.TimerHandle | None = None

    def cancel_timers(self) -> None:
        for timer in (self.ack_timer, self.limit_timer):
            if timer is not None:
                timer.cancel()


def format_number(value: float) -> str:
    """Plain decimal with a dot and DECIMALS digits; never `-0.000`, never exponent."""
    text = f"{value:.{DECIMALS}f}"
    return text[1:] if text.startswith("-") and not text.strip("-0.") else text


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"robot command: {name} = {value!r} is not a finite number")
    return v


def _pose_problem(pose: Oat, max_reach_mm: float) -> str | None:
    """What makes a pose relative to home absurd (too far, angle beyond 360), or None."""
    reach = math.hypot(pose.x, pose.y, pose.z)
    if not reach <= max_reach_mm:
        return f"{reach:.6g} mm from home, beyond max_reach_mm {max_reach_mm:g}"
    angles = zip(Oat._fields[3:], pose[3:], strict=True)
    bad = [f"{n} = {v:.6g}" for n, v in angles if not abs(v) <= MAX_ANGLE_DEG]
    if bad:
        return f"angle {', '.join(bad)} beyond +-{MAX_ANGLE_DEG:g} degrees"
    return None


class RobotClient:
    """Async client of the robot-side program; see the module docstring."""

    def __init__(
        self,
        cfg: RobotConfig,
        on_line: LineCallback | None = None,
        on_fault: FaultCallback | None = None,
    ) -> None:
        self.cfg = cfg
        self.stats = RobotStats()
        self.backoff = Backoff(cfg.reconnect_min, cfg.reconnect_max)
        self._on_line = on_line
        self._on_fault = on_fault
        self._seq = itertools.count(1)
        self._link: LineLink | None = None
        self._ready = False
        self._pending: dict[int, _Request] = {}
        self._retired: deque[int] = deque(maxlen=RETIRED_MEMORY)
        #: loop times of the protocol errors within the last protocol_error_window
        self._error_times: deque[float] = deque()
        self._ping_task: asyncio.Task[None] | None = None
        #: tool positions (mm, rel. home) the robot may be anywhere between (convex hull)
        self._hull: list[np.ndarray] = []

    # ----------------------------------------------------------------- link

    @property
    def connected(self) -> bool:
        return self._ready

    @property
    def endpoint(self) -> str:
        if self.cfg.transport == "serial":
            return f"serial {self.cfg.serial_port} @ {self.cfg.baudrate}"
        return f"tcp {self.cfg.host}:{self.cfg.port}"

    async def connect(self) -> None:
        """Open the link and ask WHERE; raises RobotLost. Callable again after a loss."""
        if self._link is not None:
            return
        try:
            if self.cfg.transport == "serial":
                self._link = open_serial(self.cfg.serial_port, self.cfg.baudrate, self)
            else:
                self._link = await open_tcp(
                    self.cfg.host, self.cfg.port, self, self.cfg.ack_timeout
                )
        except (OSError, TimeoutError) as err:
            raise RobotLost(f"cannot connect to {self.endpoint}: {err or 'timed out'}") from None
        self._error_times.clear()
        try:
            pose = await self.where()
        except BaseException as err:
            # whatever went wrong, leave no half-open link behind: connect() must work again
            self._drop_link(RobotLost(f"{self.endpoint}: connect abandoned"), courtesy_stop=False)
            if isinstance(err, RobotLost) or not isinstance(err, Exception):
                raise  # RobotLost names its cause; CancelledError goes on as it is
            raise RobotLost(f"{self.endpoint}: the start-up WHERE failed: {err}") from err
        self._ready = True
        self.backoff.reset()
        self._ping_task = asyncio.create_task(self._ping_loop(), name="robot-ping")
        log.info("robot_connected", endpoint=self.endpoint, pose=[round(v, 3) for v in pose])

    async def close(self) -> None:
        """Close on purpose: pending futures fail with RobotLost, on_fault is not called."""
        self._ready = False
        self._drop_link(RobotLost("robot link closed by cellctl"), courtesy_stop=False)
        await self._stop_ping_task()

    # ------------------------------------------------------------- commands

    def move(self, oat: Oat, speed: float | None = None) -> Motion:
        """Send `MOVE SEQ X Y Z O A T SPEED` (linear, to HOME + TRANS(oat))."""
        target = Oat(*(_finite(n, v) for n, v in zip(Oat._fields, oat, strict=True)))
        problem = _pose_problem(target, self.cfg.max_reach_mm)
        if problem is not None:
            raise ValueError(f"robot command: MOVE target {problem}")
        v = _finite("speed", self.cfg.speed if speed is None else speed)
        if v <= 0:
            raise ValueError(f"robot command: speed = {v!r} must be > 0 mm/s")
        args = " ".join(format_number(x) for x in (*target, v))
        return self._motion("MOVE", args, target, v)

    def home(self) -> Motion:
        """Send `HOME SEQ`; the limit assumes the robot program homes at cfg.home_speed."""
        return self._motion("HOME", "", Oat(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), self.cfg.home_speed)

    def stop(self) -> asyncio.Future[None]:
        """Write `STOP SEQ` now; the future resolves on ACK. Raises RobotLost if no link."""
        return self._request("STOP").reply

    async def where(self) -> Oat:
        """`WHERE SEQ` -> `POSE SEQ X Y Z O A T`, relative to home."""
        pose: Oat = await self._request("WHERE").reply
        return pose

    # ------------------------------------------------------------ internals

    def _motion(self, verb: str, args: str, target: Oat, speed: float) -> Motion:
        if not self._ready:
            raise RobotLost(f"robot not connected ({self.endpoint}): cannot send {verb}")
        goal = np.array(target[:3])
        distance = max(float(np.linalg.norm(p - goal)) for p in self._hull)
        limit = distance / speed * self.cfg.motion_factor + self.cfg.motion_margin
        if not limit <= self.cfg.max_motion_time:
            log.warning(
                "robot_motion_limit_capped",
                verb=verb,
                distance_mm=round(distance, 3),
                limit_s=limit,
                max_motion_time=self.cfg.max_motion_time,
            )
            limit = self.cfg.max_motion_time
        loop = asyncio.get_running_loop()
        done: asyncio.Future[None] = loop.create_future()
        req = self._request(verb, args, done=done, target=target)
        if req.seq in self._pending:
            req.limit_timer = loop.call_later(limit, self._motion_timed_out, req.seq, limit)
            self._hull.append(goal)
        return Motion(req.seq, req.line, target, limit, req.reply, done)

    def _request(
        self,
        verb: str,
        args: str = "",
        done: asyncio.Future[None] | None = None,
        target: Oat | None = None,
    ) -> _Request:
        link = self._link
        if link is None:
            raise RobotLost(f"robot not connected ({self.endpoint}): cannot send {verb}")
        loop = asyncio.get_running_loop()
        seq = next(self._seq)
        line = f"{verb} {seq} {args}" if args else f"{verb} {seq}"
        req = _Request(seq, verb, line, loop.create_future(), done, target)
        self._pending[seq] = req
        try:
            link.write_line(line)
        except ConnectionError as err:
            self._lose(f"cannot write {line!r} to {self.endpoint}: {err}")
            return req
        self.stats.lines_tx += 1
        req.ack_timer = loop.call_later(self.cfg.ack_timeout, self._no_reply, seq)
        self._emit("tx", line)
        return req

    async def _ping_loop(self) -> None:
        loop = asyncio.get_running_loop()
        due = loop.time()
        while self._ready:
            self._request("PING")
            self.stats.pings += 1
            due += self.cfg.ping_interval
            await asyncio.sleep(max(0.0, due - loop.time()))

    def _no_reply(self, seq: int) -> None:
        req = self._pending.get(seq)
        if req is not None and not req.acked:  # even if its waiter gave up: the robot is mute
            self._lose(f"no reply to {req.line!r} within {self.cfg.ack_timeout:g} s")

    def _motion_timed_out(self, seq: int, limit: float) -> None:
        req = self._retire(seq)
        if req is None or req.done is None:
            return
        reason = f"{req.line!r}: no DONE within its time limit of {limit:.2f} s"
        log.error("robot_motion_timed_out", seq=seq, limit_s=round(limit, 3))
        _fail(req.reply, RobotTimeout(reason))
        _fail(req.done, RobotTimeout(reason))

    def _retire(self, seq: int) -> _Request | None:
        req = self._pending.pop(seq, None)
        if req is not None:
            req.cancel_timers()
            self._retired.append(seq)
        return req

    # ------------------------------------------------------- line handling

    def line_received(self, raw: bytes) -> None:
        """LineHandler: one reply from the robot."""
        self.stats.lines_rx += 1
        self._emit("rx", raw.decode("ascii", errors="backslashreplace"))
        problem = self._dispatch(raw)
        if problem is None:
            return
        self.stats.protocol_errors += 1
        # a window, not a run: garbage between good lines must add up too
        now = asyncio.get_running_loop().time()
        window = self.cfg.protocol_error_window
        self._error_times.append(now)
        while self._error_times[0] <= now - window:
            self._error_times.popleft()
        recent = len(self._error_times)
        shown = repr(raw[:LOGGED_BYTES]) + ("..." if len(raw) > LOGGED_BYTES else "")
        log.warning(
            "robot_protocol_error", problem=problem, raw=shown, length=len(raw), recent=recent
        )
        if recent >= self.cfg.max_protocol_errors:
            self._lose(f"{recent} bad lines within {window:g} s, last {shown}: {problem}")

    def link_lost(self, reason: str) -> None:
        """LineHandler: the socket or serial device went away."""
        self._lose(reason)

    def _dispatch(self, raw: bytes) -> str | None:
        """Apply one reply; returns what is wrong with it, or None."""
        if len(raw) > MAX_LINE:
            return f"line longer than {MAX_LINE} bytes"
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            return "not ASCII"
        fields = text.split()  # runs of spaces are tolerated (AS's $ENCODE pads numbers)
        if not fields:
            return "empty line"
        verb = fields[0]
        if verb not in ("ACK", "DONE", "ERR", "PONG", "POSE"):
            return f"unknown reply {verb!r}"
        if len(fields) < 2 or not fields[1].isdigit() or int(fields[1]) == 0:
            return "missing or bad sequence number"
        seq = int(fields[1])
        if verb == "ERR":
            return self._on_err(seq, text)
        if verb == "POSE":
            return self._on_pose(seq, fields)
        if len(fields) != 2:
            return f"{verb} takes only a sequence number"
        req = self._pending.get(seq)
        if req is None:
            return self._unknown_seq(seq, verb)
        if verb == "PONG" and req.verb == "PING":
            self._retire(seq)
            self._resolve(req.reply, None, verb, seq)
        elif verb == "ACK" and req.verb in ("MOVE", "HOME", "STOP") and not req.acked:
            self._on_ack(req)
        elif verb == "DONE" and req.done is not None and req.acked:
            self._retire(seq)
            assert req.target is not None
            self._hull = [np.array(req.target[:3])]
            self._resolve(req.done, None, verb, seq)
        else:
            return f"{verb} does not answer {req.line!r} now"
        return None

    def _on_ack(self, req: _Request) -> None:
        req.acked = True
        self._resolve(req.reply, None, "ACK", req.seq)
        if req.verb != "STOP":
            assert req.ack_timer is not None
            req.ack_timer.cancel()  # the motion's limit timer keeps running
            return
        self._retire(req.seq)
        for other in list(self._pending.values()):
            if other.done is None or other.seq > req.seq:
                continue
            self._retire(other.seq)
            log.warning("robot_motion_discarded_by_stop", seq=other.seq, stop_seq=req.seq)
            stopped = RobotStopped(f"{other.line!r} discarded by STOP {req.seq}")
            _fail(other.reply, stopped)
            _fail(other.done, stopped)

    def _on_err(self, seq: int, text: str) -> str | None:
        parts = text.split(None, 3)
        try:
            robot_code = int(parts[2])
        except (IndexError, ValueError):
            return "ERR without a numeric code"
        message = parts[3] if len(parts) > 3 else ""
        req = self._pending.get(seq)
        if req is None:
            return self._unknown_seq(seq, "ERR")
        self._retire(seq)
        reason = f"robot refused {req.line!r}: ERR {robot_code} {message}"
        fault = RobotError(reason, robot_code, message)
        log.error("robot_error", seq=seq, robot_code=robot_code, text=message, command=req.line)
        _fail(req.reply, fault)
        if req.done is not None:
            _fail(req.done, fault)
        return None

    def _on_pose(self, seq: int, fields: list[str]) -> str | None:
        if len(fields) != 8:
            return "POSE needs 6 numbers"
        try:
            values = [float(f) for f in fields[2:]]
        except ValueError:
            return "POSE with a field that is not a number"
        if not all(math.isfinite(v) for v in values):
            return "POSE with a non-finite number"
        pose = Oat(*values)
        absurd = _pose_problem(pose, self.cfg.max_reach_mm)
        if absurd is not None:
            return f"POSE {absurd}"
        req = self._pending.get(seq)
        if req is None:
            return self._unknown_seq(seq, "POSE")
        if req.verb != "WHERE":
            return f"POSE does not answer {req.line!r}"
        self._retire(seq)
        self._hull = [np.array(values[:3])]
        self._resolve(req.reply, pose, "POSE", seq)
        return None

    def _resolve(self, fut: asyncio.Future[Any], value: Any, verb: str, seq: int) -> None:
        """Hand a reply to its future; if the waiter gave up (cancelled it), the reply is late."""
        if fut.done():
            self._late(verb, seq)
        else:
            fut.set_result(value)

    def _unknown_seq(self, seq: int, verb: str) -> str | None:
        if seq in self._retired:
            self._late(verb, seq)
            return None
        return f"no request {seq} is waiting for {verb}"

    def _late(self, verb: str, seq: int) -> None:
        self.stats.late_replies += 1
        log.info("robot_late_reply_ignored", verb=verb, seq=seq)

    # ---------------------------------------------------------------- loss

    def _lose(self, reason: str) -> None:
        """The link is unusable: fail everything pending, tell on_fault once."""
        if self._link is None:
            return
        was_ready, self._ready = self._ready, False
        fault = RobotLost(f"{self.endpoint}: {reason}")
        self.stats.losses += 1
        log.error("robot_lost", endpoint=self.endpoint, reason=reason)
        self._drop_link(fault, courtesy_stop=True)
        if self._ping_task is not None and self._ping_task is not asyncio.current_task():
            self._ping_task.cancel()
        self._ping_task = None
        if was_ready and self._on_fault is not None:
            try:
                self._on_fault(fault)
            except Exception:
                log.exception("robot_on_fault_callback_failed")

    def _drop_link(self, fault: RobotLost, courtesy_stop: bool) -> None:
        link, self._link = self._link, None
        if link is not None:
            if courtesy_stop and link.is_open:
                # The robot may still listen (garbage, silence): ask it to hold anyway.
                line = f"STOP {next(self._seq)}"
                try:
                    link.write_line(line)
                    self._emit("tx", line)
                except ConnectionError:
                    pass
            link.close()
        pending, self._pending = self._pending, {}
        for req in pending.values():
            req.cancel_timers()
            _fail(req.reply, fault)
            if req.done is not None:
                _fail(req.done, fault)
        self._hull = []

    async def _stop_ping_task(self) -> None:
        task, self._ping_task = self._ping_task, None
        if task is not None:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    def _emit(self, direction: Direction, line: str) -> None:
        if self._on_line is None:
            return
        try:
            self._on_line(direction, line)
        except Exception:
            log.exception("robot_on_line_callback_failed", direction=direction)


def _fail(fut: asyncio.Future[Any], exc: BaseException) -> None:
    """Fail a future once; mark it retrieved (the client logs every failure itself)."""
    if not fut.done():
        fut.set_exception(exc)
        fut.exception()
