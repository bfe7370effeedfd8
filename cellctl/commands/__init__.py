"""Subcommands of the `cellctl` CLI, one module each (see cellctl.cli)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from cellctl.config import CellConfig, ConfigError, load_config


def recording_problem(path: Path) -> str | None:
    """Why `path` is not a recording to read (missing, a directory, empty, not MCAP)."""
    from cellctl.record.reader import MAGIC  # here: check-config and solve need no MCAP

    if path.is_dir():
        return f"{path}: is a directory: name a recording in it"
    if not path.exists():
        return f"{path}: no such file"
    try:
        with path.open("rb") as stream:
            head = stream.read(len(MAGIC))
    except OSError as err:
        return f"{path}: cannot read it ({err.strerror or err})"
    if not head:
        return f"{path}: is empty: not a recording (a recorder killed before it wrote?)"
    if head != MAGIC:
        return f"{path}: not an MCAP recording (it does not start with the MCAP magic)"
    return None


def load_config_or_explain(
    path: str | Path, headline: str = "{path}: INVALID", json_errors: bool = False,
) -> CellConfig | None:
    """The config, or None after printing to stderr what is wrong and where (exit 2):
    one line for one problem, else the headline and a line per problem. `json_errors`
    (a command's --json): the problems also go to stdout as one JSON object."""
    try:
        return load_config(path)
    except ConfigError as err:
        if json_errors:
            print(json.dumps({"error": f"{err.path}: invalid cell config", "path": err.path,
                              "problems": err.problems}))
        head = headline.format(path=err.path)
        if len(err.problems) == 1:
            print(f"{head.rstrip(':')}: {err.problems[0]}", file=sys.stderr)
            return None
        print(head, file=sys.stderr)
        for problem in err.problems:
            print(f"  {problem}", file=sys.stderr)
        return None
