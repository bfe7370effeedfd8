"""`cellctl run --config FILE`: run the cell controller (what the systemd unit starts).

A config that does not validate is refused whole (exit 2, every problem printed): the
cell never runs on half a config. systemd: READY once the drivers are up, WATCHDOG only
while the PLC poll loop advances, STATUS on every change of the status block, STOPPING on
SIGTERM. SIGTERM / SIGINT stop a moving robot, close the recording and exit 0.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from typing import Any

import structlog

from cellctl.commands import load_config_or_explain
from cellctl.io.plc_modbus import StatusBlock
from cellctl.logs import LOG_LEVELS, configure_logging
from cellctl.runtime import CellRuntime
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
        args.config, "cellctl run: refusing to start, {path} is not a valid cell config:",
        log_warnings=True)
    if cfg is None:
        return 2
    return asyncio.run(serve(cfg))


def status_text(block: StatusBlock) -> str:
    """The one-line `systemctl status` text of a status block."""
    text = f"{State(block.state).name}, {block.cycle_count} cycles"
    return text + (f", fault {block.fault_code}" if block.fault_code else "")


async def serve(cfg: Any) -> int:
    notifier = Notifier()
    feeder = WatchdogFeeder(notifier, watchdog_interval())
    state_dir, log_dir = service_paths(cfg)
    runtime = CellRuntime(cfg, state_dir=state_dir, log_dir=log_dir, watchdog=feeder,
                          on_status=lambda block: notifier.status(status_text(block)))
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    try:
        await runtime.start()
    except OSError as err:  # e.g. the log directory cannot be written
        log.error("start_failed", error=str(err))
        what = f"{err.filename}: {err.strerror}" if err.filename else str(err)
        print(f"cellctl run: cannot start: {what} (cell.state_dir and cell.log_dir must be "
              "directories cellctl can write)", file=sys.stderr)
        await runtime.close()
        return 1
    notifier.ready(status_text(runtime.status))
    watchdog = loop.create_task(feeder.run(), name="cell-watchdog")
    log.info("running", config=str(cfg.source.path if cfg.source else "<config>"),
             state_dir=str(state_dir), log_dir=str(log_dir))
    await stop.wait()
    log.info("stopping", reason="signal")
    notifier.stopping("stopping: robot stop, closing the recording")
    await runtime.close()
    watchdog.cancel()
    notifier.close()
    return 0
