"""The audit of a set of recordings: one row per cycle, each with its re-verification verdict.

Files are read in name order (the recorder's names sort by time) through the
tolerant reader, cycles are assembled across file splits, filtered, and verified
in batches (cellctl.audit.verify). The result fails (`ok` False) on any
mismatch or unverifiable cycle, any damaged file, any file that is not a cellctl
recording, any recovered copy (unless accepted: it is reported all the same), or any
unreadable message; a file that merely ends without a footer (a crash) does not fail it
by itself. A file read together with its recovered copy is the same cycles twice: the
copy is read in its place, the original only for the chain and its read report.
"""

from __future__ import annotations

import csv
import gc
import io
import itertools
import json
import math
import multiprocessing
import os
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from cellctl.audit import trail as chain_audit
from cellctl.audit.cycles import TOPICS, Assembler, CycleRecord, FileContext
from cellctl.audit.verify import FAILING, Check, Verdict, Verifier
from cellctl.record import schemas
from cellctl.record.payloads import FaultInfo
from cellctl.record.reader import ReadReport, RecordingReader
from cellctl.record.recover import copy_record, recovered_from
from cellctl.record.rotation import FILE_SUFFIX, recording_files
from cellctl.record.schemas import RUN_METADATA

_BATCH = 512
#: the cyclic collector's first threshold while replay reads (the default is 700)
_GC_THRESHOLD = 10_000
_NICE = 10  #: added to the niceness of replay's worker processes
_RESULT_WIDTH = 60

Progress = Callable[[int, int, int], None]  # (file index, files, cycles so far)


@dataclass(frozen=True)
class Filters:
    since: float | None = None  #: epoch seconds, inclusive
    until: float | None = None  #: epoch seconds, exclusive
    valve: int | None = None
    faults_only: bool = False

    def keep(self, cycle: CycleRecord) -> bool:
        t = cycle.started
        return ((self.since is None or t >= self.since)
                and (self.until is None or t < self.until)
                and (self.valve is None or cycle.valve_code == self.valve)
                and (not self.faults_only or cycle.result != "ok"))


@dataclass(slots=True)
class AuditRow:
    cycle_id: str
    file: str
    started: float
    kind: str  #: "cycle" or "calibration"
    valve_code: int | None
    phases: dict[str, float]
    frames: int
    markers: str  #: frames x markers seen, e.g. "10x3" or "10x3-4"
    rms_mm: float | None
    motion: dict[str, float] | None
    replies: str
    result: str
    fault: str
    verdict: Verdict
    detail: str
    #: the damage record of the recovered copy it was read from ('' for an original file)
    recovered: str = ""
    #: the hash chain's word on the cycle: "ok", a break, or "none" (a file without the chain)
    chain: str = "ok"
    # typed figures for the report and the export (cellctl.audit.report, .export)
    fault_code: int | None = None
    fault_name: str | None = None
    duration_s: float | None = None  #: the cycle's time, start to end
    residual_max_mm: float | None = None  #: the largest marker residual of the solve
    achieved_mm: float | None = None  #: closed loop: the plate's error measured after the move
    achieved_deg: float | None = None

    @property
    def time(self) -> str:
        return datetime.fromtimestamp(self.started).astimezone().isoformat(timespec="milliseconds")

    def to_dict(self) -> dict[str, Any]:
        return {
            "time": self.time, "cycle_id": self.cycle_id, "file": self.file, "kind": self.kind,
            "valve_code": self.valve_code, "phases": self.phases, "frames": self.frames,
            "markers": self.markers, "rms_mm": self.rms_mm, "motion": self.motion,
            "replies": self.replies, "result": self.result, "fault": self.fault,
            "verdict": str(self.verdict), "detail": self.detail, "recovered": self.recovered,
            "chain": self.chain,
        }


@dataclass
class ReplayResult:
    rows: list[AuditRow]
    files: list[ReadReport]
    problems: list[str]  #: unreadable messages, altered metadata, late messages
    notes: list[str] = field(default_factory=list)  #: worth knowing, not failing the audit
    #: per recovered copy read (its path), its damage record in words
    recovered: dict[str, str] = field(default_factory=dict)
    accept_recovered: bool = False  #: recovered copies do not fail the audit (still reported)
    chain: chain_audit.ChainReport = field(default_factory=chain_audit.ChainReport)

    @property
    def counts(self) -> Counter[str]:
        return Counter(str(r.verdict) for r in self.rows)

    @property
    def ok(self) -> bool:
        return (not self.problems and self.chain.ok
                and not any(f.damaged and f.path.name not in self.chain.copied
                            for f in self.files)
                and not any(r.verdict in FAILING for r in self.rows)
                and (self.accept_recovered or not self.recovered))


