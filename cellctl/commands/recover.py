"""`cellctl recover IN OUT`: write a clean, indexed copy of what a recording still holds.

For a file whose recorder was killed (no footer) or whose bytes were damaged: every
readable message is copied with its channels and metadata, the copy gets a footer and
index, and a `cellctl.recovered` metadata record says what was lost. Exit 0 when the
copy was written (even if data were lost: the report says how much), 1 when not.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cellctl.record import schemas
from cellctl.record.recover import recover


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", type=Path, help="the damaged or unfinished recording")
    parser.add_argument("target", type=Path, help="the new file (must not exist)")


def run(args: argparse.Namespace) -> int:
    if args.source.resolve() == args.target.resolve():
        print("recover: the copy must be a different file", file=sys.stderr)
        return 1
    if not args.source.is_file():
        print(f"recover: {args.source}: no such file", file=sys.stderr)
        return 1
    try:
        report = recover(args.source, args.target)
    except OSError as err:
        print(f"recover: {err}", file=sys.stderr)
        return 1
    lost = report.size - report.bytes_read
    print(f"{args.target}: {report.messages} messages, "
          f"{report.topics.get(schemas.CYCLE, 0)} cycle summaries recovered; "
          f"{report.bytes_read} of {report.size} bytes read ({lost} lost)")
    if report.end:
        print(f"  source ends: {report.end}")
    for problem in report.problems:
        print(f"  damage: {problem}")
    return 0
