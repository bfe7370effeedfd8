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

A file that cannot be opened is removed (a full disk leaves no empty files); one whose
write fails is cut back to its last whole chunk (the tolerant reader reads it as a cut
file), or removed when it held no cycle, calibration or fault. The writer retries the
open at its flush tick, with a back-off, so the record (and RECORDING_OK) comes back
when the space does, events or not. The robot link's PING/PONG lines become one
/robot/link summary per `link_summary_seconds` (the writer thread counts them: the
control path queues a line as before), unless `every_robot_line` asks for each line.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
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
from cellctl.io.backoff import Backoff
from cellctl.record import foxglove, payloads, schemas
from cellctl.record.chain import PrunedFile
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
    RobotLink,
    Solution,
    Transition,
    Window,
    encode,
    oat_dict,
)
from cellctl.record.rotation import (
    HOLDING_TOPICS,
    Retention,
    Rotation,
    file_name,
    prune,
    recording_files,
)
from cellctl.record.trail import (
    HEAD_RECORD,
    PRUNED_RECORD,
    SIGN_LINKS,
    SIGN_SECONDS,
    TAIL_RECORD,
    Trail,
    describe_pruned,
    load_or_create_key,
)
from cellctl.transform import Oat

log = structlog.get_logger()

MiB = 1024 * 1024
#: the open retried after a failure: doubling from the first to the last delay (s)
_RETRY_OPEN_SECONDS = (1.0, 8.0)
_KEEPALIVE = ("PING ", "PONG ")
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
    FAILED = "failed"  #: the last write or open failed; the writer retries at its flush tick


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

    def __init__(self, path: Path, metadata: dict[str, str], chunk_bytes: int,
                 trail: Trail) -> None:
        self.path = path
        self.trail = trail
        self.chunks = 0  #: chunks finished: the MCAP writer keeps an index entry for each
        self.written_end = 0  #: where the last finished chunk ends (a cut after a failure)
        self.holds = False  #: a cycle summary, calibration or fault was added
        #: the latest log time added: a message made by the writer itself (the link summary)
        #: is stamped no earlier, so the file's log times follow its write order, which is
        #: the order the hash chain folds and the order a reader of a cut file sees
        self.last_log_time = 0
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
            self.discard()  # a failed open leaves no file behind (a full disk: no debris)
            raise
        self.opened = time.monotonic()

    def add(self, topic: str, t_ns: int, data: bytes) -> None:
        channel = self.channels[topic]
        self.sequence[channel] += 1
        self.writer.add_message(channel, log_time=t_ns, data=data, publish_time=t_ns,
                                sequence=self.sequence[channel])
        self.dirty = True
        self.last_log_time = max(self.last_log_time, t_ns)
        if topic in HOLDING_TOPICS:
            self.holds = True

    def flush(self, fsync: bool) -> None:
        """Finish the chunk in progress so a reader (or a crash) sees it."""
        if self.dirty:
            self.chunks += 1
        self.writer.flush()
        self._write_head(close=False)
        if fsync:
            os.fsync(self.stream.fileno())
        self.dirty = False
        self.written_end = self.stream.tell()

    def _write_head(self, close: bool) -> None:
        """The chain head after the chunk just finished, when one is due (signed, a file's
        open or close: cellctl.record.trail's cadence); a cycle end writes none."""
        head = self.trail.head_record(self.path.name, self.stream.tell(), close=close)
        if head is not None:
            self.writer.add_metadata(HEAD_RECORD, head)
            self.stream.flush()
            if head["signature"]:  # the journal's copy of the head (docs/audits.md)
                log.info("recording_chain_signed", file=head["file"], head=head["head"],
                         links=head["links"])

    def discard(self) -> None:
        """After a failure: close without writing more, and remove the file."""
        with contextlib.suppress(OSError):
            self.stream.close()  # its buffer may fail to flush again: the file goes anyway
        with contextlib.suppress(OSError):
            self.path.unlink()

    def abandon(self) -> None:
        """After a write failure: close, and cut the file back to its last whole chunk (it
        reads as a file cut by a crash: everything before the failure), or remove it when
        it held nothing worth keeping."""
        if not self.holds:
            self.discard()
            return
        with contextlib.suppress(OSError):
            self.stream.close()
        with contextlib.suppress(OSError):
            os.truncate(self.path, self.written_end)

    def size(self) -> int:
        return self.stream.tell()

    def close(self) -> None:
        try:
            self.writer.flush()
            tail = self.trail.tail_record(self.path.name)
            if tail is not None:
                self.writer.add_metadata(TAIL_RECORD, tail)
            self._write_head(close=True)
            self.writer.finish()
            self.stream.flush()
            os.fsync(self.stream.fileno())
            self.written_end = self.stream.tell()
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
        split_chunks: int = 2000,
        markers_hz: float = 20.0,
        reserve_bytes: int = 0,
        signing_key: Path | None = None,
        sign_links: int = SIGN_LINKS,
        sign_seconds: float = SIGN_SECONDS,
        on_message: Callable[[str, int, bytes], None] | None = None,
        every_robot_line: bool = False,
        link_summary_seconds: float = 60.0,
    ) -> None:
        if queue_size < 1:
            raise ValueError("queue_size must be positive")
        self._log_dir = Path(log_dir)
        self._metadata = metadata
        self._rotation = Rotation(split_bytes, split_seconds, split_chunks)
        self._retention = Retention(retention_files, retention_bytes)
        self._flush_seconds = flush_seconds
        self._chunk_bytes = chunk_bytes
        #: free space below this is LOW_SPACE (checked at each open and flush tick; 0: never)
        self._reserve_bytes = reserve_bytes
        self._health = RecorderHealth()
        #: the Ed25519 key that signs the chain heads (cellctl.record.trail; None: unsigned)
        self._signing_key = signing_key
        #: the signing cadence (`recording.sign_links`, `recording.sign_seconds`)
        self._sign_links, self._sign_seconds = sign_links, sign_seconds
        self._trail = Trail(None, sign_links=sign_links, sign_seconds=sign_seconds)
        #: a tap given every message written, on the writer thread (`(topic, log_time_ns,
        #: json bytes)`: the live view); it must not block
        self._on_message = on_message
        #: bytes of the files closed so far (the open one's size is added on reading)
        self._closed_bytes = 0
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
        self._open_backoff = Backoff(*_RETRY_OPEN_SECONDS)
        self._drops_reported = 0
        self._every_robot_line = every_robot_line
        self._link = _LinkTally(int(link_summary_seconds * 1e9))

    @property
    def health(self) -> RecorderHealth:
        """The writer's last word on the record: cheap and thread-safe (no I/O here)."""
        return self._health

    @property
    def queue_depth(self) -> int:
        """Events waiting for the writer now."""
        return len(self._queue)

    @property
    def bytes_written(self) -> int:
        """Bytes in the recording files of this run, as of the last flush (at most a
        second old): the closed files and the open one."""
        f = self._file
        return self._closed_bytes + (f.written_end if f is not None else 0)

    # -- life cycle ------------------------------------------------------------------------

    def start(self) -> None:
        """Open the first file (raises OSError on a log dir that cannot be written) and start."""
        if self._thread is not None or self._closed:
            raise RuntimeError("a Recorder starts once")
        self._log_dir.mkdir(parents=True, exist_ok=True)
        self._trail = Trail(load_or_create_key(self._signing_key)
                            if self._signing_key is not None else None,
                            sign_links=self._sign_links, sign_seconds=self._sign_seconds)
        newest = recording_files(self._log_dir)
        self._trail.resume(newest[-1] if newest else None)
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
            if not messages:  # a PING/PONG counted into the link summary
                return
            cycle_id = payload.get("cycle_id")
            if cycle_id is not None:
                self._open_cycle = cycle_id
            if self._file is None and not self._reopen():
                with self._lock:
                    self.stats.dropped += 1
                return
            assert self._file is not None
            first, data = messages[0]  # the event itself (or the link summary a PING closed)
            messages[0] = (first, self._trail.chain(first, t_ns, data))
            for name, data in messages:
                self._file.add(name, t_ns, data)
            self.stats.written += len(messages)
            if self._on_message is not None:
                for name, data in messages:
                    self._on_message(name, t_ns, data)
        except OSError as err:
            self._write_failed(err)

    def _messages(self, topic: str, t_ns: int,
                  payload: Mapping[str, Any]) -> Iterator[tuple[str, bytes]]:
        """The message(s) an event becomes: itself (through its topic's codec) plus derived
        Foxglove views."""
        if topic == schemas.ROBOT_LINES and not self._every_robot_line and \
                payload["line"].startswith(_KEEPALIVE):
            # a period is over at a line's log time (or, the link silent, at a flush tick)
            summary = self._link.summary(t_ns, due_only=True)
            if summary is not None:
                yield schemas.ROBOT_LINK, payloads.ROBOT_LINK.encode(summary)
            self._link.take(payload["direction"], payload["line"], t_ns)
            return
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
            if self._file is None and not self._reopen():
                return
            self._report_drops()
            self._write_link_summary(time.time_ns())
            if self._file is not None:
                # an idle cell's head that has waited is signed here (no cycle end will),
                # and made durable like a cycle end (once per sign_seconds at most)
                signing = self._trail.sign_due(now)
                if self._file.dirty or signing:
                    self._file.flush(fsync=signing)
            self._maybe_split(now)
            if self._file is not None:
                self._check_space()
        except OSError as err:
            self._write_failed(err)

    def _check_space(self) -> None:
        """OK or LOW_SPACE from the free space of the log dir (a file is open: it writes);
        FAILED when not a byte is free. An idle cell writes little (the link summary once a
        minute), so the free space, not the next write, says that a full disk cannot take
        the next cycle's record, even with no reserve."""
        state, reason = RecorderState.OK, ""
        free: int | None
        try:
            free = shutil.disk_usage(self._log_dir).free
        except OSError as err:
            free, reason = None, f"free space unknown: {err}"
        if free == 0:
            state = RecorderState.FAILED
            reason = f"OSError: [Errno {errno.ENOSPC}] No space left on device: {self._log_dir}"
        elif self._reserve_bytes > 0 and (free is None or free < self._reserve_bytes):
            state = RecorderState.LOW_SPACE
            reason = reason or (f"{(free or 0) / MiB:.1f} MB free in {self._log_dir}, below "
                                f"the reserve of {self._reserve_bytes / MiB:.0f} MB")
        else:
            reason = ""
        was = self._health.state
        if state is not was or reason != self._health.reason:
            if state is RecorderState.FAILED and was is not state:
                log.error("recording_disk_full", log_dir=str(self._log_dir))
            elif state is RecorderState.LOW_SPACE and was is not state:
                log.warning("recording_space_low", reason=reason)
            elif was is not RecorderState.OK and state is RecorderState.OK:
                log.info("recording_space_recovered", log_dir=str(self._log_dir))
            failed = state is RecorderState.FAILED and was is not state
            self._health = RecorderHealth(state, reason, self._health.failures + failed)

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

    def _write_link_summary(self, t_ns: int, *, due_only: bool = True) -> None:
        """The robot link's summary for the period, when one is due (or at a close)."""
        summary = self._link.summary(t_ns, due_only=due_only)
        if summary is not None and self._file is not None:
            stamp = max(t_ns, self._file.last_log_time)
            data = self._trail.chain(schemas.ROBOT_LINK, stamp,
                                     payloads.ROBOT_LINK.encode(summary))
            self._file.add(schemas.ROBOT_LINK, stamp, data)
            self.stats.written += 1
            if self._on_message is not None:
                self._on_message(schemas.ROBOT_LINK, stamp, data)

    def _maybe_split(self, now: float) -> None:
        f = self._file
        if f is not None and self._rotation.due(f.size(), now - f.opened,
                                                cycle_open=self._open_cycle is not None,
                                                chunks=f.chunks):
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
                      opened_utc=t.isoformat(), previous_file=self.path.name if self.path else "",
                      **self._trail.open_file())
        self._file = _File(path, record, self._chunk_bytes, self._trail)
        self.path = path
        self.stats.files += 1
        self.stats.written += 1  # the "recording opened" line
        self._open_backoff.reset()
        self._health = RecorderHealth(failures=self._health.failures)
        self._check_space()
        _fsync_dir(self._log_dir)
        log.info("recording_started", path=str(path), file_index=self._file_index)
        if self._metadata.calibration is not None:
            frames = foxglove.calibration_frames(self._metadata.calibration)
            if frames:
                t_ns = time.time_ns()
                data = encode(foxglove.frame_transforms(t_ns, frames))
                self._file.add(schemas.TF, t_ns, data)
                self.stats.written += 1
                if self._on_message is not None:
                    self._on_message(schemas.TF, t_ns, data)
        # only now that the new file is open: a failed open deletes nothing
        described: dict[Path, PrunedFile] = {}
        for old in prune(self._log_dir, path, self._retention,
                         open_reserve=self._rotation.split_bytes,
                         before_delete=lambda p: described.update({p: describe_pruned(p)})):
            # retention is not tampering: the chain records what went
            self._file.writer.add_metadata(PRUNED_RECORD, self._trail.pruned(described[old]))

    def _close_file(self) -> None:
        if self._file is None:
            return
        with contextlib.suppress(OSError):
            self._write_link_summary(time.time_ns(), due_only=False)
        f, self._file = self._file, None
        try:
            f.close()
        except OSError as err:  # a footer half written: cut back to the last whole chunk
            self.stats.errors += 1
            log.error("recording_finish_failed", path=str(f.path), error=str(err))
            f.abandon()
        self._closed_bytes += f.written_end

    def _reopen(self) -> bool:
        if time.monotonic() < self._retry_open:
            return False
        try:
            self._open_file()
        except OSError as err:
            delay = self._open_backoff.next_delay()
            self._retry_open = time.monotonic() + delay
            self.stats.errors += 1
            self._set_failed(err)
            log.error("recording_open_failed", log_dir=str(self._log_dir),
                      error=str(err), retry_in_s=delay)
            return False
        return True

    def _write_failed(self, err: OSError) -> None:
        self.stats.errors += 1
        self._set_failed(err)
        log.error("recording_write_failed_new_file", path=str(self.path),
                  error=str(err))
        f, self._file = self._file, None
        if f is not None:
            f.abandon()
        self._retry_open = time.monotonic() + self._open_backoff.next_delay()