def expand_paths(args: Iterable[str | Path]) -> list[Path]:
    """Files as given, and the recordings in directories; in name (= time) order."""
    found: list[Path] = []
    for arg in args:
        p = Path(arg)
        if p.is_dir():
            found += recording_files(p) or sorted(p.glob(f"*{FILE_SUFFIX}"))
        else:
            found.append(p)
    return sorted(dict.fromkeys(found), key=lambda p: (p.name, str(p)))


def _markers_seen(frames: list[Any]) -> str:
    if not frames:
        return "-"
    counts = [len(f) for f in frames]
    lo, hi = min(counts), max(counts)
    return f"{len(frames)}x{lo}" if lo == hi else f"{len(frames)}x{lo}-{hi}"


def _replies(rx: list[str]) -> str:
    words: dict[str, int] = {}  # a Counter's construction costs more than the few lines
    errors = []
    for line in rx:
        if line.startswith("ERR"):
            errors.append(line)
        else:
            word = line.split(" ", 1)[0]
            words[word] = words.get(word, 0) + 1
    parts = [w if n == 1 else f"{w}x{n}" for w, n in words.items()]
    return " ".join(parts + errors) or "-"


def _fault_text(fault: FaultInfo | None) -> str:
    if not fault:
        return ""
    code = fault.get("code")
    name = fault.get("name", "")
    head = f"{code} {name}" if code is not None else name
    return f"{head.strip()}: {fault['reason']}".rstrip(": ")


def audit_row(cycle: CycleRecord, check: Check) -> AuditRow:
    if cycle.is_calibration:
        result = cycle.calibration_result
        calibration = (result["calibration"] if result else None) or {}
        rms, frames = calibration.get("rms_mm"), cycle.calibration_frames
    else:
        rms = cycle.casting.get("rms_mm")
        frames = cycle.measure
    move = cycle.move()
    summary: Mapping[str, Any] | None = cycle.summary  # later formats add fields to it
    phases = (summary.get("phases") if summary else None) or {}
    loop = (summary.get("closed_loop") if summary else None) or {}  # a cell with tool markers
    residuals = [r for r in map(_number, (cycle.casting.get("residuals_mm") or {}).values())
                 if r is not None]
    return AuditRow(
        cycle_id=cycle.cycle_id,
        file=cycle.context.path.name,
        started=cycle.started,
        kind="calibration" if cycle.is_calibration else "cycle",
        valve_code=cycle.valve_code,
        phases={k: float(v) for k, v in phases.items()},
        frames=len(frames),
        markers=_markers_seen(frames),
        rms_mm=float(rms) if isinstance(rms, int | float) and math.isfinite(rms) else None,
        motion=move.get("oat") if move else None,
        replies=_replies(cycle.rx),
        result=cycle.result,
        fault=_fault_text(cycle.fault),
        verdict=check[0],
        detail=check[1],
        recovered=cycle.context.recovered,
        fault_code=cycle.fault_code,
        fault_name=cycle.fault_name,
        duration_s=(_number(summary.get("duration_s")) if summary else None) or (
            math.fsum(phases.values()) if phases else None),
        residual_max_mm=max(residuals, default=None),
        achieved_mm=_number(loop.get("achieved_mm")),
        achieved_deg=_number(loop.get("achieved_deg")),
    )


def _number(value: Any) -> float | None:
    """A finite recorded number (not a bool), else None."""
    if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


def replay(paths: Sequence[Path | str], filters: Filters | None = None, *, full: bool = False,
           progress: Progress | None = None, jobs: int = 1, accept_recovered: bool = False,
           public_key: Ed25519PublicKey | None = None) -> ReplayResult:
    """Read `paths` in order, assemble the cycles, filter and verify them; `jobs` > 1 reads
    and verifies the files in that many processes, with the same result as one; recovered
    copies fail the result unless `accept_recovered`; judge the hash chain over all of them
    (its heads' signatures with `public_key`, when given)."""
    named = [Path(p) for p in paths]
    copies = _copies(named)
    files = _in_place_of_originals(named, copies)
    parts = _in_parallel(files, filters, full, jobs, progress) if jobs > 1 else None
    if parts is None:
        parts = [_read(files, filters, full, progress)]
    # a file whose recovered copy is read in its place: for the chain and its read report
    originals = [_read([copy.original], filters, full, None)
                 for copy in copies.values() if copy.original is not None]
    return _result(parts, accept_recovered, public_key, copies, originals)


