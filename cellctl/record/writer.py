"""The recorder: the control loop hands it events, a writer thread puts them in MCAP files.

Callers never wait: every method builds its topic's typed message and appends it to a bounded
queue; when the queue is full the event is dropped, counted in `stats.dropped`
and logged, because a late robot stop costs more than a hole in the record. The
writer thread takes the queue in batches (woken at once by a cycle end, else
every `_COALESCE_SECONDS` while events arrive; with the queue empty it sleeps to its
flush tick and the next event wakes it), encodes each message through its topic's codec
(cellctl.record.payloads: the types the audit decodes), adds the derived Foxglove
messages, finishes a zstd chunk at every cycle end and at least every
`flush_seconds` (fsync at cycle ends), and splits files and deletes old ones as the
rules of cellctl.record.rotation say.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import shutil
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterator, Mapping, MutableMapping
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from enum import StrEnum
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Literal, TypeVar

import numpy as np
import structlog
from mcap.writer import CompressionType, Writer

from cellctl import __version__
from cellctl.record import foxglove, payloads, schemas
from cellctl.record.metadata import RunMetadata
from cellctl.record.payloads import (
    CalibrationEvent,
    ClosedLoopCheck,
    ClosedLoopKind,
    Codec,
    Direction,
    Fault,
    MocapFrame,
    Motion,
    MotionKind,
    PlcValues,
    RecipeTable,
    RobotLine,
    Solution,
    Transition,
    Window,
    encode,
    oat_dict,
)
from cellctl.record.rotation import Retention, Rotation, file_name, prune
from cellctl.transform import Oat

log = structlog.get_logger()

MiB = 1024 * 1024
_RETRY_OPEN_SECONDS = 5.0
_DROP_LOG_SECONDS = 5.0
#: the writer takes the queue at most this often, so that a stream of frames does not wake
#: it once per frame (CPU) and each wake-up has a batch to do; a cycle end, `drain` and
#: `close` wake it at once, so no fsync waits for this
_COALESCE_SECONDS = 0.1
_END_CYCLE = "end_cycle"
_BARRIER = "barrier"

Item = tuple[str, int, Mapping[str, Any]]  #: topic, log time, message
_STOP: Item = ("stop", 0, {})
M = TypeVar("M", bound=Mapping[str, Any])


@dataclass
class RecorderStats:
    queued: int = 0   #: events accepted onto the queue
    written: int = 0  #: messages written to files (derived Foxglove messages included)
    dropped: int = 0  #: events lost: queue full, recorder closed, or no file to write to
    files: int = 0    #: files opened
    errors: int = 0   #: write errors (disk full, permissions...)


class RecorderState(StrEnum):
    """Whether the recorder can keep the record (`Recorder.health`)."""

    OK = "ok"  #: writing, and the free space is above the reserve
    LOW_SPACE = "low_space"  #: writing, but the free space is below `reserve_bytes`
    FAILED = "failed"  #: the last write or open failed; the writer retries with the next event


@dataclass(frozen=True, slots=True)
class RecorderHealth:
    """A snapshot of the recorder's health, written by the writer thread and read by anyone
    (one attribute, replaced whole: no lock, no I/O on the reader's side)."""

    state: RecorderState = RecorderState.OK
    reason: str = ""
    #: write and open failures since the start: a failure and a recovery between two looks
    #: still show as a changed count
    failures: int = 0

    @property
    def ok(self) -> bool:
        """Writing with room to spare: what `recording.required` asks for."""
        return self.state is RecorderState.OK

    @property
    def writing(self) -> bool:
        """Events are reaching a file (a low disk is still written)."""
        return self.state is not RecorderState.FAILED


class _File:
    """One open MCAP file: channels for every topic, run metadata, chunk flushes."""

    def __init__(self, path: Path, metadata: dict[str, str], chunk_bytes: int) -> None:
        self.path = path
        self.stream: IO[bytes] = open(path, "xb")  # noqa: SIM115 - closed in close()
        try:
            self.writer = Writer(self.stream, chunk_size=chunk_bytes,
                                 compression=CompressionType.ZSTD,
                                 enable_crcs=True, enable_data_crcs=True)
            self.writer.start(profile="", library=f"cellctl {__version__}")
            self.channels: dict[str, int] = {}
            schema_ids: dict[str, int] = {}
            for topic in schemas.TOPICS:
                if topic.schema_name not in schema_ids:
                    schema_ids[topic.schema_name] = self.writer.register_schema(
                        topic.schema_name, schemas.SCHEMA_ENCODING, topic.schema_bytes())
                self.channels[topic.name] = self.writer.register_channel(
                    topic.name, schemas.MESSAGE_ENCODING, schema_ids[topic.schema_name])
            self.writer.add_metadata(schemas.RUN_METADATA, metadata)
            # a first, small chunk holds the channel definitions: durable from the start
            t_ns = time.time_ns()
            self.sequence: dict[int, int] = dict.fromkeys(self.channels.values(), 0)
            self.add(schemas.LOG, t_ns, encode(foxglove.log_message(
                t_ns, "info", f"recording opened: {path.name}", "cellctl.record")))
            self.flush(fsync=True)
        except BaseException:
            self.stream.close()
            raise
        self.opened = time.monotonic()

    def add(self, topic: str, t_ns: int, data: bytes) -> None:
        channel = self.channels[topic]
        self.sequence[channel] += 1
        self.writer.add_message(channel, log_time=t_ns, data=data, publish_time=t_ns,
                                sequence=self.sequence[channel])
        self.dirty = True

    def flush(self, fsync: bool) -> None:
        """Finish the chunk in progress so a reader (or a crash) sees it."""
        self.writer.flush()
        if fsync:
            os.fsync(self.stream.fileno())
        self.dirty = False

    def size(self) -> int:
        return self.stream.tell()

    def close(self) -> None:
        try:
            self.writer.finish()
            self.stream.flush()
            os.fsync(self.stream.fileno())
        finally:
            self.stream.close()


class Recorder:
    """Records a cell run to MCAP files in `log_dir`; every method is non-blocking."""

    def __init__(
        self,
        log_dir: Path,
        metadata: RunMetadata,
        *,
        split_bytes: int = 512 * MiB,
        split_seconds: float = 8 * 3600.0,
        retention_files: int = 500,
        retention_bytes: int | None = None,
        queue_size: int = 10_000,
        flush_seconds: float = 1.0,
        chunk_bytes: int = 1 * MiB,
        markers_hz: float = 20.0,
        reserve_bytes: int = 0,
    ) -> None:
        if queue_size < 1:
            raise ValueError("queue_size must be positive")
        self._log_dir = Path(log_dir)
        self._metadata = metadata
        self._rotation = Rotation(split_bytes, split_seconds)
        self._retention = Retention(retention_files, retention_bytes)
        self._flush_seconds = flush_seconds
        self._chunk_bytes = chunk_bytes
        #: free space below this is LOW_SPACE (checked at each open and flush tick; 0: never)
        self._reserve_bytes = reserve_bytes
        self._health = RecorderHealth()
        #: /markers is a view for people: at most this rate per window (<= 0: every frame)
        self._markers_ns = int(1e9 / markers_hz) if markers_hz > 0 else 0
        self._markers_last: dict[str, int] = {}
        #: the queue: a deque (appends and pops are atomic) bounded by `_queue_size` (producers
        #: racing may pass it by one each), and an event that wakes the writer before its round
        self._queue: deque[Item] = deque()
        self._queue_size = queue_size
        self._wake = threading.Event()
        #: the writer's last round found the queue empty: it sleeps to its next tick and the
        #: next put wakes it (an idle cell costs no rounds; one that records, rounds of
        #: _COALESCE_SECONDS). A put appends before it reads this, and the writer sets it
        #: before it takes the queue, so an event is taken in this round or wakes the next
        self._dozing = False
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._drop_logged = -math.inf
        self.stats = RecorderStats()
        self.path: Path | None = None
        # writer-thread state
        self._file: _File | None = None
        self._run_id = uuid.uuid4().hex
        self._file_index = 0
        self._open_cycle: str | None = None
        self._retry_open = 0.0
        self._drops_reported = 0

    @property
    def health(self) -> RecorderHealth:
        """The writer's last word on the record: cheap and thread-safe (no I/O here)."""
        return self._health

    # -- life cycle ------------------------------------------------------------------------

    def start(self) -> None:
        """Open the first file (raises OSError on a log dir that cannot be written) and start."""
        if self._thread is not None or self._closed:
            raise RuntimeError("a Recorder starts once")
        self._log_dir.mkdir(parents=True, exist_ok=True)
        self._open_file()
        self._thread = threading.Thread(target=self._run, name="cellctl-recorder", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 5.0) -> None:
        """Write what is queued, finish the file (footer and index) and fsync it."""
        if self._closed:
            return
        self._closed = True
        thread = self._thread
        if thread is None:
            return
        self._queue.append(_STOP)  # beyond the bound: what is queued is written first
        self._wake.set()
        thread.join(timeout)
        if thread.is_alive():
            log.error("recorder_finish_timed_out_no_footer",
                      path=str(self.path), timeout=timeout, queued=len(self._queue))

    def drain(self, timeout: float = 5.0) -> bool:
        """Wait until the writer has taken everything queued before this call (no flush).

        For tools that produce events faster than a cell does; the control loop never
        calls it. False when the writer did not get there within `timeout`.
        """
        if self._thread is None or self._closed:
            return False
        done = threading.Event()
        self._queue.append((_BARRIER, time.time_ns(), {"event": done}))
        self._wake.set()
        return done.wait(timeout)

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- events (any thread) ---------------------------------------------------------------

    def _put(self, codec: Codec[M], message: M, t_ns: int | None) -> None:
        """Queue a topic's message (typed: the codec's type)."""
        self._enqueue(codec.topic, message, t_ns)

    def _enqueue(self, topic: str, payload: Mapping[str, Any], t_ns: int | None) -> None:
        if not self._closed and len(self._queue) < self._queue_size:
            self._queue.append((topic, time.time_ns() if t_ns is None else t_ns, payload))
            with self._lock:
                self.stats.queued += 1
            if self._dozing:
                self._dozing = False
                self._wake.set()
            return
        self._count_drop(topic)

    def _count_drop(self, topic: str) -> None:
        with self._lock:
            self.stats.dropped += 1
            dropped = self.stats.dropped
            now = time.monotonic()
            due = now - self._drop_logged >= _DROP_LOG_SECONDS
            if due:
                self._drop_logged = now
        if due:
            with contextlib.suppress(Exception):  # a broken log must not reach the caller
                log.warning("recorder_event_dropped", topic=topic, dropped_total=dropped,
                            reason="closed" if self._closed else "queue full")

    def set_calibration(self, calibration: dict[str, Any], *, t_ns: int | None = None) -> None:
        """A new calibration is in force: recorded now and in the metadata of the next file."""
        message: CalibrationEvent = {"cycle_id": None, "event": "active",
                                     "calibration": calibration, "error": None}
        self._put(payloads.CALIBRATION, message, t_ns)

    def set_recipes(self, recipes_json: str, recipes_sha256: str, previous_sha256: str,
                    source: str | None, *, t_ns: int | None = None) -> None:
        """A reloaded recipe table is in force: recorded now and in the metadata of the next
        file (`recipes_json` is CellConfig.recipes_json(), whose sha256 is recipes_sha256)."""
        message: RecipeTable = {"cycle_id": None, "recipes_sha256": recipes_sha256,
                                "previous_sha256": previous_sha256, "source": source,
                                "recipes_json": recipes_json}
        self._put(payloads.RECIPES, message, t_ns)

    def transition(self, cycle_id: str | None, source: str, dest: str, trigger: str, *,
                   t_ns: int | None = None) -> None:
        message: Transition = {"cycle_id": cycle_id, "source": source, "dest": dest,
                               "trigger": trigger}
        self._put(payloads.TRANSITION, message, t_ns)

    def plc(self, direction: Literal["in", "out"], values: Mapping[str, Any], *,
            t_ns: int | None = None) -> None:
        message: PlcValues = {"values": dict(values)}
        self._put(payloads.PLC_IN if direction == "in" else payloads.PLC_OUT, message, t_ns)

    def mocap_frame(self, cycle_id: str | None, window: Window, frame: int, t_source: float,
                    t_receive: float, markers: np.ndarray, *, t_ns: int | None = None) -> None:
        message: MocapFrame = {"cycle_id": cycle_id, "window": window, "frame": int(frame),
                               "t_source": float(t_source), "t_receive": float(t_receive),
                               "markers": np.array(markers, dtype=float)}
        self._put(payloads.MOCAP, message, t_ns)

    def solution(self, cycle_id: str | None, valve_code: int, recipe: dict[str, Any],
                 solution: dict[str, Any], calibration: dict[str, Any], *,
                 t_ns: int | None = None) -> None:
        message: Solution = {"cycle_id": cycle_id, "valve_code": int(valve_code),
                             "recipe": recipe, "solution": solution, "calibration": calibration}
        self._put(payloads.SOLUTION, message, t_ns)

    def closed_loop(self, cycle_id: str | None,
                    kind: ClosedLoopKind,
                    check: dict[str, Any], *, t_ns: int | None = None) -> None:
        """A closed-loop cell's drift check, verification or correction (issue 12)."""
        message: ClosedLoopCheck = {"cycle_id": cycle_id, "check": check}
        self._put(payloads.CLOSED_LOOP[kind], message, t_ns)

    def calibration_result(self, cycle_id: str | None, result: dict[str, Any] | None,
                           error: str | None, *, t_ns: int | None = None) -> None:
        message: CalibrationEvent = {"cycle_id": cycle_id, "event": "result",
                                     "calibration": result, "error": error}
        self._put(payloads.CALIBRATION, message, t_ns)

    def robot_line(self, cycle_id: str | None, direction: Direction, line: str, *,
                   t_ns: int | None = None) -> None:
        message: RobotLine = {"cycle_id": cycle_id, "direction": direction, "line": line}
        self._put(payloads.ROBOT_LINES, message, t_ns)

    def motion(self, cycle_id: str | None, kind: MotionKind, oat: Oat | None, seq: int, *,
               t_ns: int | None = None) -> None:
        message: Motion = {"cycle_id": cycle_id, "kind": kind, "oat": oat_dict(oat),
                           "seq": int(seq)}
        self._put(payloads.ROBOT_MOTION, message, t_ns)

    def fault(self, cycle_id: str | None, code: int, name: str, reason: str, state: str, *,
              t_ns: int | None = None) -> None:
        message: Fault = {"cycle_id": cycle_id, "code": int(code), "name": name,
                          "reason": reason, "state": state}
        self._put(payloads.FAULT, message, t_ns)

    def cycle_summary(self, summary: Mapping[str, Any], *, t_ns: int | None = None) -> None:
        """The fields of a payloads.CycleSummary; `motion` may be an Oat (recorded as x..t).

        A plain mapping for now: the runtime builds its summary as a dict[str, Any]."""
        message = dict(summary)
        if message.get("motion") is not None:
            message["motion"] = oat_dict(message["motion"])
        self._enqueue(schemas.CYCLE, message, t_ns)

    def end_cycle(self, cycle_id: str | None, *, t_ns: int | None = None) -> None:
        """The cycle is over: its chunk is finished and the file fsynced (crash safety)."""
        self._enqueue(_END_CYCLE, {"cycle_id": cycle_id}, t_ns)
        self._wake.set()  # now, not at the writer's next round

    def log(self, level: str, event: str, **fields: Any) -> None:
        self._enqueue(schemas.LOG, {"level": level, "event": event, "fields": fields}, None)

    def structlog_processor(self, logger: Any, method: str,
                            event_dict: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
        """A structlog processor that copies every log event to /log (put it before the
        renderer), so the recording carries the log lines next to the cycles they explain."""
        fields = {k: v for k, v in event_dict.items() if k not in ("event", "level")}
        self.log(method, str(event_dict.get("event", "")), **fields)
        return event_dict

    # -- writer thread ---------------------------------------------------------------------

    def _run(self) -> None:
        pending, pop = self._queue, self._queue.popleft
        next_tick = time.monotonic() + self._flush_seconds
        while True:
            # events gather for a round (one wake-up for many); end_cycle, drain and close
            # cut it short
            wait = max(0.0, next_tick - time.monotonic())
            self._wake.wait(wait if self._dozing else min(_COALESCE_SECONDS, wait))
            self._wake.clear()
            self._dozing = not pending
            while pending:  # everything queued, in one go
                item = pop()
                if item is _STOP:
                    with contextlib.suppress(Exception):
                        self._report_drops()
                    self._close_file()
                    return
                self._guarded(self._handle, item)
            now = time.monotonic()
            if now >= next_tick:
                self._guarded(self._tick, now)
                next_tick = now + min(self._flush_seconds, 1.0)

    def _guarded(self, step: Callable[[Any], None], arg: Any) -> None:
        """The writer thread outlives anything (even a logging set-up that raises)."""
        try:
            step(arg)
        except Exception:
            self.stats.errors += 1
            with contextlib.suppress(Exception):
                log.exception("recorder_step_failed", step=step.__name__)

    def _handle(self, item: Item) -> None:
        topic, t_ns, payload = item
        try:
            if topic == _END_CYCLE:
                self._end_cycle(payload["cycle_id"])
                return
            if topic == _BARRIER:
                payload["event"].set()
                return
            messages = list(self._messages(topic, t_ns, payload))
            cycle_id = payload.get("cycle_id")
            if cycle_id is not None:
                self._open_cycle = cycle_id
            if self._file is None and not self._reopen():
                with self._lock:
                    self.stats.dropped += 1
                return
            assert self._file is not None
            for name, data in messages:
                self._file.add(name, t_ns, data)
            self.stats.written += len(messages)
        except OSError as err:
            self._write_failed(err)

    def _messages(self, topic: str, t_ns: int,
                  payload: Mapping[str, Any]) -> Iterator[tuple[str, bytes]]:
        """The message(s) an event becomes: itself (through its topic's codec) plus derived
        Foxglove views."""
        if topic == schemas.LOG:
            text = " ".join([payload["event"], *(f"{k}={encode(v).decode()}"
                                                 for k, v in payload["fields"].items())])
            yield topic, encode(foxglove.log_message(t_ns, payload["level"], text))
            return
        if topic == schemas.CALIBRATION and payload["event"] == "active":
            self._metadata = _with_calibration(self._metadata, payload["calibration"])
        if topic == schemas.RECIPES:
            self._metadata = dataclasses.replace(self._metadata,
                                                 recipes_json=payload["recipes_json"],
                                                 recipes_sha256=payload["recipes_sha256"])
        yield topic, payloads.CODECS[topic].encode(payload)
        if topic == schemas.MOCAP:
            window = payload["window"]
            if t_ns - self._markers_last.get(window, -self._markers_ns) >= self._markers_ns:
                self._markers_last[window] = t_ns
                yield schemas.MARKERS, encode(foxglove.scene_update(
                    t_ns, window, payload["markers"].tolist(), window))
        frames = foxglove.derived_frames(topic, payload)
        if frames:
            yield schemas.TF, encode(foxglove.frame_transforms(t_ns, frames))

    def _end_cycle(self, cycle_id: str | None) -> None:
        if self._open_cycle == cycle_id:
            self._open_cycle = None
        self._report_drops()
        if self._file is not None:
            self._file.flush(fsync=True)
            self._maybe_split(time.monotonic())

    def _tick(self, now: float) -> None:
        try:
            self._report_drops()
            if self._file is not None and self._file.dirty:
                self._file.flush(fsync=False)
            self._maybe_split(now)
            if self._file is not None:
                self._check_space()
        except OSError as err:
            self._write_failed(err)

    def _check_space(self) -> None:
        """OK or LOW_SPACE from the free space of the log dir (a file is open: it writes)."""
        state, reason = RecorderState.OK, ""
        if self._reserve_bytes > 0:
            try:
                free = shutil.disk_usage(self._log_dir).free
            except OSError as err:
                free, reason = 0, f"free space unknown: {err}"
            if free < self._reserve_bytes:
                state = RecorderState.LOW_SPACE
                reason = reason or (f"{free / MiB:.1f} MB free in {self._log_dir}, below the "
                                    f"reserve of {self._reserve_bytes / MiB:.0f} MB")
        if state is not self._health.state or reason != self._health.reason:
            if state is RecorderState.LOW_SPACE and self._health.state is not state:
                log.warning("recording_space_low", reason=reason)
            elif self._health.state is RecorderState.LOW_SPACE and state is RecorderState.OK:
                log.info("recording_space_recovered", log_dir=str(self._log_dir))
            self._health = RecorderHealth(state, reason, self._health.failures)

    def _set_failed(self, err: OSError) -> None:
        self._health = RecorderHealth(RecorderState.FAILED, f"{type(err).__name__}: {err}",
                                      self._health.failures + 1)

    def _report_drops(self) -> None:
        """Put in the file itself how many events it lacks."""
        with self._lock:
            dropped = self.stats.dropped
        if dropped > self._drops_reported and self._file is not None:
            t_ns = time.time_ns()
            message = f"recorder dropped {dropped - self._drops_reported} events"
            self._file.add(schemas.LOG, t_ns, encode(
                foxglove.log_message(t_ns, "warning", message, "cellctl.record")))
            self.stats.written += 1
            self._drops_reported = dropped

    def _maybe_split(self, now: float) -> None:
        f = self._file
        if f is not None and self._rotation.due(f.size(), now - f.opened,
                                                cycle_open=self._open_cycle is not None):
            self._close_file()
            self._open_file()

    # -- files -----------------------------------------------------------------------------

    def _open_file(self) -> None:
        t = datetime.now(UTC)
        path = self._log_dir / file_name(t)
        while path.exists():  # same millisecond: stay unique and sortable
            t += timedelta(milliseconds=1)
            path = self._log_dir / file_name(t)
        self._file_index += 1
        record = self._metadata.to_mcap()
        record.update(run_id=self._run_id, file_index=str(self._file_index),
                      opened_utc=t.isoformat(), previous_file=self.path.name if self.path else "")
        self._file = _File(path, record, self._chunk_bytes)
        self.path = path
        self.stats.files += 1
        self.stats.written += 1  # the "recording opened" line
        self._health = RecorderHealth(failures=self._health.failures)
        self._check_space()
        _fsync_dir(self._log_dir)
        log.info("recording_started", path=str(path), file_index=self._file_index)
        if self._metadata.calibration is not None:
            frames = foxglove.calibration_frames(self._metadata.calibration)
            if frames:
                self._file.add(schemas.TF, time.time_ns(),
                               encode(foxglove.frame_transforms(time.time_ns(), frames)))
                self.stats.written += 1
        # only now that the new file is open: a failed open deletes nothing
        prune(self._log_dir, path, self._retention, open_reserve=self._rotation.split_bytes)

    def _close_file(self) -> None:
        f, self._file = self._file, None
        if f is None:
            return
        try:
            f.close()
        except OSError as err:
            self.stats.errors += 1
            log.error("recording_finish_failed", path=str(f.path), error=str(err))

    def _reopen(self) -> bool:
        if time.monotonic() < self._retry_open:
            return False
        try:
            self._open_file()
        except OSError as err:
            self._retry_open = time.monotonic() + _RETRY_OPEN_SECONDS
            self.stats.errors += 1
            self._set_failed(err)
            log.error("recording_open_failed", log_dir=str(self._log_dir),
                      error=str(err))
            return False
        return True

    def _write_failed(self, err: OSError) -> None:
        self.stats.errors += 1
        self._set_failed(err)
        log.error("recording_write_failed_new_file", path=str(self.path),
                  error=str(err))
        f, self._file = self._file, None
        if f is not None:
            with contextlib.suppress(OSError):
                f.stream.close()
        self._retry_open = time.monotonic() + _RETRY_OPEN_SECONDS


def _with_calibration(metadata: RunMetadata, calibration: dict[str, Any] | None) -> RunMetadata:
    return dataclasses.replace(metadata, calibration=calibration)


def _fsync_dir(path: Path) -> None:
    """Make a new file's name durable too (a power cut must not lose the whole file)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
