"""`cellctl replay FILES|DIR...`: audit recordings, one line per cycle, each re-verified.

Every cycle is solved again from its recorded frames, recipe and calibration with the
config the cell ran with, and compared with the motion sent (1e-6 mm / deg); a faulted
cycle must fault again with the same code. Exit 0 when everything verifies, 1 when any
cycle does not or any data are unreadable, 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from cellctl.audit.replay import Filters, expand_paths, replay, table, to_csv, to_json, totals


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser("replay", help="audit and re-verify recorded cycles",
                                   description=__doc__)
    parser.add_argument("paths", nargs="+", type=Path, metavar="FILE|DIR",
                        help="recordings, or directories of them")
    parser.add_argument("--since", type=_when, metavar="TIME",
                        help="only cycles started at or after TIME (ISO 8601; local if no zone)")
    parser.add_argument("--until", type=_when, metavar="TIME",
                        help="only cycles started before TIME")
    parser.add_argument("--valve", type=int, metavar="CODE", help="only this valve code")
    parser.add_argument("--faults-only", action="store_true", help="only cycles that did not "
                        "end ok")
    parser.add_argument("--full", action="store_true",
                        help="re-run labelling on every cycle (slower; see docs/audits.md)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the audit as JSON "
                        "('-': stdout, instead of the table)")
    parser.add_argument("--csv", type=Path, metavar="FILE", help="write the audit as CSV "
                        "('-': stdout, instead of the table)")
    parser.set_defaults(func=run)


def _when(text: str) -> float:
    try:
        return datetime.fromisoformat(text).timestamp()
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an ISO 8601 time (e.g. 2025-03-01 or 2025-03-01T14:30)") from None


class _Progress:
    """A one-line progress indication on stderr, on a terminal only, at most 4 times a second."""

    def __init__(self) -> None:
        self.shown = 0.0

    def __call__(self, index: int, files: int, cycles: int) -> None:
        now = time.monotonic()
        if now - self.shown >= 0.25:
            self.shown = now
            print(f"\rreplay: file {index + 1}/{files}, {cycles} cycles", end="",
                  file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.shown:
            print("\r\033[K", end="", file=sys.stderr, flush=True)


def _write(target: Path, text: str) -> None:
    if str(target) == "-":
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
    else:
        target.write_text(text, encoding="utf-8")


def run(args: argparse.Namespace) -> int:
    paths = expand_paths(args.paths)
    missing = [p for p in paths if not p.is_file()]
    if missing or not paths:
        for p in missing:
            print(f"replay: {p}: no such file", file=sys.stderr)
        if not paths:
            print("replay: no recordings found", file=sys.stderr)
        return 1
    progress = _Progress() if sys.stderr.isatty() else None
    filters = Filters(since=args.since, until=args.until, valve=args.valve,
                      faults_only=args.faults_only)
    result = replay(paths, filters, full=args.full, progress=progress)
    if progress is not None:
        progress.done()
    to_stdout = "-" in (str(args.json), str(args.csv))
    if args.json is not None:
        _write(args.json, to_json(result))
    if args.csv is not None:
        _write(args.csv, to_csv(result))
    if not to_stdout:
        print(table(result))
    print("\n".join(totals(result)), file=sys.stderr if to_stdout else sys.stdout)
    return 0 if result.ok else 1
