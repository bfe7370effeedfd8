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
import sys
from pathlib import Path

from cellctl.audit.replay import table, to_csv, to_json, totals
from cellctl.commands.selection import add_selection, audit, output_problem, recordings
from cellctl.record.trail import load_public_key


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


def _write(target: Path, text: str) -> None:
    if str(target) == "-":
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
    else:
        target.write_text(text, encoding="utf-8")


def _error(args: argparse.Namespace, problems: list[str]) -> int:
    for problem in problems:
        print(f"cellctl replay: {problem}", file=sys.stderr)
    if str(args.json) == "-":
        print(json.dumps({"error": problems[0], "problems": problems}))
    return 1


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
