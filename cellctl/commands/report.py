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
from datetime import datetime

from cellctl.audit.replay import totals
from cellctl.commands.selection import add_out, add_selection, audit, checked_inputs

#: what the report needs, and what to say when it is not installed
_MATPLOTLIB = ("matplotlib", "the report needs matplotlib, which is not installed: "
               "pip install 'cellctl[report]'")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_selection(parser)
    add_out(parser, (".html", ".htm"), "the page to write (.html)")
    parser.add_argument("--title", default="cellctl audit report", help="the page's title")


def _selection(args: argparse.Namespace) -> str:
    """The files and filters, in the page's words: times as the command line gives them
    (ISO 8601, here with the zone they were read in), not as epoch seconds."""
    words = ["Recordings: " + ", ".join(str(p) for p in args.paths) + "."]
    for name in ("since", "until"):
        if getattr(args, name) is not None:
            when = datetime.fromtimestamp(getattr(args, name)).astimezone()
            words.append(f"--{name} {when.isoformat(timespec='seconds')}")
    if args.valve is not None:
        words.append(f"--valve {args.valve}")
    return " ".join(words)


def run(args: argparse.Namespace) -> int:
    paths = checked_inputs("report", args, _MATPLOTLIB)
    if paths is None:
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
