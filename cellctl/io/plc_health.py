"""PLC link health: one state (`LinkState`) and one pure transition function (`step`).

The poll thread (every reading, every failure) and the health watch on the event loop (the
clock) both change the link's health. Each change is one call of `step` under the driver's
lock: the old health, what happened, the clock reading in, the new health and the one event
to emit (`PlcLost` or `PlcRestored`, or none) out. No I/O and no clock of its own, so every
state against every input is a table test (tests/test_plc.py), and the table in docs/plc.md
("Link states") is printed by this module from `step` itself
(`python -m cellctl.io.plc_health`). asyncua's client link state is the model.
"""

from __future__ import annotations

import enum
import math
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from cellctl.config import PlcConfig
from cellctl.contract import REG_PLC_HEARTBEAT
from cellctl.io.modbus_link import REQUEST_SLACK


@dataclass(frozen=True)
class PlcLost:
    """The link failed or the PLC heartbeat went stale; safety reads all-false from now on."""

    reason: str
    t: float


@dataclass(frozen=True)
class PlcRestored:
    """Link up and PLC heartbeat moving (also sent the first time the PLC becomes healthy)."""

    t: float


HealthEvent = PlcLost | PlcRestored


class LinkState(enum.Enum):
    """Where the PLC link stands; only HEALTHY lets `connected` be true and safety through."""

    CONNECTING = "connecting"  # since start, nothing reported: no PLC seen healthy yet
    HEALTHY = "healthy"  # link up, the PLC heartbeat seen changing within the watchdog
    STALE = "stale"  # HEALTHY, but the last change seen is older than the watchdog, now
    LOST = "lost"  # PlcLost reported; no PLC reading since (link down, or loss just declared)
    RESYNC = "resync"  # PlcLost reported, read since: the heartbeat must be seen changing anew
    CLOSED = "closed"  # close() was called: nothing is emitted any more


class Input(enum.Enum):
    """What happened, as `step` is told it."""

    OPENED = "opened"  # a link was opened: no reading on it yet
    READ = "read"  # the command block was read (`heartbeat`: its PLC heartbeat word)
    FAILED = "failed"  # a request or a connection attempt failed (`reason`); link dropped
    CRASHED = "crashed"  # the poll thread failed outside a poll (`reason`); link dropped
    WATCH = "watch"  # the health watch looks at the clock
    CLOSE = "close"  # close() was called


@dataclass(frozen=True)
class HealthLimits:
    """The timings `step` judges by, fixed for a driver's life."""

    watchdog: float
    #: twice the longest a live poll thread takes to see what happened at an instant (its
    #: sleep, then a write and a read that each wait at most the request timeout)
    max_poll_time: float
    heartbeat_name: str
    not_changing: str = field(init=False)  # the reason, built once: READ is called 50 Hz

    def __post_init__(self) -> None:
        object.__setattr__(self, "not_changing", f"the {self.heartbeat_name} is not changing")

    @classmethod
    def from_config(cls, cfg: PlcConfig) -> HealthLimits:
        return cls(
            watchdog=cfg.watchdog,
            max_poll_time=2 * (cfg.poll_period + 2 * (cfg.request_timeout + REQUEST_SLACK)),
            heartbeat_name=f"PLC heartbeat (register {cfg.command_base + REG_PLC_HEARTBEAT})",
        )


class LinkHealth(NamedTuple):
    """The link's health after a step (a NamedTuple: built at most once a poll, cheaply).

    `heartbeat`: the last PLC heartbeat read on this link since it opened or since the loss
    (None: none yet). `deadline`: CONNECTING, the first-contact deadline (start + watchdog);
    HEALTHY, the last heartbeat change seen + watchdog (counted from when the request that
    saw it went out). `reason`: CONNECTING, why the PLC is not healthy yet (the text of the
    first-contact PlcLost). `event`: what this step emits.
    """

    state: LinkState
    heartbeat: int | None = None
    deadline: float = -math.inf
    reason: str = ""
    event: HealthEvent | None = None

    def at(self, now: float) -> LinkState:
        """The state as the clock sees it: HEALTHY is STALE past its deadline."""
        if self.state is _HEALTHY and now > self.deadline:
            return _STALE
        return self.state