@dataclass(frozen=True)
class _Copy:
    """A file `cellctl recover` wrote: its damage record, and the file it was copied from
    when that file is among those read (the copy is then read in its place)."""

    record: str
    original: Path | None


def _copies(paths: Sequence[Path]) -> dict[Path, _Copy]:
    """The recovered copies among `paths` (their header says so), with their originals (a
    file of the name its record gives as its source, beside it if there are several; one
    copy for each: a second copy of the same file is read as a file of its own)."""
    records = {p: r for p in paths if (r := copy_record(p)) is not None}
    found: dict[Path, _Copy] = {}
    for path, record in records.items():
        taken = {c.original for c in found.values()}
        name = Path(record.get("source", "")).name
        same = [p for p in paths if p.name == name and p not in records and p not in taken]
        original = next((p for p in same if p.parent == path.parent), same[0] if same else None)
        found[path] = _Copy(recovered_from(record), original)
    return found


def _in_place_of_originals(paths: Sequence[Path], copies: Mapping[Path, _Copy]) -> list[Path]:
    """`paths` with each copy whose original is read put in its original's place (where a
    cycle going on from the file before, or into the next, is read), the original left out."""
    instead = {c.original: path for path, c in copies.items() if c.original is not None}
    return [instead.get(p, p) for p in paths
            if p in instead or not (p in copies and copies[p].original is not None)]


@dataclass
class _Part:
    """What reading a run of files found, and what the next run of files depends on."""

    rows: list[AuditRow]
    reports: list[ReadReport]
    problems: list[str]
    late: int
    reused: list[str]
    ids: set[str]  #: every cycle id handed out
    continued: set[str]  #: ids whose first message here was not their START
    calibrated_first: bool  #: the first file's metadata names a calibration
    calibrated_last: bool  #: a calibration was in force at the end
    recovered: dict[str, str]  #: per recovered copy read (its path), its damage record
    trails: list[chain_audit.FileTrail]  #: each file's chain as read back, in file order


@contextmanager
def _collecting_less() -> Iterator[None]:
    """Fewer runs of the cyclic collector while replay reads: it keeps a batch of cycles'
    decoded messages (tens of thousands of containers) alive until they are verified and
    frees them by reference count, and a collection every 700 allocations only traverses
    them again and again (measured: the collector's CPU in a replay about halved, from
    some 15 % of it)."""
    before = gc.get_threshold()
    gc.set_threshold(max(before[0], _GC_THRESHOLD), *before[1:])
    try:
        yield
    finally:
        gc.set_threshold(*before)


def _read(paths: Sequence[Path], filters: Filters | None, full: bool,
          progress: Progress | None, first: int = 0, total: int = 0) -> _Part:
    with _collecting_less():
        return _read_files(paths, filters, full, progress, first, total)


def _read_files(paths: Sequence[Path], filters: Filters | None, full: bool,
                progress: Progress | None, first: int, total: int) -> _Part:
    keep = (filters or Filters()).keep
    verifier = Verifier(full=full)
    assembler = Assembler()
    rows: list[AuditRow] = []
    reports: list[ReadReport] = []
    problems: list[str] = []
    pending: list[CycleRecord] = []
    contexts: dict[Path, FileContext] = {}
    trails: list[chain_audit.FileTrail] = []
    calibrated_first = False

    def verify_pending() -> None:
        rows.extend(audit_row(c, v) for c, v in
                    zip(pending, verifier.verify(pending), strict=True))
        pending.clear()

    def take(cycles: Sequence[CycleRecord]) -> None:
        pending.extend(c for c in cycles if keep(c))
        if len(pending) >= _BATCH:
            verify_pending()

    feed = assembler.feed
    for index, path in enumerate(paths, first):
        trail = chain_audit.FileTrail(path)  # the reader refolds the chain into it
        reader = RecordingReader(path, topics=TOPICS, chain=trail)
        started = False
        try:
            for batch in reader.batches():  # a chunk at a time: a cycle's messages, mostly
                if not started:  # metadata records precede the first message
                    contexts[path] = _context(path, reader, problems)
                    assembler.start_file(contexts[path])
                    calibrated_first = calibrated_first or (
                        index == first and assembler.active_calibration is not None)
                    trail.begin(_run_record(reader))
                    started = True
                for msg in batch:
                    try:
                        ended = feed(msg)
                    except (ValueError, KeyError, TypeError) as err:
                        problems.append(f"{path}: unreadable {msg.topic} message "
                                        f"(log time {msg.log_time}): {err}")
                        continue
                    if ended:
                        take(ended)
                if progress is not None:
                    progress(index, total or len(paths), len(rows) + len(pending))
        except OSError as err:  # one file's read error (gone, EIO): the others still replay
            reader.report.problem(f"read failed: {err.strerror or err}")
        if not started:  # no message of the audit's topics: the metadata still says what it is
            contexts[path] = _context(path, reader, problems)
            trail.begin(_run_record(reader))
        reports.append(reader.report)
        trail.finish(reader.metadata)
        trails.append(trail)
    take(assembler.finish())
    verify_pending()
    recovered = {str(path): context.recovered for path, context in contexts.items()
                 if context.recovered}
    return _Part(rows, reports, problems, assembler.late, assembler.reused, assembler.done,
                 assembler.continued, calibrated_first,
                 assembler.active_calibration is not None, recovered, trails)


