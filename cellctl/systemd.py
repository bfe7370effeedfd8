"""systemd integration without libsystemd: sd_notify(3), the service watchdog, service dirs.

systemd passes everything through the environment: `NOTIFY_SOCKET` (an AF_UNIX
datagram socket, a path or `@abstract`), `WATCHDOG_USEC`/`WATCHDOG_PID`, and
`STATE_DIRECTORY`/`LOGS_DIRECTORY`. Outside systemd none of them is set and every
call here is a no-op, so `cellctl run` behaves the same from a terminal.
Nothing here raises into the control loop: a failed send is logged once and dropped.
"""

from __future__ import annotations

import asyncio
import os
import socket
import time
from collections.abc import Mapping
from pathlib import Path

import structlog

from cellctl.config import CellConfig

log = structlog.get_logger()


class Notifier:
    """Sends sd_notify(3) state lines to systemd; does nothing when `NOTIFY_SOCKET` is unset."""

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.address = env.get("NOTIFY_SOCKET", "")
        self._target: bytes | None = None
        self._sock: socket.socket | None = None
        self._failing = False
        #: messages that could not be sent (systemd gone, socket queue full, ...)
        self.dropped = 0
        if not self.address:
            return
        if self.address[0] not in "/@":
            # e.g. "vsock:..." (systemd >= 254, VMs only): not needed on a cell PC
            log.warning("sd_notify_unsupported_address", address=self.address)
            return
        path = os.fsencode(self.address)
        self._target = b"\0" + path[1:] if path.startswith(b"@") else path
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.setblocking(False)  # never stall the control loop on a full queue

    @property
    def enabled(self) -> bool:
        """True when running under systemd with a usable notify socket."""
        return self._sock is not None

    def ready(self, status: str | None = None) -> bool:
        """Start-up (drivers up) or a reload finished: systemd considers the unit active."""
        return self._send({"READY": "1", "STATUS": status})

    def stopping(self, status: str | None = None) -> bool:
        """Shutdown has begun (on SIGTERM), so systemd shows `deactivating`."""
        return self._send({"STOPPING": "1", "STATUS": status})

    def reloading(self, status: str | None = None) -> bool:
        """A reload has begun (SIGHUP); `ready()` says it is done. MONOTONIC_USEC is
        CLOCK_MONOTONIC in us, as sd_notify(3) asks: systemd >= 253 (`Type=notify-reload`)
        matches the reload to its signal by it, older ones ignore it."""
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self._send({"RELOADING": "1", "MONOTONIC_USEC": str(usec), "STATUS": status})

    def status(self, text: str) -> bool:
        """Free-form one-line status shown by `systemctl status cellctl`."""
        return self._send({"STATUS": text})

    def watchdog(self) -> bool:
        """Keep-alive ping; send it through `WatchdogFeeder`, not directly."""
        return self._send({"WATCHDOG": "1"})

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _send(self, fields: Mapping[str, str | None]) -> bool:
        """One datagram of `KEY=value` lines; True when systemd got it (False when disabled)."""
        if self._sock is None or self._target is None:
            return False
        # a newline inside a value would start a new (forged) assignment
        lines = [f"{k}={' '.join(v.splitlines())}" for k, v in fields.items() if v is not None]
        try:
            self._sock.sendto("\n".join(lines).encode("utf-8", "replace"), self._target)
        except OSError as err:
            self.dropped += 1
            if not self._failing:
                self._failing = True
                log.warning("sd_notify_failed", address=self.address, error=str(err))
            return False
        if self._failing:
            self._failing = False
            log.info("sd_notify_recovered", address=self.address, dropped=self.dropped)
        return True


def watchdog_interval(environ: Mapping[str, str] | None = None) -> float | None:
    """The watchdog timeout in seconds systemd enforces on this process, or None.

    Same rule as sd_watchdog_enabled(3): `WATCHDOG_USEC` > 0, and when
    `WATCHDOG_PID` is set it must be our pid (a child must not feed its parent's watchdog).
    """
    env = os.environ if environ is None else environ
    raw = env.get("WATCHDOG_USEC")
    if not raw:
        return None
    pid = env.get("WATCHDOG_PID")
    try:
        usec = int(raw)
        if pid and int(pid) != os.getpid():
            return None
    except ValueError:
        log.warning("watchdog_env_invalid", WATCHDOG_USEC=raw, WATCHDOG_PID=pid)
        return None
    if usec <= 0:
        log.warning("watchdog_env_invalid", WATCHDOG_USEC=raw, WATCHDOG_PID=pid)
        return None
    return usec / 1e6


class WatchdogFeeder:
    """Pings the watchdog every `interval / 2` only if the control loop called `progress()`.

    A hung event loop, or a PLC poll thread stuck in a request, then stops the pings and
    systemd kills and restarts the service after `WatchdogSec`. With `interval`
    None (no watchdog) `run()` returns at once and `progress()` costs one store.
    """

    def __init__(self, notifier: Notifier, interval: float | None) -> None:
        if interval is not None and interval <= 0:
            raise ValueError(f"watchdog interval must be > 0 s, got {interval}")
        self.notifier = notifier
        self.interval = interval
        self._progressed = False

    def progress(self) -> None:
        """Called by the poll loop at every iteration: 'I am still turning'."""
        self._progressed = True

    async def run(self) -> None:
        """Ping task; run it next to the poll loop and cancel it on shutdown."""
        if self.interval is None or not self.notifier.enabled:
            return
        period = self.interval / 2
        stalled = False
        while True:
            await asyncio.sleep(period)
            if self._progressed:
                self._progressed = False
                self.notifier.watchdog()
                if stalled:
                    stalled = False
                    log.info("watchdog_resumed")
            elif not stalled:
                stalled = True
                log.error("watchdog_withheld", reason="control loop made no progress",
                          no_progress_for_s=period, watchdog_s=self.interval)


def service_paths(cfg: CellConfig, environ: Mapping[str, str] | None = None) -> tuple[Path, Path]:
    """`(state_dir, log_dir)` for this run, honouring the directories systemd made for the unit.

    Absolute `cell.state_dir`/`cell.log_dir` are used as given. A relative one goes
    under `$STATE_DIRECTORY`/`$LOGS_DIRECTORY` (the first, if several) when systemd set
    them, because the config's own directory (/etc/cellctl) is read-only to the service;
    otherwise it resolves against the config file's directory (`CellConfig.state_path`).
    """
    env = os.environ if environ is None else environ

    def place(configured: str, variable: str, default: Path) -> Path:
        path = Path(configured).expanduser()
        base = env.get(variable, "").split(":")[0]
        return (Path(base) / path).absolute() if base and not path.is_absolute() else default

    return (
        place(cfg.cell.state_dir, "STATE_DIRECTORY", cfg.state_path),
        place(cfg.cell.log_dir, "LOGS_DIRECTORY", cfg.log_path),
    )
