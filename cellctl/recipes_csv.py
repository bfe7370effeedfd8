"""Recipe tables as spreadsheets export them: CSV text to one Recipe input dict per row.

Pure and below cellctl.config: it reads cells and names the line and column of what
it cannot read, and config validates the dicts as Recipes (so the models stay in one
place and nothing imports back up). The format is in docs/config.md.
"""

from __future__ import annotations

import csv
import difflib
import io
import math
import re
from dataclasses import dataclass
from typing import Any

#: CSV columns besides the marker columns LABEL_x, LABEL_y, LABEL_z
CSV_COLUMNS = (
    "code", "name", "height", "plate_thickness", "tolerance", "offset_x", "offset_y", "yaw_deg",
    "position_tolerance_mm", "position_tolerance_deg",
)  # fmt: skip
CSV_REQUIRED = ("code", "name", "height", "plate_thickness")
_MARKER_COLUMN = re.compile(r"^([A-Za-z][A-Za-z0-9]{0,15})_([xyzXYZ])$")
_DECIMAL_COMMA = re.compile(r"^[+-]?\d*,\d+$")


@dataclass(frozen=True)
class CsvRow:
    """One valve row: a Recipe input dict, or the problems that kept it from being one."""

    where: str  # "line N", for messages
    data: dict[str, Any]
    problems: list[str]


def _csv_header(header: list[str]) -> tuple[dict[int, str], dict[str, dict[str, int]], list[str]]:
    """Column index -> field, label -> axis -> column index, and the header's problems."""
    fields: dict[int, str] = {}
    markers: dict[str, dict[str, int]] = {}
    problems: list[str] = []
    seen: set[str] = set()
    for i, raw in enumerate(header):
        name = raw.strip()
        m = _MARKER_COLUMN.match(name)
        key = name.lower() if not m else f"{m[1]}_{m[2].lower()}"
        if key in seen:
            problems.append(f"line 1, column {name!r}: appears twice")
        seen.add(key)
        if key in CSV_COLUMNS:
            fields[i] = key
        elif m:
            markers.setdefault(m[1], {})[m[2].lower()] = i
        else:
            hint = difflib.get_close_matches(key, CSV_COLUMNS, n=1)
            problems.append(
                f"line 1, column {name!r}: unknown column"
                + (f" (did you mean {hint[0]!r}?)" if hint else "")
                + f"; expected {', '.join(CSV_COLUMNS)} and LABEL_x, LABEL_y, LABEL_z"
            )
    problems += [f"line 1: missing column {c!r}" for c in CSV_REQUIRED if c not in fields.values()]
    for label, axes in markers.items():
        missing = [f"{label}_{a}" for a in "xyz" if a not in axes]
        if missing:
            problems.append(f"line 1: marker {label} lacks column(s) {', '.join(missing)}")
    return fields, markers, problems


def _csv_number(cell: str, comma_decimal: bool, integer: bool = False) -> float | int:
    text = cell.strip()
    if comma_decimal and _DECIMAL_COMMA.match(text):
        text = text.replace(",", ".")
    if integer:
        return int(text)
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


def _csv_row(
    row: list[str],
    fields: dict[int, str],
    markers: dict[str, dict[str, int]],
    comma_decimal: bool,
    where: str,
) -> CsvRow:
    """One CSV row as a Recipe input dict; empty optional cells take the default."""
    data: dict[str, Any] = {}
    problems: list[str] = []
    for i, field in fields.items():
        cell = row[i].strip()
        if not cell:
            if field in CSV_REQUIRED:
                problems.append(f"{where}, column {field!r}: empty, a value is required")
            continue
        if field == "name":
            data[field] = cell
            continue
        try:
            data[field] = _csv_number(cell, comma_decimal, integer=field == "code")
        except ValueError:
            kind = "an integer" if field == "code" else "a finite number"
            problems.append(f"{where}, column {field!r}: expected {kind}, got {cell!r}")
    points: dict[str, list[float]] = {}
    for label, axes in markers.items():
        cells = {a: row[i].strip() for a, i in axes.items()}
        if not any(cells.values()):
            continue  # this valve has no such marker
        point = []
        for a in "xyz":
            column = f"{label}_{a}"
            try:
                point.append(float(_csv_number(cells[a], comma_decimal)))
            except ValueError:
                problems.append(
                    f"{where}, column {column!r}: expected a finite number, got {cells[a]!r}"
                )
        points[label] = point
    data["markers"] = points
    return CsvRow(where, data, problems)


def csv_column(loc: tuple[int | str, ...]) -> str:
    """The CSV column a Recipe validation error location points at (A_y for markers.A.1)."""
    if loc and loc[0] == "markers":
        rest = [p for p in loc[1:] if p != "markers"]
        if len(rest) >= 2 and isinstance(rest[1], int) and rest[1] < 3:
            return f"{rest[0]}_{'xyz'[rest[1]]}"
        return "markers (LABEL_x/_y/_z)"
    return str(loc[0]) if loc else "(row)"


def read_recipes_csv(text: str) -> tuple[list[CsvRow], list[str]]:
    """The valve rows of a recipe CSV, and the problems of its header (then no rows).

    Separator `,` or `;` (taken from the header line); with `;` a decimal comma is
    accepted. A leading UTF-8 BOM is ignored, and so are rows of empty cells.
    """
    text = text.removeprefix("\ufeff")
    first = text.split("\n", 1)[0]
    delimiter = ";" if first.count(";") > first.count(",") else ","
    reader = csv.reader(io.StringIO(text, newline=""), delimiter=delimiter)
    header = next(reader, None)
    if header is None or not any(c.strip() for c in header):
        return [], ["line 1: empty file, expected a header row"]
    fields, markers, problems = _csv_header(header)
    if problems:
        return [], problems
    rows: list[CsvRow] = []
    for row in reader:
        where = f"line {reader.line_num}"
        if not any(c.strip() for c in row):
            continue  # blank line, or a row of empty cells as spreadsheets export them
        if len(row) != len(header):
            cells = f"{where}: {len(row)} cells, the header has {len(header)}"
            rows.append(CsvRow(where, {}, [cells]))
            continue
        rows.append(_csv_row(row, fields, markers, delimiter == ";", where))
    return rows, []