def _result(parts: Sequence[_Part], accept_recovered: bool = False,
            public_key: Ed25519PublicKey | None = None,
            copies: Mapping[Path, _Copy] | None = None,
            originals: Sequence[_Part] = ()) -> ReplayResult:
    """The parts put together; `originals`: the files whose recovered copy (in `copies`) was
    read in their place: their chain and read report count, their cycles do not (the copy's
    are the same ones)."""
    copies = copies or {}
    rows = [r for part in parts for r in part.rows]
    for path, copy in copies.items():  # its record is at its end: the rows read before it
        for row in rows:
            if row.file == path.name:
                row.recovered = copy.record
    problems = [p for part in parts for p in part.problems]
    late = sum(part.late for part in parts)
    if late:
        problems.append(f"{late} messages came for cycles already ended")
    reused = [c for part in parts for c in part.reused]
    notes = [f"cycle id {c} was used by more than one cycle: the later ones are {c}#2, ..."
             for c in dict.fromkeys(reused)]
    rows.sort(key=lambda r: r.started)
    recovered = {path: text for part in parts for path, text in part.recovered.items()}
    recovered |= {str(path): copy.record for path, copy in copies.items()}
    trails = [t for part in (*parts, *originals) for t in part.trails]
    chain = chain_audit.judge(trails, public_key, {
        path.name: copy.original.name for path, copy in copies.items() if copy.original})
    unchained = {t.path.name for t in trails if t.previous is None}
    for row in rows:
        row.chain = chain.cycles.get(row.cycle_id, "none" if row.file in unchained else "ok")
    return ReplayResult(rows, [f for part in (*parts, *originals) for f in part.reports],
                        problems, notes + chain.notes, recovered, accept_recovered, chain)


def _run_record(reader: RecordingReader) -> dict[str, str] | None:
    return next((data for name, data in reader.metadata if name == RUN_METADATA), None)


def _in_parallel(paths: Sequence[Path], filters: Filters | None, full: bool, jobs: int,
                 progress: Progress | None) -> list[_Part] | None:
    """One file per task in `jobs` processes at a lower priority; None when a file depends
    on the one before (a cycle across the split, a cycle id again, a calibration carried
    over without the metadata naming it): then one process reads them in order."""
    if len(paths) < 2:
        return None
    parts: list[_Part] = []
    with ProcessPoolExecutor(max_workers=min(jobs, len(paths)), initializer=_lower_priority,
                             mp_context=multiprocessing.get_context("fork")) as pool:
        tasks = [pool.submit(_read, [p], filters, full, None, i, len(paths))
                 for i, p in enumerate(paths)]
        for index, task in enumerate(tasks):
            parts.append(task.result())
            if progress is not None:
                progress(index, len(paths), sum(len(p.rows) for p in parts))
    seen: set[str] = set()
    for before, part in itertools.pairwise(parts):
        seen |= before.ids
        if (part.ids & seen or part.continued & seen
                or (part.ids and before.calibrated_last and not part.calibrated_first)):
            return None
    return parts


def _lower_priority() -> None:
    """An audit on the cell PC yields the CPU to the controller."""
    os.nice(_NICE)


def _context(path: Path, reader: RecordingReader, problems: list[str]) -> FileContext:
    """The file's run metadata and damage record; what is wrong with them goes to `problems`."""
    recovered = next((recovered_from(data) for name, data in reader.metadata
                      if name == schemas.RECOVERED_METADATA), "")
    try:
        metadata = reader.run_metadata()
    except ValueError as err:
        problems.append(f"{path}: {err}")
        return FileContext(path, None, str(err), recovered=recovered)
    if metadata is None:
        problems.append(f"{path}: not a cellctl recording (it has no {schemas.RUN_METADATA} "
                        "metadata: which software, config and calibration made it is unknown)")
    else:
        problems += [f"{path}: run metadata altered: {p}" for p in metadata.problems()]
    return FileContext(path, metadata, recovered=recovered)


