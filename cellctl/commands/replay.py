"""`cellctl replay FILES|DIR...`: audit recordings, one line per cycle, each re-verified.

Every cycle is solved again from its recorded frames, recipe and calibration with the
config the cell ran with, and compared with the motion sent (1e-6 mm / deg); a faulted
cycle must fault again with the same code. Exit 0 when everything verifies, 1 when any
cycle does not, any data are unreadable (an empty or damaged file is reported by name and
the other files are replayed all the same), a file is not a cellctl recording, one is a
recovered copy (unless --accept-recovered), or the hash chain is broken (a cycle or file
deleted, reordered or edited; a head signature that does not verify with --public-key),
2 on bad arguments (docs/audits.md).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

from cellctl.argtypes import positive_int
from cellctl.audit.replay import (
    Filters,
    ReplayResult,
    expand_paths,
    replay,
    table,
    to_csv,
    to_json,
    totals,
)
from cellctl.commands import recording_problem
from cellctl.record.trail import load_public_key

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_selection(parser)
    parser.add_argument("--faults-only", action="store_true", help="only cycles that did not "
                        "end ok")
    parser.add_argument("--full", action="store_true",
                        help="re-run labelling on every cycle (slower; see docs/audits.md)")
    parser.add_argument("--accept-recovered", action="store_true",
                        help="a copy made by cellctl recover does not fail the audit (its "
                        "damage is reported all the same)")
    parser.add_argument("--public-key", type=Path, metavar="FILE",
                        help="the cell's recording_key.pub.pem: check the chain heads' "
                        "signatures with it (without it: 'signature not checked')")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the audit as JSON "
                        "('-': stdout, instead of the table)")
    parser.add_argument("--csv", type=Path, metavar="FILE", help="write the audit as CSV "
                        "('-': stdout, instead of the table)")


def default_jobs() -> int:
    """The CPUs this process may use less one (the controller's), at least 1."""
    return max(1, len(os.sched_getaffinity(0)) - 1)


def add_selection(parser: argparse.ArgumentParser) -> None:
    """The recordings, the filters and --jobs: what replay, report and export share."""
    parser.add_argument("paths", nargs="+", type=Path, metavar="FILE|DIR",
                        help="recordings, or directories of them")
    parser.add_argument("--jobs", type=positive_int, default=default_jobs(), metavar="N",
                        help="verify files in N processes at a lower priority (default: the "
                             "CPU count less one, at least 1: %(default)s here)")
    parser.add_argument("--since", type=_when, metavar="TIME",
                        help="only cycles started at or after TIME (ISO 8601; local if no zone)")
    parser.add_argument("--until", type=_when, metavar="TIME",
                        help="only cycles started before TIME")
    parser.add_argument("--valve", type=int, metavar="CODE", help="only this valve code")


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


def output_problem(option: str, target: Path | None) -> str | None:
    """Why `--json`/`--csv` cannot be written, found before the audit runs (or None)."""
    if target is None or str(target) == "-":
        return None
    if target.is_dir():
        return f"{option} {target}: is a directory: give a file name"
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        return f"{option} {target}: the directory {parent} does not exist"
    if not os.access(parent, os.W_OK) or (target.exists() and not os.access(target, os.W_OK)):
        return f"{option} {target}: cannot write there (permission denied)"
    return None


def _error(args: argparse.Namespace, problems: list[str]) -> int:
    for problem in problems:
        print(f"cellctl replay: {problem}", file=sys.stderr)
    if str(args.json) == "-":
        print(json.dumps({"error": problems[0], "problems": problems}))
    return 1


def recordings(named: list[Path]) -> tuple[list[Path], list[str]]:
    """The recordings the command line names (directories expanded), or what is wrong.

    An empty or non-MCAP file among others is replayed with them (the audit names it, and
    fails, and every other file is still replayed); alone it is a bad argument."""
    missing = [p for p in (recording_problem(p) for p in named
                           if not p.is_dir() and not p.is_file()) if p]
    if missing:
        return [], missing
    files = [recording_problem(p) for p in named if p.is_file()]
    if files and all(files) and not any(p.is_dir() for p in named):
        return [], [p for p in files if p]
    paths = expand_paths(named)
    if not paths:
        return [], [f"no recordings (*.mcap) found in {', '.join(str(p) for p in named)}"]
    return paths, []


def audit(args: argparse.Namespace, paths: list[Path],
          public_key: Ed25519PublicKey | None = None) -> ReplayResult:
    """The replay the command line asks for (add_selection's options), with progress."""
    progress = _Progress() if sys.stderr.isatty() else None
    filters = Filters(since=args.since, until=args.until, valve=args.valve,
                      faults_only=getattr(args, "faults_only", False))
    result = replay(paths, filters, full=getattr(args, "full", False), progress=progress,
                    jobs=args.jobs, accept_recovered=getattr(args, "accept_recovered", False),
                    public_key=public_key)
    if progress is not None:
        progress.done()
    return result


def run(args: argparse.Namespace) -> int:
    outputs = [output_problem("--json", args.json), output_problem("--csv", args.csv)]
    if any(outputs):
        return _error(args, [p for p in outputs if p])
    paths, problems = recordings(args.paths)
    if problems:
        return _error(args, problems)
    public_key = None
    if args.public_key is not None:
        try:
            public_key = load_public_key(args.public_key)
        except (OSError, ValueError) as err:
            return _error(args, [f"--public-key: {err}"])
    result = audit(args, paths, public_key)
    to_stdout = "-" in (str(args.json), str(args.csv))
    if args.json is not None:
        _write(args.json, to_json(result))
    if args.csv is not None:
        _write(args.csv, to_csv(result))
    if not to_stdout:
        print(table(result))
    print("\n".join(totals(result)), file=sys.stderr if to_stdout else sys.stdout)
    return 0 if result.ok else 1
