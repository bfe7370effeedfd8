"""`cellctl export FILES|DIR... --out cycles.parquet|cycles.csv`: the audit as a table.

One row per cycle (and calibration) with its summary, verdict, motion, residuals and
fault, in typed columns (docs/audits.md, "cellctl export"), for pandas, DuckDB, Spark
or Trino. Parquet needs pyarrow (`pip install 'cellctl[export]'`); CSV needs nothing.
Exit 0 when written and the audit is OK, 1 when written and it is not (or when it
could not be written), 2 on bad arguments.
"""

from __future__ import annotations

import argparse

from cellctl.audit.export import SUFFIXES, export
from cellctl.audit.replay import totals
from cellctl.commands.selection import add_out, add_selection, audit, checked_inputs

#: what a Parquet export needs, and what to say when it is not installed
_PARQUET = ("pyarrow", "--out: Parquet needs pyarrow, which is not installed: "
            "pip install 'cellctl[export]' (or write a .csv)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_selection(parser)
    add_out(parser, SUFFIXES, "the table to write: .parquet or .csv")


def run(args: argparse.Namespace) -> int:
    paths = checked_inputs("export", args,
                           _PARQUET if args.out.suffix.lower() == ".parquet" else None)
    if paths is None:
        return 1
    result = audit(args, paths)
    rows = export(result, args.out)
    print(f"{args.out}: {rows} rows")
    print("\n".join(totals(result)))
    return 0 if result.ok else 1
