"""`cellctl run --config FILE`: run the cell controller (what the systemd unit starts).

A config that does not validate is refused whole (exit 2, every problem printed): the
cell never runs on half a config. systemd: READY once the drivers are up, WATCHDOG only
while the PLC poll loop advances, STATUS on every change of the status block, STOPPING on
SIGTERM, after the last WATCHDOG. SIGTERM / SIGINT stop a moving robot, close the
recording and exit 0. SIGHUP (`systemctl reload`) reads the recipe table again and puts it
in force between cycles (RELOADING, then READY); other changed keys need a restart.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
from typing import Any

import structlog

from cellctl.commands import load_config_or_explain
from cellctl.config import layout_warnings
from cellctl.io.plc_modbus import StatusBlock
from cellctl.live import ListenError
from cellctl.logs import LOG_LEVELS, configure_logging
from cellctl.runtime import CellRuntime, RecipeReloadResult
from cellctl.states import State
from cellctl.systemd import Notifier, WatchdogFeeder, service_paths, watchdog_interval

log = structlog.get_logger()

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, metavar="FILE", help="the cell TOML file")
    parser.add_argument("--log-level", default="info", choices=LOG_LEVELS,
                        help="log level (default info); JSON lines when stdout is not a tty")


def run(args: Any) -> int:
    configure_logging(args.log_level)
    cfg = load_config_or_explain(
        args.config, "cellctl run: refusing to start, {path} is not a valid cell config:")
    if cfg is None:
        return 2
    for warning in layout_warnings(cfg):
        log.warning("config_warning", path=str(cfg.source.path) if cfg.source else None,
                    warning=warning)
    return asyncio.run(serve(cfg))


def status_text(block: StatusBlock) -> str:
    """The one-line `systemctl status` text of a status block."""
    text = f"{State(block.state).name}, {block.cycle_count} cycles"
    return text + (f", fault {block.fault_code}" if block.fault_code else "")


def reload_text(result: RecipeReloadResult) -> str:
    """What `systemctl status` says after a reload, next to the status block's text."""
    table = f"recipes {result.recipes_sha256[:12]}"
    text = {"applied": f"{table} in force",
            "held": f"{table} in force after the cycle in progress",
            "unchanged": f"{table} unchanged",
            "refused": f"recipe reload refused ({len(result.problems)} errors), {table} kept",
            }[result.outcome]
    return text + (", restart needed for other keys" if result.restart_keys else "")


async def reload_on_request(runtime: CellRuntime, notifier: Notifier,
                            wanted: asyncio.Event) -> None:
    """Each SIGHUP: RELOADING, the recipe table read again, READY. Signals that come while
    a reload runs make one more reload (the file may have changed again)."""
    while True:
        await wanted.wait()
        wanted.clear()
        notifier.reloading("reloading the recipe table")
        try:
            result = await runtime.reload_recipes()
            note = reload_text(result)
        except Exception:  # a bug must not leave systemd waiting for READY, nor stop the cell
            log.exception("recipes_reload_failed")
            note = "recipe reload failed, see the journal"
        notifier.ready(f"{status_text(runtime.status)}; {note}")


async def serve(cfg: Any) -> int:
    notifier = Notifier()
    feeder = WatchdogFeeder(notifier, watchdog_interval())
    state_dir, log_dir = service_paths(cfg)
    runtime = CellRuntime(cfg, state_dir=state_dir, log_dir=log_dir, watchdog=feeder,
                          on_status=lambda block: notifier.status(status_text(block)))
    stop, reload_wanted = asyncio.Event(), asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    # from now on, not only once READY: an early SIGHUP must not kill the cell (its default)
    loop.add_signal_handler(signal.SIGHUP, reload_wanted.set)
    try:
        await runtime.start()
    except ListenError as err:  # a port in use: the message names the key (live.port...)
        log.error("start_failed", error=str(err))
        print(f"cellctl run: cannot start: {err}", file=sys.stderr)
        await runtime.close()
        return 1
    except OSError as err:  # e.g. the log directory cannot be written
        log.error("start_failed", error=str(err))
        what = f"{err.filename}: {err.strerror}" if err.filename else str(err)
        print(f"cellctl run: cannot start: {what} (cell.state_dir and cell.log_dir must be "
              "directories cellctl can write)", file=sys.stderr)
        await runtime.close()
        return 1
    notifier.ready(status_text(runtime.status))
    watchdog = loop.create_task(feeder.run(), name="cell-watchdog")
    reloader = loop.create_task(reload_on_request(runtime, notifier, reload_wanted),
                                name="cell-reload")
    log.info("running", config=str(cfg.source.path if cfg.source else "<config>"),
             state_dir=str(state_dir), log_dir=str(log_dir))
    await stop.wait()
    log.info("stopping", reason="signal")
    # no WATCHDOG=1 (nor a reload's READY=1) after STOPPING=1: systemd stops watching a
    # unit that is stopping, and the last word it hears is that the cell stops
    for task in (watchdog, reloader):
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    notifier.stopping("stopping: robot stop, closing the recording")
    await runtime.close()
    notifier.close()
    return 0
