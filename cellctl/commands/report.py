"""`cellctl report FILES|DIR... --out report.html`: the audit as one HTML page with charts.

Per valve code the counts and positioning figures, control charts of the marker
residual, the calibration history, faults by code, the cycle-time distribution and
every cycle that is not verified (docs/audits.md, "cellctl report"). The page is
self-contained: it opens offline and loads nothing. Needs matplotlib
(`pip install 'cellctl[report]'`). Exit 0 when written and the audit is OK, 1 when
written and it is not (or when it could not be written), 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys

from cellctl.audit.replay import totals
from cellctl.commands.export import out_file
from cellctl.commands.replay import add_selection, audit, output_problem, recordings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_selection(parser)
    parser.add_argument("--out", type=out_file((".html", ".htm")), required=True,
                        metavar="FILE", help="the page to write (.html)")
    parser.add_argument("--title", default="cellctl audit report", help="the page's title")


def _selection(args: argparse.Namespace) -> str:
    words = ["Recordings: " + ", ".join(str(p) for p in args.paths) + "."]
    for name in ("since", "until", "valve"):
        if getattr(args, name) is not None:
            words.append(f"--{name} {getattr(args, name)}")
    return " ".join(words)


def run(args: argparse.Namespace) -> int:
    problem = output_problem("--out", args.out)
    if problem is None and importlib.util.find_spec("matplotlib") is None:
        problem = ("the report needs matplotlib, which is not installed: "
                   "pip install 'cellctl[report]'")
    paths, problems = recordings(args.paths)
    for text in [problem] if problem else problems:
        print(f"cellctl report: {text}", file=sys.stderr)
    if problem or problems:
        return 1
    import matplotlib

    matplotlib.use("Agg")
    from cellctl.audit.report import render

    result = audit(args, paths)
    args.out.write_text(render(result, title=args.title, selection=_selection(args)),
                        encoding="utf-8")
    print(f"{args.out}: {len(result.rows)} cycles")
    print("\n".join(totals(result)))
    return 0 if result.ok else 1