def starting(now: float, limits: HealthLimits) -> LinkHealth:
    """The health at start(): the PLC must be healthy within the watchdog."""
    return LinkHealth(LinkState.CONNECTING, deadline=now + limits.watchdog,
                      reason="no connection attempt yet")


# The members as module names: in Python 3.11 an Enum class attribute costs three times a
# global lookup, and `step` runs at every poll (50 a second, all shift).
_CONNECTING, _HEALTHY, _STALE = LinkState.CONNECTING, LinkState.HEALTHY, LinkState.STALE
_LOST, _RESYNC, _CLOSED = LinkState.LOST, LinkState.RESYNC, LinkState.CLOSED
_OPENED, _READ, _CRASHED = Input.OPENED, Input.READ, Input.CRASHED
_WATCH, _CLOSE = Input.WATCH, Input.CLOSE
_CLOSED_HEALTH = LinkHealth(_CLOSED)
_LOST_HEALTH = LinkHealth(_LOST)


def step(health: LinkHealth, what: Input, now: float, limits: HealthLimits,
         heartbeat: int = 0, reason: str = "") -> LinkHealth:
    """The health after `what` happened at `now` (READ: `now` is when its request went out,
    the PLC sampled its registers after that). Never raises; CLOSED stays CLOSED."""
    state = health.at(now)
    if what is _READ and state is not _CLOSED:
        return _read(health, state, heartbeat, now, limits)
    if state is _CLOSED or what is _CLOSE:
        return _CLOSED_HEALTH
    if what is _OPENED:
        if state is _RESYNC or state is _LOST:
            return _LOST_HEALTH
        return health._replace(heartbeat=None, event=None)
    if what is _WATCH:
        if state is _CONNECTING and now >= health.deadline:
            return _lost(f"no healthy PLC within the watchdog after start: {health.reason}", now)
        if (state is _HEALTHY or state is _STALE) and now > health.deadline + limits.max_poll_time:
            return _lost(f"the PLC poll made no progress: {limits.heartbeat_name} not read for "
                         f"{now - health.deadline + limits.watchdog:.2f} s", now)
        return _quiet(health)
    # FAILED or CRASHED: the link is gone
    if state is _HEALTHY or state is _STALE:
        return _lost(reason, now)
    if state is _CONNECTING:
        if what is _CRASHED:
            return _lost(reason, now)
        return LinkHealth(_CONNECTING, deadline=health.deadline, reason=reason)
    return _LOST_HEALTH  # reported lost already: no second PlcLost


def _read(health: LinkHealth, state: LinkState, heartbeat: int, now: float,
          limits: HealthLimits) -> LinkHealth:
    changed = health.heartbeat is not None and heartbeat != health.heartbeat
    if state is _HEALTHY:
        if changed:
            return LinkHealth(_HEALTHY, heartbeat, now + limits.watchdog)
        if health.heartbeat is None or health.event is not None:
            return LinkHealth(_HEALTHY, heartbeat, health.deadline)
        return health  # the steady state between two heartbeat changes: nothing built
    if state is _STALE:
        if changed:  # it moved while this thread was held up past its freshness
            return _lost(f"{limits.heartbeat_name} not read for "
                         f"{now - health.deadline + limits.watchdog:.2f} s: the poll was "
                         "held up", now)
        return _lost(f"{limits.heartbeat_name} unchanged for more than {limits.watchdog} s",
                     now)
    if changed:  # CONNECTING or RESYNC
        return LinkHealth(_HEALTHY, heartbeat, now + limits.watchdog, event=PlcRestored(now))
    if state is _CONNECTING:
        if (heartbeat == health.heartbeat and health.reason is limits.not_changing
                and health.event is None):
            return health
        return LinkHealth(_CONNECTING, heartbeat, health.deadline, limits.not_changing)
    if state is _RESYNC and heartbeat == health.heartbeat and health.event is None:
        return health
    return LinkHealth(_RESYNC, heartbeat)  # LOST: this reading is the new baseline


