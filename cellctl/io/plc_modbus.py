"""PLC driver: Modbus client for the command/status blocks of the wire contract (section 1).

cellctl is the Modbus client, the PLC the server. One poll every `poll_period` reads the
command block (FC3) and writes the status block (FC16); nothing else goes on the wire, so
every PLC that exposes holding registers will do. The driver turns the command bits into
events, does the four-phase handshake itself and watches the PLC's heartbeat. It knows no
cell states: `state` and `status` are numbers the runtime hands it.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import structlog

from cellctl.config import PlcConfig
from cellctl.contract import (
    ALL_COMMANDS,
    CLOSED_LOOP_BLOCK_SIZE,
    CLOSED_LOOP_SCALE,
    COMMAND_BLOCK_SIZE,
    MOTION_SCALE,
    REG_ACHIEVED_MM,
    REG_CYCLE_COUNT,
    REG_FAULT_CODE,
    REG_LAST_MOTION,
    REG_PC_HEARTBEAT,
    REG_STATE,
    REG_STATUS,
    SAFETY_NONE,
    Command,
    Safety,
)
from cellctl.io import modbus_link, plc_health
from cellctl.io.backoff import Backoff
from cellctl.io.modbus_link import ModbusLinkError
from cellctl.io.plc_health import (
    HealthEvent,
    HealthLimits,
    Input,
    LinkHealth,
    LinkState,
    PlcLost,
    PlcRestored,
)
from cellctl.transform import Oat

log = structlog.get_logger()

# the two members the poll uses, as module names (cheaper than Enum class attributes in
# Python 3.11; plc_health does the same)
_READ, _HEALTHY = Input.READ, LinkState.HEALTHY
#: while waiting out a reconnect backoff, the poll loop counts a turn this often (s)
BACKOFF_TICK = 0.25


def _to_int16(value: float, scale: float) -> int:
    """Scale, round and saturate to a signed 16-bit value, returned as its register word."""
    counts = max(-32768, min(32767, round(value * scale)))
    return counts & 0xFFFF


def _from_int16(word: int, scale: float) -> float:
    return (word - 0x10000 if word & 0x8000 else word) / scale


def _to_uint16(value: float, scale: float) -> int:
    """Scale, round and saturate to an unsigned 16-bit value (NaN or negative: 0)."""
    if not value > 0:
        return 0
    return min(0xFFFF, round(value * scale)) if math.isfinite(value) else 0xFFFF


@dataclass(frozen=True)
class LoopFigures:
    """Registers 112-115 of a cell with tool markers: the last verification's achieved
    plate error, the last drift at home, the corrective moves of the current or last cycle."""

    achieved_mm: float = 0.0
    achieved_deg: float = 0.0
    drift_mm: float = 0.0
    corrections: int = 0

    def to_registers(self) -> list[int]:
        mm, deg, drift = CLOSED_LOOP_SCALE
        return [_to_uint16(self.achieved_mm, mm), _to_uint16(self.achieved_deg, deg),
                _to_uint16(self.drift_mm, drift), max(0, min(0xFFFF, self.corrections))]

    @classmethod
    def from_registers(cls, words: Sequence[int]) -> LoopFigures:
        mm, deg, drift = CLOSED_LOOP_SCALE
        return cls(words[0] / mm, words[1] / deg, words[2] / drift, words[3])


@dataclass(frozen=True)
class StatusBlock:
    """What cellctl shows the PLC; `last_motion=None` (no motion yet) is written as zeros.
    `loop` is None in a cell without tool markers: the block stays 12 registers."""

    state: int = 0
    status: int = 0
    fault_code: int = 0
    cycle_count: int = 0
    last_motion: Oat | None = None
    loop: LoopFigures | None = None

    def __post_init__(self) -> None:
        for name in ("state", "status", "fault_code"):
            if not 0 <= getattr(self, name) <= 0xFFFF:
                raise ValueError(f"StatusBlock.{name} must be 0..65535, got {getattr(self, name)}")
        if self.cycle_count < 0:
            raise ValueError(f"StatusBlock.cycle_count must be >= 0, got {self.cycle_count}")
        if self.last_motion is not None and not all(map(math.isfinite, self.last_motion)):
            raise ValueError(f"StatusBlock.last_motion must be finite, got {self.last_motion}")

    def to_registers(self, pc_heartbeat: int, command_ack: int) -> list[int]:
        """The whole status block (12 registers, 16 with `loop`) as written with FC16."""
        motion = self.last_motion or Oat(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        loop = [] if self.loop is None else self.loop.to_registers()
        return [
            int(self.state),
            int(self.status),
            int(self.fault_code),
            pc_heartbeat & 0xFFFF,
            self.cycle_count & 0xFFFF,
            command_ack & 0xFFFF,
            *(_to_int16(v, s) for v, s in zip(motion, MOTION_SCALE, strict=True)),
            *loop,
        ]

    @classmethod
    def from_registers(cls, regs: Sequence[int]) -> StatusBlock:
        """Decode a status block as the PLC reads it (heartbeat and ack are not part of it);
        16 registers carry the closed loop's figures."""
        words = regs[REG_LAST_MOTION : REG_LAST_MOTION + 6]
        loop = (LoopFigures.from_registers(regs[REG_ACHIEVED_MM:CLOSED_LOOP_BLOCK_SIZE])
                if len(regs) >= CLOSED_LOOP_BLOCK_SIZE else None)
        return cls(
            state=regs[REG_STATE],
            status=regs[REG_STATUS],
            fault_code=regs[REG_FAULT_CODE],
            cycle_count=regs[REG_CYCLE_COUNT],
            last_motion=Oat(*(_from_int16(w, s) for w, s in zip(words, MOTION_SCALE, strict=True))),
            loop=loop,
        )