class _LinkTally:
    """The robot link's PING/PONG lines over a period (writer thread only): how many, and
    the slowest round trip (a PONG matched to its PING by the sequence number)."""

    _OUTSTANDING = 64  #: PINGs awaiting their PONG that are remembered (a dead link: no more)

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        self.since_ns: int | None = None
        self.pings = self.pongs = 0
        self.worst_ns: int | None = None
        self.sent: dict[str, int] = {}  #: PING sequence -> log time

    def take(self, direction: Direction, line: str, t_ns: int) -> None:
        if self.since_ns is None:
            self.since_ns = t_ns
        seq = line[5:]
        if direction == "tx":
            self.pings += 1
            if len(self.sent) >= self._OUTSTANDING:
                del self.sent[next(iter(self.sent))]
            self.sent[seq] = t_ns
            return
        self.pongs += 1
        sent = self.sent.pop(seq, None)
        if sent is not None and (self.worst_ns is None or t_ns - sent > self.worst_ns):
            self.worst_ns = t_ns - sent

    def summary(self, t_ns: int, *, due_only: bool) -> RobotLink | None:
        """The period's summary and a new period, if it is over (or `due_only` is False);
        None when no line came or the period runs on."""
        since = self.since_ns
        if since is None or (due_only and t_ns - since < self.period_ns):
            return None
        summary: RobotLink = {
            "since_ns": since, "until_ns": t_ns, "pings": self.pings, "pongs": self.pongs,
            "worst_round_trip_s": None if self.worst_ns is None else self.worst_ns / 1e9}
        self.since_ns, self.pings, self.pongs, self.worst_ns = None, 0, 0, None
        return summary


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