def _lost(reason: str, now: float) -> LinkHealth:
    return LinkHealth(_LOST, event=PlcLost(reason, now))


def _quiet(health: LinkHealth) -> LinkHealth:
    return health if health.event is None else health._replace(event=None)


def watch_delay(health: LinkHealth, now: float, limits: HealthLimits) -> float | None:
    """Seconds until the health watch must look again (None: never, the driver is closed):
    when a live poll thread would have reported a stale heartbeat itself, or the
    first-contact deadline; otherwise (lost) every half watchdog."""
    if health.state is LinkState.CLOSED:
        return None
    if health.state is LinkState.HEALTHY:
        return max(health.deadline + limits.max_poll_time - now, 0.01)
    if health.state is LinkState.CONNECTING:
        return max(health.deadline - now, 0.001)
    return limits.watchdog / 2


# --- documentation, generated from `step` ----------------------------------------------------

#: the timings of the documented table: the defaults (watchdog 0.5 s, max poll time 0.92 s)
DOC_LIMITS = HealthLimits.from_config(PlcConfig())
_NOW = 100.0


class Case(NamedTuple):
    """One row of the transition table: a health, an input and the condition it stands for."""

    state: LinkState
    what: Input
    when: str
    health: LinkHealth
    kwargs: dict[str, Any]


def cases(limits: HealthLimits = DOC_LIMITS, now: float = _NOW) -> Iterator[Case]:
    """Every state against every input, one case for each condition `step` tells apart."""
    S = LinkState
    half = limits.watchdog / 2
    why = "<the last failure>"
    variants = {  # the first is the state's plain case; WATCH is told each of them
        S.CONNECTING: [("before the deadline", LinkHealth(S.CONNECTING, 7, now + 0.1, why)),
                       ("past the deadline", LinkHealth(S.CONNECTING, 7, now - 0.1, why))],
        S.HEALTHY: [("", LinkHealth(S.HEALTHY, 7, now + half))],
        S.STALE: [("a live poll may still see it", LinkHealth(S.HEALTHY, 7, now - half)),
                  ("stale longer than a live poll takes",
                   LinkHealth(S.HEALTHY, 7, now - half - limits.max_poll_time))],
        S.LOST: [("", LinkHealth(S.LOST))],
        S.RESYNC: [("", LinkHealth(S.RESYNC, 7))],
        S.CLOSED: [("", LinkHealth(S.CLOSED))],
    }
    for state, healths in variants.items():
        plain = healths[0][1]
        for what in Input:
            if what is Input.WATCH:
                for when, health in healths:
                    yield Case(state, what, when, health, {})
            elif what is Input.READ and plain.heartbeat is not None:
                yield Case(state, what, "heartbeat changed", plain, {"heartbeat": 8})
                yield Case(state, what, "heartbeat unchanged", plain, {"heartbeat": 7})
            elif what is Input.READ:
                yield Case(state, what, "", plain, {"heartbeat": 8})
            else:
                yield Case(state, what, "", plain, {"reason": "<the failure>"})


def table() -> str:
    """The transition table as markdown, each row computed by `step`."""
    out = ["| state | input | when | goes to | emits (reason texts: default timings) |",
           "|---|---|---|---|---|"]
    for case in cases():
        after = step(case.health, case.what, _NOW, DOC_LIMITS, **case.kwargs)
        went = after.at(_NOW)
        goes = "(stays)" if went is case.state else f"`{went.name}`"
        emits = ("" if after.event is None else "`PlcRestored`"
                 if isinstance(after.event, PlcRestored) else f'`PlcLost("{after.event.reason}")`')
        out.append(f"| `{case.state.name}` | `{case.what.name}` | {case.when} | {goes} | "
                   f"{emits} |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    sys.stdout.write(table())
