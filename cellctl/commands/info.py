"""`cellctl info FILE...`: what a recording holds, from its index, with every CRC checked.

Span, message and cycle counts, faults, the software and config that wrote it. A file
without a footer (the recorder was killed, or is still writing) is scanned instead and
the output says so; every CRC is checked either way. Exit 0, or 1 when a file cannot be
read, is damaged, is not a cellctl recording (no run metadata) or its metadata was
altered (a text that no longer matches its hash).
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import datetime
from pathlib import Path

from cellctl.commands import recording_problem
from cellctl.record import schemas
from cellctl.record.info import FileInfo, file_info
from cellctl.record.recover import recovered_from


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", type=Path, help="MCAP recordings")
    parser.add_argument("--scan", action="store_true",
                        help="take the figures from the records instead of the index "
                        "(the CRCs are checked either way)")
    parser.add_argument("--json", action="store_true", help="one JSON object per file")


def _time(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    return datetime.fromtimestamp(t_ns / 1e9).astimezone().isoformat(timespec="seconds")


def describe(info: FileInfo) -> list[str]:
    """The lines `cellctl info` prints for one file."""
    lines = [f"{info.path}: {info.size} bytes, {info.status}"]
    span = ""
    if info.first_ns is not None and info.last_ns is not None:
        span = f" ({(info.last_ns - info.first_ns) / 1e9:.1f} s)"
    lines.append(f"  span: {_time(info.first_ns)} .. {_time(info.last_ns)}{span}")
    lines.append(f"  messages: {info.messages} in {info.chunks} chunks; "
                 f"cycles: {info.cycles}; faults: {info.faults}")
    run = info.run()
    if run is None:
        lines.append(f"  NOT A CELLCTL RECORDING: no {schemas.RUN_METADATA} metadata "
                     "(which software, config and calibration made it is unknown)")
    else:
        lines.append(f"  software: cellctl {run.software_version} on {run.host}; "
                     f"recording format {run.format_version}")
        lines.append(f"  config sha256 {run.config_sha256[:16]}, "
                     f"recipes sha256 {run.recipes_sha256[:16]}")
        cal = run.calibration
        lines.append("  calibration: " + ("none at file open" if cal is None else
                                          f"rms {cal.get('rms_mm', '?')} mm, "
                                          f"created {cal.get('created', '?')}"))
        lines += [f"  METADATA ALTERED: {p}" for p in run.problems()]
    extra = sorted(set(info.metadata) - {schemas.RUN_METADATA, schemas.RECOVERED_METADATA})
    if extra:
        lines.append(f"  other metadata: {', '.join(extra)}")
    if info.recovered is not None:
        lines.append(f"  recovered: {recovered_from(info.recovered)}")
    lines.append("  topics: " + ", ".join(f"{t} {n}" for t, n in sorted(info.topics.items())))
    lines += [f"  DAMAGE: {p}" for p in info.problems]
    return lines


def run(args: argparse.Namespace) -> int:
    status = 0
    for path in args.files:
        problem = recording_problem(path)
        if path.is_dir():
            problem = (f"{path}: is a directory: name the recordings in it ({path}/*.mcap), "
                       f"or audit them all with cellctl replay {path}")
        if problem:
            print(f"cellctl info: {problem}", file=sys.stderr)
            if args.json:
                print(json.dumps({"path": str(path), "error": problem}))
            status = 1
            continue
        info = file_info(path, scan=args.scan)
        run = info.run()
        if info.problems or run is None or run.problems():
            status = 1
        if args.json:
            print(json.dumps(info.to_dict()))
        else:
            print("\n".join(describe(info)))
    return status
