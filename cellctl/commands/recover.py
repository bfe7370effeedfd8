"""`cellctl recover IN OUT`: write a clean, indexed copy of what a recording still holds.

For a file whose recorder was killed (no footer) or whose bytes were damaged: every
readable message is copied with its channels and metadata, the copy gets a footer and
index, and a `cellctl.recovered` metadata record says what was lost. Exit 0 when the
copy was written (even if data were lost: the report says how much), 1 when not (the
source is empty, not MCAP, or holds nothing readable: nothing is written).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cellctl.commands import recording_problem
from cellctl.record import schemas
from cellctl.record.info import file_info
from cellctl.record.recover import NothingToRecover, recover


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", type=Path, help="the damaged or unfinished recording")
    parser.add_argument("target", type=Path, help="the new file (must not exist)")


def run(args: argparse.Namespace) -> int:
    if args.source.resolve() == args.target.resolve():
        print("cellctl recover: the copy must be a different file from the source",
              file=sys.stderr)
        return 1
    problem = recording_problem(args.source)
    if problem:
        print(f"cellctl recover: {problem}: nothing to recover", file=sys.stderr)
        return 1
    if args.target.is_dir():
        print(f"cellctl recover: {args.target}: is a directory: give the new file's name",
              file=sys.stderr)
        return 1
    indexed = file_info(args.source)  # what the source's own index says it held, if any
    try:
        report = recover(args.source, args.target)
    except NothingToRecover as err:
        print(f"cellctl recover: {err}: no copy written", file=sys.stderr)
        return 1
    except OSError as err:
        where = f"{err.filename}: " if err.filename else ""
        print(f"cellctl recover: {where}{err.strerror or err}", file=sys.stderr)
        return 1
    lost_bytes = report.size - report.bytes_read
    messages = f"{report.messages} messages"
    if indexed.indexed and indexed.messages > report.messages:
        messages += (f" of the {indexed.messages} its index lists "
                     f"({indexed.messages - report.messages} lost)")
    elif report.problems:
        messages += " (the messages in the damaged records below are lost)"
    print(f"{args.target}: {messages}, {report.topics.get(schemas.CYCLE, 0)} cycle summaries "
          f"recovered; {report.bytes_read} of {report.size} bytes readable"
          + (f" ({lost_bytes} bytes not)" if lost_bytes else ""))
    if report.end:
        print(f"  source ends: {report.end}")
    for problem in report.problems:
        print(f"  damage: {problem}")
    return 0
