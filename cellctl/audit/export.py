"""The audit as a table for the plant's tools: one row per cycle, typed columns, to
Parquet (pandas, DuckDB, Spark, Trino read it; needs pyarrow, `cellctl[export]`) or CSV.

The columns are fixed (COLUMNS, documented in docs/audits.md), plus one
`phase_<name>_s` column per phase name found in the rows, so a query over a fleet's
exports finds the same names and types in every file.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from cellctl.audit.replay import AuditRow, ReplayResult
from cellctl.audit.verify import Verdict

ColumnType = Literal["timestamp", "string", "int", "float", "bool"]


@dataclass(frozen=True)
class Column:
    name: str
    type: ColumnType
    value: Callable[[AuditRow], Any]


def _motion(axis: str) -> Callable[[AuditRow], float | None]:
    return lambda r: r.motion[axis] if r.motion else None


#: the columns in their order: name, type, and where the value comes from
COLUMNS: tuple[Column, ...] = (
    Column("started", "timestamp", lambda r: r.started),
    Column("cycle_id", "string", lambda r: r.cycle_id),
    Column("file", "string", lambda r: r.file),
    Column("kind", "string", lambda r: r.kind),
    Column("valve_code", "int", lambda r: r.valve_code),
    Column("result", "string", lambda r: r.result),
    Column("verdict", "string", lambda r: r.verdict.value),
    Column("verified", "bool", lambda r: r.verdict is Verdict.VERIFIED),
    Column("detail", "string", lambda r: r.detail),
    Column("fault_code", "int", lambda r: r.fault_code),
    Column("fault_name", "string", lambda r: r.fault_name),
    Column("fault", "string", lambda r: r.fault or None),
    Column("duration_s", "float", lambda r: r.duration_s),
    Column("frames", "int", lambda r: r.frames),
    Column("markers", "string", lambda r: r.markers),
    Column("rms_mm", "float", lambda r: r.rms_mm),
    Column("residual_max_mm", "float", lambda r: r.residual_max_mm),
    *(Column(f"motion_{axis}_{'mm' if axis in 'xyz' else 'deg'}", "float", _motion(axis))
      for axis in "xyzoat"),
    Column("achieved_mm", "float", lambda r: r.achieved_mm),
    Column("achieved_deg", "float", lambda r: r.achieved_deg),
    Column("replies", "string", lambda r: r.replies),
)

SUFFIXES = (".parquet", ".csv")


def columns(rows: list[AuditRow]) -> list[Column]:
    """COLUMNS, then a `phase_<name>_s` per phase name in `rows` (in first-seen order)."""
    names = dict.fromkeys(name for r in rows for name in r.phases)
    return [*COLUMNS, *(Column(f"phase_{name}_s", "float", _phase(name)) for name in names)]


def _phase(name: str) -> Callable[[AuditRow], float | None]:
    return lambda r: r.phases.get(name)


def export(result: ReplayResult, target: Path) -> int:
    """Write the rows to `target` (.parquet or .csv by its suffix); returns the row count."""
    suffix = target.suffix.lower()
    if suffix == ".parquet":
        _parquet(result.rows, target)
    elif suffix == ".csv":
        _csv(result.rows, target)
    else:
        raise ValueError(f"{target}: the suffix must be one of {', '.join(SUFFIXES)}")
    return len(result.rows)


def _csv(rows: list[AuditRow], target: Path) -> None:
    """Plain CSV: empty for null, ISO 8601 UTC times, true/false."""
    cols = columns(rows)
    with target.open("w", newline="", encoding="utf-8") as out:
        writer = csv.writer(out)
        writer.writerow([c.name for c in cols])
        for row in rows:
            writer.writerow([_text(c, c.value(row)) for c in cols])


def _text(column: Column, value: Any) -> str:
    if value is None:
        return ""
    if column.type == "timestamp":
        return _iso(value)
    if column.type == "bool":
        return "true" if value else "false"
    return str(value)


def _iso(epoch: float) -> str:
    return datetime.fromtimestamp(epoch, UTC).isoformat(timespec="microseconds")


def _parquet(rows: list[AuditRow], target: Path) -> None:
    import pyarrow as pa  # only here: the controller never needs it
    import pyarrow.parquet as pq

    types = {"timestamp": pa.timestamp("us", tz="UTC"), "string": pa.string(),
             "int": pa.int64(), "float": pa.float64(), "bool": pa.bool_()}
    cols = columns(rows)
    arrays = []
    for c in cols:
        values = [c.value(r) for r in rows]
        if c.type == "timestamp":
            values = [None if v is None else round(v * 1e6) for v in values]
        arrays.append(pa.array(values, type=types[c.type]))
    schema = pa.schema([pa.field(c.name, types[c.type]) for c in cols])
    pq.write_table(pa.Table.from_arrays(arrays, schema=schema), target, compression="zstd")
