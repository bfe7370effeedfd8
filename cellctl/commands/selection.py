"""What the audit commands (replay, report, export) share: the recordings and filters they
take, the checks before an audit runs, and the audit itself.

Every check that can fail does so before the audit reads a byte (an output that cannot be
written, an optional package missing, a recording named that is not one), so an hour's
replay never ends in "cannot write".
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

from cellctl.argtypes import positive_int
from cellctl.audit.replay import Filters, ReplayResult, expand_paths, replay
from cellctl.commands import recording_problem

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey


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


def add_out(parser: argparse.ArgumentParser, suffixes: tuple[str, ...], help: str) -> None:
    """The file a report or an export writes: `--out`, with one of `suffixes`."""
    parser.add_argument("--out", type=out_file(suffixes), required=True, metavar="FILE",
                        help=help)


def out_file(suffixes: tuple[str, ...]) -> Callable[[str], Path]:
    """An argparse type: a path with one of `suffixes` (else a usage error, exit 2)."""
    def parse(text: str) -> Path:
        if Path(text).suffix.lower() not in suffixes:
            raise argparse.ArgumentTypeError(f"{text!r}: name a {' or '.join(suffixes)} file")
        return Path(text)
    parse.__name__ = "file"
    return parse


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


def checked_inputs(command: str, args: argparse.Namespace,
                   needs: tuple[str, str] | None = None) -> list[Path] | None:
    """The recordings a report or an export audits (add_selection, add_out), or None after
    printing to stderr why not: `--out` cannot be written, the module `needs` names is not
    installed (its message says what to install), or a recording named is not one."""
    problem = output_problem("--out", args.out)
    if problem is None and needs is not None and importlib.util.find_spec(needs[0]) is None:
        problem = needs[1]
    paths, problems = recordings(args.paths)
    for text in [problem] if problem else problems:
        print(f"cellctl {command}: {text}", file=sys.stderr)
    return None if problem or problems else paths
