"""The supervisor: the runtime's long-lived tasks, the systemd watchdog, the robot link.

A runtime task must run until `stop()`: one that ends is reported (`on_dead`, which the
core makes a fault: STOP, INTERNAL) and starves the watchdog, so that systemd restarts a
cell that cannot react. The watchdog is fed only while the PLC poll loop advances. A lost
robot link is retried with backoff; `on_relinked` lets the core decide what the robot
hears first. It knows no states: the core tells it what a death or a relink means.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine
from typing import Any, Protocol

import structlog

from cellctl.faults import CellFault
from cellctl.io.backoff import Backoff
from cellctl.systemd import WatchdogFeeder

log = structlog.get_logger()

#: the supervision loop's longest period; it looks at the PLC poll loop 4 times per
#: watchdog ping period (WatchdogSec / 2), so that no ping window is missed
SUPERVISE_PERIOD = 0.25


class PollCounter(Protocol):
    """What the watchdog needs of `PlcClient`: a counter of poll loop progress."""

    @property
    def polls(self) -> int: ...


class Relinkable(Protocol):
    """What the link keeper needs of `RobotClient`."""

    backoff: Backoff

    async def connect(self) -> None: ...
    @property
    def endpoint(self) -> str: ...


class Supervisor:
    """Starts, watches and stops the runtime's tasks; feeds the watchdog; relinks the robot."""

    def __init__(self, plc: PollCounter, robot: Relinkable, *,
                 watchdog: WatchdogFeeder | None, on_dead: Callable[[str], None],
                 on_relinked: Callable[[], None]) -> None:
        self.plc, self.robot, self.watchdog = plc, robot, watchdog
        self.on_dead, self.on_relinked = on_dead, on_relinked
        #: the name of the first task that ended (the watchdog starves from then on)
        self.dead_task: str | None = None
        self._robot_down = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._stopping = False

    def start(self, tasks: dict[str, Coroutine[Any, Any, None]]) -> None:
        """Run the core's `tasks` (by name) and the supervisor's own."""
        loop = asyncio.get_running_loop()
        own: dict[str, Coroutine[Any, Any, None]] = {"cell-robot-link": self._keep_robot_link()}
        if self.watchdog is not None and self.watchdog.interval is not None:
            period = min(SUPERVISE_PERIOD, self.watchdog.interval / 8)
            own["cell-supervise"] = self._feed_watchdog(self.watchdog, period)
        for name, coro in {**tasks, **own}.items():
            task = loop.create_task(coro, name=name)
            task.add_done_callback(self._task_ended)
            self._tasks.append(task)

    async def stop(self) -> None:
        """Cancel every task and wait for them (an end now is no death)."""
        self._stopping = True
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    def robot_lost(self) -> None:
        """The robot link is down: the link keeper reconnects it."""
        self._robot_down.set()

    def _task_ended(self, task: asyncio.Task[None]) -> None:
        if self._stopping or task.cancelled():
            return
        err = task.exception()
        self.dead_task = task.get_name()
        log.error("runtime_task_ended", task=self.dead_task, error=repr(err))
        self.on_dead(f"{self.dead_task} ended: {err!r}")

    async def _feed_watchdog(self, watchdog: WatchdogFeeder, period: float) -> None:
        """Feed the watchdog only while the PLC poll loop advances (polls, reconnect
        attempts and backoff all count) and every runtime task lives: a hung loop, a poll
        thread stuck in a request or a dead task starves it."""
        polls = self.plc.polls
        while True:
            await asyncio.sleep(period)
            if self.dead_task is None and self.plc.polls != polls:
                polls = self.plc.polls
                watchdog.progress()

    async def _keep_robot_link(self) -> None:
        """Reconnect a lost robot link with backoff (the fault it caused stays until RESET)."""
        while True:
            await self._robot_down.wait()
            try:
                await self.robot.connect()
            except CellFault as err:
                log.debug("robot_reconnect_failed", reason=err.reason)
                await asyncio.sleep(self.robot.backoff.next_delay())
                continue
            self._robot_down.clear()
            log.info("robot_reconnected", endpoint=self.robot.endpoint)
            self.on_relinked()