# -- output ------------------------------------------------------------------------------------

_COLUMNS = ("time", "cycle", "valve", "phases s", "markers", "rms mm", "motion sent (x y z o a t)",
            "replies", "result", "verdict")


def _cells(row: AuditRow) -> tuple[str, ...]:
    motion = " ".join(f"{row.motion[k]:.3f}" for k in "xyzoat") if row.motion else "-"
    phases = " ".join(f"{k} {v:.2f}" for k, v in row.phases.items()) or "-"
    result = row.result + (f" ({row.fault})" if row.fault else "")
    if len(result) > _RESULT_WIDTH:  # the full reason is in --json / --csv
        result = result[: _RESULT_WIDTH - 3] + "..."
    valve = "CAL" if row.kind == "calibration" else str(row.valve_code or "-")
    return (datetime.fromtimestamp(row.started).strftime("%Y-%m-%d %H:%M:%S"), row.cycle_id,
            valve, phases, row.markers, f"{row.rms_mm:.3f}" if row.rms_mm is not None else "-",
            motion, row.replies, result,
            str(row.verdict) + (" (recovered copy)" if row.recovered else ""))


def table(result: ReplayResult) -> str:
    """The audit as a text table with one line per cycle, then the totals."""
    body = [_cells(r) for r in result.rows]
    widths = [max([len(h), *(len(c[i]) for c in body)]) for i, h in enumerate(_COLUMNS)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(_COLUMNS, widths, strict=True)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()
              for cells in body]
    lines += [f"  {r.cycle_id}: {r.verdict}: {r.detail}" for r in result.rows
              if r.verdict in FAILING]
    return "\n".join(lines)


def totals(result: ReplayResult) -> list[str]:
    counts = result.counts
    rows = len(result.rows)
    lines = [f"{rows} cycle{'s' if rows != 1 else ''}: " + (", ".join(
        f"{counts[v]} {v}" for v in Verdict if counts[v]) or "none")]
    for report in result.files:
        if report.damaged or not report.closed:
            lines.append(report.describe())
        copy = result.chain.copied.get(report.path.name)
        if copy is not None:  # its damage is the copy's: accepted or failed with it
            lines.append(f"{report.path}: its recovered copy {copy} is read in its place")
    for path, text in result.recovered.items():
        touched = sum(1 for r in result.rows if r.recovered and r.file == Path(path).name)
        lines.append(f"RECOVERED: {path}: {text}: {touched} cycle{'s' if touched != 1 else ''} "
                     "read from it, and what it lost no verdict can see")
    lines.append(result.chain.summary())
    lines += [f"  {name}: {verdict}" for name, verdict in result.chain.files.items()
              if not verdict.startswith("OK")]
    lines += result.problems + result.chain.problems + [f"note: {n}" for n in result.notes]
    accepted = " (recovered copies accepted)" if result.recovered else ""
    lines.append(f"AUDIT OK{accepted}" if result.ok else "AUDIT FAILED")
    return lines


def to_json(result: ReplayResult) -> str:
    return json.dumps({
        "ok": result.ok,
        "counts": dict(result.counts),
        "cycles": [r.to_dict() for r in result.rows],
        "files": [{"path": str(f.path), "closed": f.closed, "damaged": f.damaged,
                   "bytes_read": f.bytes_read, "size": f.size, "messages": f.messages,
                   "end": f.end, "problems": f.problems} for f in result.files],
        "problems": result.problems,
        "notes": result.notes,
        "recovered": result.recovered,
        "accept_recovered": result.accept_recovered,
        "chain": {"ok": result.chain.ok, "links": result.chain.links,
                  "signature": result.chain.signature, "files": result.chain.files,
                  "copied": result.chain.copied, "problems": result.chain.problems},
    }, indent=1)


def to_csv(result: ReplayResult) -> str:
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["time", "cycle_id", "file", "kind", "valve_code", "phases", "frames",
                     "markers", "rms_mm", "x", "y", "z", "o", "a", "t", "replies", "result",
                     "fault", "verdict", "detail", "recovered"])
    for r in result.rows:
        motion = [r.motion[k] for k in "xyzoat"] if r.motion else [""] * 6
        writer.writerow([r.time, r.cycle_id, r.file, r.kind, r.valve_code,
                         ";".join(f"{k}={v}" for k, v in r.phases.items()), r.frames, r.markers,
                         "" if r.rms_mm is None else r.rms_mm, *motion, r.replies, r.result,
                         r.fault, str(r.verdict), r.detail, r.recovered])
    return out.getvalue()