@dataclass(frozen=True)
class CommandEdge:
    """A command bit went 0 -> 1 (already acknowledged); valve code and safety of that poll."""

    command: Command
    valve_code: int
    safety: Safety
    t: float


@dataclass(frozen=True)
class SafetyChanged:
    safety: Safety
    previous: Safety
    t: float


PlcEvent = CommandEdge | SafetyChanged | PlcLost | PlcRestored


class PlcLink(Protocol):
    """What the poll needs of a Modbus connection (`modbus_link.ModbusLink`): blocking
    requests, one at a time; a failed one raises ModbusLinkError and the link is dropped."""

    def read_holding_registers(self, address: int, count: int) -> list[int]: ...
    def write_registers(self, address: int, values: Sequence[int]) -> None: ...
    def close(self) -> None: ...


#: opens a link to the PLC of a config (`where` names it in errors); raises OSError
OpenLink = Callable[[PlcConfig, str], PlcLink]


class _LinkError(Exception):
    """A failed request or connection attempt; the reason goes into PlcLost."""


class PlcClient:
    """Polls the PLC, emits `PlcEvent`s on `events`, writes the status block back.

    The poll runs in a thread of its own with blocking Modbus transactions
    (cellctl.io.modbus_link): 50 polls a second through the event loop cost more CPU than
    the whole rest of the idle controller. The loop sees the driver through attributes the
    thread replaces whole and through `events`, which reach the loop that called `start()`
    in the order they were emitted. The link's health is one `LinkState`
    (cellctl.io.plc_health), changed only by `plc_health.step` under one lock, by the poll
    thread (each reading, each failure) and by a health watch on the loop that does not
    trust the thread: `connected` and `safety` go false the moment the last heartbeat change
    seen is older than the watchdog, and a poll thread that stops making progress is a
    PlcLost.

    `open_link` and `clock` are what the driver needs of the world: a Modbus connection
    (the real one by default) and monotonic seconds (`time.monotonic`), for every time
    reading the driver takes.
    """

    def __init__(self, cfg: PlcConfig, *, open_link: OpenLink = modbus_link.open_link,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.events: asyncio.Queue[PlcEvent] = asyncio.Queue()
        #: recent poll round trips (read + write, seconds), for diagnostics and bench/io.py
        self.round_trips: deque[float] = deque(maxlen=1000)
        #: turns of the poll loop: polls, connection attempts, and every BACKOFF_TICK of a
        #: reconnect backoff. It stops only when the loop hangs (the systemd watchdog's cue)
        self.polls = 0
        #: pc_heartbeat slots skipped since start: polls that overran `poll_period` (each
        #: full period overrun is one increment the PLC did not see)
        self.missed_heartbeats = 0
        self._open_link = open_link
        self._clock = clock
        self._limits = HealthLimits.from_config(cfg)
        self._status = StatusBlock()
        self._written: tuple[StatusBlock, int] | None = None  # (status, ack) last written
        self._pc_heartbeat = 0
        self._ack = 0
        self._prev_cmd = 0  # command bits of the previous poll
        self._valve_code = 0
        #: the health and the safety shown while HEALTHY (reported by the last
        #: SafetyChanged): changed by the poll thread and the loop's health watch, under it
        self._health_lock = threading.Lock()
        self._health = plc_health.starting(clock(), self._limits)
        self._shown_safety = SAFETY_NONE
        self._backoff = Backoff(cfg.reconnect_min, cfg.reconnect_max)
        self._link: PlcLink | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._watch: asyncio.TimerHandle | None = None
        self._closing = threading.Event()

    @property
    def where(self) -> str:
        c = self.cfg
        if c.transport == "tcp":
            return f"modbus tcp {c.host}:{c.port} unit {c.unit_id}"
        line = f"{c.baudrate} {c.bytesize}{c.parity}{c.stopbits}"
        return f"modbus rtu {c.serial_port} {line} unit {c.unit_id}"

    @property
    def link_state(self) -> LinkState:
        """The link's state now (docs/plc.md, "Link states"); STALE is the clock's verdict."""
        return self._health.at(self._clock())

    @property
    def safety(self) -> Safety:
        """Latest safety bits; all false while the PLC is lost or its reading is stale."""
        return self._shown_safety if self.connected else SAFETY_NONE

    @property
    def valve_code(self) -> int:
        return self._valve_code

    @property
    def connected(self) -> bool:
        """Link up and the PLC heartbeat seen changing within the watchdog, now."""
        return self.link_state is LinkState.HEALTHY

    async def start(self) -> None:
        """Start polling; PlcLost follows if the PLC is not healthy within the watchdog."""
        self._loop = asyncio.get_running_loop()
        now = self._clock()
        with self._health_lock:
            self._health = plc_health.starting(now, self._limits)
        self._schedule_watch(now)
        self._thread = threading.Thread(target=self._thread_main, name="plc-poll", daemon=True)
        self._thread.start()

    async def close(self) -> None:
        """Stop polling and drop the link (no PlcLost for a deliberate close).

        CLOSED at once: nothing is emitted from here on. Waits for the poll in flight
        (bounded by its request timeouts) and its sleep.
        """
        self._closing.set()
        self._change(Input.CLOSE, self._clock())
        if self._watch is not None:
            self._watch.cancel()
            self._watch = None
        thread, self._thread = self._thread, None
        if thread is not None:
            give_up = self._clock() + 2 * self._limits.max_poll_time
            while thread.is_alive() and self._clock() < give_up:
                await asyncio.sleep(0.005)
            if thread.is_alive():
                log.error("plc_poll_thread_hangs", where=self.where)

    async def next_event(self) -> PlcEvent:
        return await self.events.get()

    def set_status(self, status: StatusBlock) -> None:
        """Show this to the PLC; written at the next poll if it differs from what is there."""
        self._status = status

    # -- the health watch (event loop) ----------------------------------------------------

    def _watch_health(self) -> None:
        """What the poll thread cannot report itself: no healthy PLC after start, or a poll
        thread stuck (a live one sees a stale heartbeat well within the max poll time)."""
        now = self._clock()
        try:
            self._change(Input.WATCH, now)
        finally:
            self._schedule_watch(now)

    def _schedule_watch(self, now: float) -> None:
        delay = plc_health.watch_delay(self._health, now, self._limits)
        if delay is not None and self._loop is not None:
            self._watch = self._loop.call_later(delay, self._watch_health)

    # -- the poll thread ------------------------------------------------------------------

    def _thread_main(self) -> None:
        """The poll never ends but on close: a failure outside a poll (a bug, a log that
        raises) is a lost PLC, then the loop starts again after the longest backoff."""
        while not self._closing.is_set():
            try:
                self._run()
            except Exception as err:
                with contextlib.suppress(Exception):
                    log.exception("plc_poll_failed", where=self.where)
                self._drop_link()
                with contextlib.suppress(Exception):  # its log line may fail too
                    self._change(Input.CRASHED, self._clock(),
                                 f"internal error in the PLC driver: {err!r}")
                with contextlib.suppress(Exception):
                    self._wait_backoff(self.cfg.reconnect_max)  # counts turns: no watchdog kill

    def _run(self) -> None:
        while not self._closing.is_set():
            try:
                self._connect()
                self._poll_forever()
            except _LinkError as err:
                self._link_down(str(err))
            except Exception as err:  # a driver bug must still read as a lost PLC, not a hang
                log.exception("plc_driver_error", where=self.where)
                self._link_down(f"internal error in the PLC driver: {err!r}")
            finally:
                self._drop_link()
            self._wait_backoff(self._backoff.next_delay())

    def _wait_backoff(self, seconds: float) -> None:
        """Wait before reconnecting: a lost PLC is a handled fault, so this counts as turns.
        The wait is on the closing event, so that close() does not wait it out."""
        end = self._clock() + seconds
        while not self._closing.is_set():
            left = end - self._clock()
            if left <= 0:
                return
            self._closing.wait(min(left, BACKOFF_TICK))
            self.polls += 1

    def _connect(self) -> None:
        self.polls += 1
        try:
            self._link = self._open_link(self.cfg, self.where)
        except OSError as err:
            raise _LinkError(f"cannot connect to {self.where}: {err}") from None
        log.debug("plc_connected", where=self.where)
        self._ack = 0
        self._written = None  # rewrite the whole block, clearing a stale ack
        self._change(Input.OPENED, self._clock())

    def _drop_link(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            with contextlib.suppress(OSError):  # an unplugged USB adapter may refuse close()
                link.close()

    def _poll_forever(self) -> None:
        due = self._clock()
        while not self._closing.is_set():
            self._poll()
            due += self.cfg.poll_period
            now = self._clock()
            if due < now:  # overran: keep the period, skip the missed slots
                self.missed_heartbeats += 1 + int((now - due) / self.cfg.poll_period)
                due = now
            # a plain sleep, short (one poll period): at 50 Hz threading.Event.wait costs a
            # third of a percent of a core more (bench/cycle.py, 2-core reference VM)
            time.sleep(due - now)

    def _poll(self) -> None:
        t0 = self._clock()  # the PLC sampled its registers after this
        command, safety_word, valve_code, heartbeat = self._read()
        t = self._clock()
        self._valve_code = valve_code
        safety = Safety.from_register(safety_word)
        bits = command & ALL_COMMANDS
        # Edges count only while healthy, against the previous poll. Healthy needs a heartbeat
        # change after (re)connect or a loss, so two readings at least: a bit high at
        # connect, or one that rose while the PLC was lost, has been seen and counts only
        # after it was seen at 0.
        taken = 0
        with self._health_lock:
            health = self._step(_READ, t0, heartbeat=heartbeat)
            if health.state is _HEALTHY:
                if safety != self._shown_safety:
                    previous, self._shown_safety = self._shown_safety, safety  # before the
                    self._emit(SafetyChanged(safety, previous, t))  # event: the loop may read it
                taken = bits & ~self._prev_cmd
                for cmd in Command if taken else ():
                    if taken & cmd:
                        self._emit(CommandEdge(cmd, valve_code, safety, t))
        if health.event is not None:
            self._after(health.event)
        self._ack |= taken  # the edges are the consumer's to log, in the order it takes them
        self._prev_cmd = bits
        self._ack &= bits  # the PLC dropped its bit: drop the ack (phase four)
        self._pc_heartbeat = (self._pc_heartbeat + 1) & 0xFFFF
        self._write()
        self.round_trips.append(self._clock() - t0)
        self.polls += 1

    def _read(self) -> list[int]:
        try:
            return self._live_link().read_holding_registers(
                self.cfg.command_base, COMMAND_BLOCK_SIZE)
        except ModbusLinkError as err:
            raise _LinkError(str(err)) from None

    def _write(self) -> None:
        wanted = (self._status, self._ack)
        if wanted != self._written:
            address = self.cfg.status_base
            values = self._status.to_registers(self._pc_heartbeat, self._ack)
        else:
            address = self.cfg.status_base + REG_PC_HEARTBEAT
            values = [self._pc_heartbeat]
        try:
            self._live_link().write_registers(address, values)
        except ModbusLinkError as err:
            raise _LinkError(str(err)) from None
        self._written = wanted

    def _live_link(self) -> PlcLink:
        if self._link is None:
            raise _LinkError(f"connection to {self.where} closed")
        return self._link

    # -- health changes (poll thread and health watch) ------------------------------------

    def _link_down(self, reason: str) -> None:
        if self._change(Input.FAILED, self._clock(), reason) is None:
            log.debug("plc_link_down", reason=reason, where=self.where)

    def _change(self, what: Input, now: float, reason: str = "") -> HealthEvent | None:
        """One health change outside a poll; returns the event it emitted."""
        with self._health_lock:
            event = self._step(what, now, reason=reason).event
        if event is not None:
            self._after(event)
        return event

    def _step(self, what: Input, now: float, heartbeat: int = 0,
              reason: str = "") -> LinkHealth:
        """The one place the health changes; the lock is held. Its event is emitted under
        the lock, so that events keep the order of the changes they report."""
        health = plc_health.step(self._health, what, now, self._limits, heartbeat, reason)
        self._health = health
        if health.state is not _HEALTHY:
            self._shown_safety = SAFETY_NONE  # the next PlcRestored is followed by the bits
        if health.event is not None:
            self._emit(health.event)
        return health

    def _after(self, event: HealthEvent) -> None:
        """What follows a health event, outside the lock (a log may block)."""
        if isinstance(event, PlcRestored):
            self._backoff.reset()  # poll thread only: a PLC is restored by a reading
            log.info("plc_restored", where=self.where)
        else:
            log.warning("plc_lost", reason=event.reason, where=self.where)

    def _emit(self, event: PlcEvent) -> None:
        """Hand the event to the loop (the health gates it: nothing once CLOSED)."""
        if self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop is already closed
                self._loop.call_soon_threadsafe(self.events.put_nowait, event)
