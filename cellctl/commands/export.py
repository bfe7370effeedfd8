"""`cellctl export FILES|DIR... --out cycles.parquet|cycles.csv`: the audit as a table.

One row per cycle (and calibration) with its summary, verdict, motion, residuals and
fault, in typed columns (docs/audits.md, "cellctl export"), for pandas, DuckDB, Spark
or Trino. Parquet needs pyarrow (`pip install 'cellctl[export]'`); CSV needs nothing.
Exit 0 when written and the audit is OK, 1 when written and it is not (or when it
could not be written), 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path

from cellctl.audit.export import SUFFIXES, export
from cellctl.audit.replay import totals
from cellctl.commands.replay import add_selection, audit, output_problem, recordings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_selection(parser)
    parser.add_argument("--out", type=out_file(SUFFIXES), required=True, metavar="FILE",
                        help="the table to write: .parquet or .csv")


def out_file(suffixes: tuple[str, ...]) -> Callable[[str], Path]:
    """An argparse type: a path with one of `suffixes` (else a usage error, exit 2)."""
    def parse(text: str) -> Path:
        if Path(text).suffix.lower() not in suffixes:
            raise argparse.ArgumentTypeError(f"{text!r}: name a {' or '.join(suffixes)} file")
        return Path(text)
    parse.__name__ = "file"
    return parse


def run(args: argparse.Namespace) -> int:
    problem = output_problem("--out", args.out)
    if problem is None and args.out.suffix.lower() == ".parquet" and (
            importlib.util.find_spec("pyarrow") is None):
        problem = ("--out: Parquet needs pyarrow, which is not installed: "
                   "pip install 'cellctl[export]' (or write a .csv)")
    paths, problems = recordings(args.paths)
    for text in [problem] if problem else problems:
        print(f"cellctl export: {text}", file=sys.stderr)
    if problem or problems:
        return 1
    result = audit(args, paths)
    rows = export(result, args.out)
    print(f"{args.out}: {rows} rows")
    print("\n".join(totals(result)))
    return 0 if result.ok else 1
