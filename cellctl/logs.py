"""structlog set-up: JSON lines when not on a terminal (the service), readable on one.

`add_processor` hooks extra processors into the chain at run time (before rendering):
the runtime adds the current cycle id to every line and copies every line into the
recording's /log topic this way, and takes both out again when it closes.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Callable, MutableMapping
from typing import Any, TextIO

import structlog
from structlog.typing import Processor

#: the levels `--log-level` takes
LOG_LEVELS = ("debug", "info", "warning", "error")
#: a processor that hands the event dict on (the renderer comes later)
EventProcessor = Callable[[Any, str, MutableMapping[str, Any]], MutableMapping[str, Any]]
#: the processors added with `add_processor`, in order (a tuple: swapped, never mutated,
#: so a thread that logs meanwhile sees either the old or the new chain)
_extra: tuple[EventProcessor, ...] = ()


def _run_extra(logger: Any, method: str,
               event_dict: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
    for processor in _extra:
        event_dict = processor(logger, method, event_dict)
    return event_dict


def add_processor(processor: EventProcessor) -> Callable[[], None]:
    """Run `processor` on every log event from now on, after the ones added before it;
    returns the function that removes it. Works with any structlog configuration (the
    hook goes in before the renderer when `configure_logging` did not put it there)."""
    global _extra
    _extra = (*_extra, processor)
    chain = list(structlog.get_config()["processors"])
    if _run_extra not in chain:
        structlog.configure(processors=[*chain[:-1], _run_extra, *chain[-1:]])

    def remove() -> None:
        global _extra
        _extra = tuple(p for p in _extra if p is not processor)

    return remove


class _Unfailing:
    """The stream under structlog: a line that cannot be written (stdout closed, journald
    gone: EPIPE) is lost, and never raised into the control code that logged it."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except (OSError, ValueError):  # ValueError: write to a closed file
            return 0

    def flush(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            self._stream.flush()


def configure_logging(
    level: str = "info", json: bool | None = None, stream: TextIO | None = None
) -> None:
    """Configure structlog once for the process; `json=None` picks by whether stdout is a tty.
    The readable renderer has no colours when NO_COLOR is set (https://no-color.org)."""
    if level not in LOG_LEVELS:
        raise ValueError(f"log level {level!r}: expected one of {', '.join(LOG_LEVELS)}")
    out = stream or sys.stdout
    if json is None:
        json = not out.isatty()
    processors: list[Processor] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.StackInfoRenderer(),
        structlog.processors.format_exc_info,
        _run_extra,  # after the traceback is text, so the recording gets it too
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    renderer: Processor = (
        structlog.processors.JSONRenderer() if json
        else structlog.dev.ConsoleRenderer(colors=not os.environ.get("NO_COLOR"))
    )
    # pymodbus (the simulator's server; the driver uses its CRC) logs through stdlib
    # logging; the PLC driver reports link loss and recovery itself, as structured events.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    structlog.configure(
        processors=[*processors, renderer],
        wrapper_class=structlog.make_filtering_bound_logger(getattr(logging, level.upper())),
        logger_factory=structlog.PrintLoggerFactory(_Unfailing(out)),  # type: ignore[arg-type]
        cache_logger_on_first_use=False,
    )
