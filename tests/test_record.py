"""The recorder and the tolerant reader: real files, real threads, a real kill -9."""

from __future__ import annotations

import json
import random
import signal
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from crash_helpers import kill_9_during_weld
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from synthetic import SyntheticCell, example_config

from cellctl.audit.replay import replay
from cellctl.audit.verify import Verdict
from cellctl.config import CellConfig
from cellctl.record import Recorder, RunMetadata, schemas
from cellctl.record import reader as reader_module
from cellctl.record.info import file_info
from cellctl.record.payloads import encode
from cellctl.record.reader import RecordingReader
from cellctl.record.recover import recover
from cellctl.record.rotation import file_name, recording_files
from cellctl.transform import Transform


@pytest.fixture(scope="module")
def config() -> CellConfig:
    return example_config()


def metadata(config: CellConfig) -> RunMetadata:
    return RunMetadata.for_run(config.config_text, config.recipes_json())


def record(log_dir: Path, config: CellConfig, cycles: int = 8, **kwargs: object) -> Recorder:
    """A calibration, then cycles of every recipe and outcome."""
    outcomes = ("ok", "ok", "markers", "ok", "limits", "ok", "estop")
    codes = sorted(config.recipes)
    with Recorder(log_dir, metadata(config), **kwargs) as recorder:  # type: ignore[arg-type]
        cell = SyntheticCell(recorder, config)
        cell.calibrate()
        for i in range(cycles):
            cell.cycle(codes[i % len(codes)], outcomes[i % len(outcomes)])  # type: ignore[arg-type]
    return recorder


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory, config: CellConfig) -> Path:
    recorder = record(tmp_path_factory.mktemp("rec"), config)
    assert recorder.path is not None and recorder.stats.dropped == 0
    return recorder.path


def messages(path: Path) -> list[tuple[str, int, bytes]]:
    return [(m.topic, m.log_time, m.data) for m in RecordingReader(path)]


def test_recorder_writes_a_file_that_replays(recording: Path, config: CellConfig) -> None:
    reader = RecordingReader(recording)
    topics = {m.topic for m in reader}
    assert reader.report.closed and not reader.report.damaged and reader.report.data_crc == "ok"
    assert {schemas.TRANSITION, schemas.MOCAP, schemas.SOLUTION, schemas.CYCLE, schemas.TF,
            schemas.MARKERS, schemas.ROBOT_LINES, schemas.ROBOT_MOTION, schemas.FAULT} <= topics
    run = reader.run_metadata()
    assert run is not None and run.problems() == []
    assert run.config_text == config.config_text
    assert run.recipes_sha256 == config.recipes_sha256
    assert run.config().recipes == config.recipes
    result = replay([recording])
    assert result.ok, result.problems
    assert result.counts == {"verified": 7, "fault reproduced": 2}  # the calibration + 8 cycles
    # the stock reader opens it too, index and all
    with open(recording, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == reader.report.messages


def test_every_message_validates_against_the_schema_it_names(recording: Path) -> None:
    reader = RecordingReader(recording)
    validators: dict[str, jsonschema.protocols.Validator] = {}
    count = 0
    for msg in reader:
        channel = next(c for c in reader.channels.values() if c.topic == msg.topic)
        assert channel.message_encoding == "json" and channel.schema_encoding == "jsonschema"
        if msg.topic not in validators:
            schema = json.loads(channel.schema_data)
            jsonschema.Draft202012Validator.check_schema(schema)
            validators[msg.topic] = jsonschema.Draft202012Validator(schema)
        validators[msg.topic].validate(msg.json())
        count += 1
    names = {c.topic: c.schema_name for c in reader.channels.values()}
    assert names[schemas.TF] == "foxglove.FrameTransforms"
    assert names[schemas.MARKERS] == "foxglove.SceneUpdate"
    assert names[schemas.LOG] == "foxglove.Log"
    assert count == reader.report.messages


def test_foxglove_fields_are_foxglove_s() -> None:
    """Our JSON schemas carry exactly the fields of Foxglove's own definitions."""
    fx = pytest.importorskip("foxglove_schemas_protobuf")
    from importlib import import_module

    def fields(name: str) -> set[str]:
        module = import_module(f"{fx.__name__}.{name}_pb2")
        return {f.name for f in getattr(module, name).DESCRIPTOR.fields}

    tf = schemas.FRAME_TRANSFORMS["properties"]["transforms"]["items"]
    entity = schemas.SCENE_ENTITY["properties"]
    assert set(tf["properties"]) == fields("FrameTransform")
    assert set(schemas.FRAME_TRANSFORMS["properties"]) == fields("FrameTransforms")
    assert set(schemas.SCENE_UPDATE["properties"]) == fields("SceneUpdate")
    assert set(entity) == fields("SceneEntity")
    assert set(entity["spheres"]["items"]["properties"]) == fields("SpherePrimitive")
    assert set(entity["texts"]["items"]["properties"]) == fields("TextPrimitive")
    deletion = schemas.SCENE_UPDATE["properties"]["deletions"]["items"]["properties"]
    assert set(deletion) == fields("SceneEntityDeletion")
    assert set(schemas.LOG_SCHEMA["properties"]) == fields("Log")


def test_tf_frames_agree_with_the_solution(recording: Path, config: CellConfig) -> None:
    """camera->home->tool_target and camera->valve->plate_target are the same chain, in metres."""
    msgs = list(RecordingReader(recording, topics={schemas.TF, schemas.SOLUTION}))
    solution = next(m.json() for m in msgs if m.topic == schemas.SOLUTION)
    i = next(i for i, m in enumerate(msgs) if m.topic == schemas.SOLUTION)
    tf = msgs[i + 1].json()["transforms"]
    frames = {(t["parent_frame_id"], t["child_frame_id"]): t for t in tf}

    def transform(t: dict) -> Transform:
        q = t["rotation"]
        x, y, z, w = q["x"], q["y"], q["z"], q["w"]
        r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        tr = t["translation"]
        return Transform(r, np.array([tr["x"], tr["y"], tr["z"]]) * 1000.0)

    tool = transform(frames["camera", "home"]) @ transform(frames["home", "tool_target"])
    plate = transform(frames["camera", "valve"]) @ transform(frames["valve", "plate_target"])
    hp = solution["recipe"]["plate_thickness"]
    hf = config.tool.flange_thickness
    expected = tool @ Transform.from_translation(0.0, 0.0, -(hp + hf))
    dt, dr = expected.distance_to(plate)
    assert dt < 1e-6 and dr < 1e-6
    motion = Transform.from_list(solution["solution"]["motion"])
    assert transform(frames["home", "tool_target"]).distance_to(motion)[0] < 1e-6


def _chunk_ends(path: Path) -> list[tuple[int, int]]:
    """(end offset, messages) of every chunk of a closed file, from its index."""
    out = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(index.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            count = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            out.append((index.chunk_start_offset + index.chunk_length, count))
    return out


@pytest.fixture(params=["4 MiB", "small"])
def block(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """The reader's block size: the default (a test file fits in one block) and one far
    smaller than a chunk, so that records straddle blocks and the CRCs span refills."""
    if request.param == "small":
        monkeypatch.setattr(reader_module, "_BLOCK", 97)


def test_a_file_cut_anywhere_gives_back_everything_before_the_cut(
    recording: Path, tmp_path: Path, block: None
) -> None:
    data = recording.read_bytes()
    full = messages(recording)
    ends = _chunk_ends(recording)
    rng = random.Random(11)
    cuts = [0, 5, 8, 9, 100, len(data) - 1, *(e for e, _ in ends[:3]),
            *(rng.randrange(len(data)) for _ in range(40))]
    cut_file = tmp_path / "cut.mcap"
    for cut in cuts:
        cut_file.write_bytes(data[:cut])
        reader = RecordingReader(cut_file)
        got = [(m.topic, m.log_time, m.data) for m in reader]
        expected = sum(n for end, n in ends if end <= cut)
        assert got == full[:expected], f"cut at {cut}"
        assert not reader.report.closed
        assert reader.report.bytes_read <= cut
        if cut >= 8:
            assert not reader.report.damaged and reader.report.end, f"cut at {cut}"


def test_any_changed_byte_is_detected(recording: Path, tmp_path: Path, block: None) -> None:
    data = recording.read_bytes()
    rng = random.Random(5)
    flipped = tmp_path / "flipped.mcap"
    positions = [0, 9, len(data) - 1, len(data) - 30, *(rng.randrange(len(data)) for _ in "x" * 60)]
    for pos in positions:
        changed = bytearray(data)
        changed[pos] ^= 1 << rng.randrange(8)
        flipped.write_bytes(changed)
        reader = RecordingReader(flipped)
        for _ in reader:
            pass
        assert reader.report.damaged, f"byte {pos} changed unnoticed"


def test_a_changed_message_fails_the_replay(recording: Path, tmp_path: Path) -> None:
    ends = _chunk_ends(recording)
    end, _ = ends[len(ends) // 2]
    data = bytearray(recording.read_bytes())
    data[end - 40] ^= 0x04  # inside a chunk's compressed messages
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(data)
    result = replay([damaged])
    assert not result.ok
    assert any("chunk" in p for p in result.files[0].problems)
    # the chunks before and after the damaged one still replay
    assert result.counts["verified"] + result.counts["fault reproduced"] >= 7


def test_a_damaged_first_chunk_does_not_orphan_the_rest(recording: Path, tmp_path: Path) -> None:
    """The channel definitions live in the first chunk; a closed file repeats them."""
    (first_end, lost), *_ = _chunk_ends(recording)
    data = bytearray(recording.read_bytes())
    data[first_end - 20] ^= 0x01
    damaged = tmp_path / "first.mcap"
    damaged.write_bytes(data)
    reader = RecordingReader(damaged)
    got = [(m.topic, m.log_time, m.data) for m in reader]
    assert reader.report.damaged
    assert got == messages(recording)[lost:]


def test_files_split_by_size_and_keep_the_newest(tmp_path: Path, config: CellConfig) -> None:
    recorder = record(tmp_path, config, cycles=24, split_bytes=24_000, retention_files=3)
    files = recording_files(tmp_path)
    assert recorder.stats.files >= 5 and len(files) == 3
    assert files[-1] == recorder.path
    indices = []
    for path in files:
        reader = RecordingReader(path)
        for _ in reader:
            pass
        assert reader.report.closed and not reader.report.damaged
        record_ = dict(reader.metadata)[schemas.RUN_METADATA]
        indices.append(int(record_["file_index"]))
        run = reader.run_metadata()
        assert run is not None and run.calibration is not None  # carried into every split
    assert indices == sorted(indices) and indices[-1] == recorder.stats.files
    result = replay(files)  # cycles never straddle a split: none is incomplete
    assert result.ok and result.rows and "incomplete" not in result.counts


def test_files_split_by_age(tmp_path: Path, config: CellConfig) -> None:
    with Recorder(tmp_path, metadata(config), split_seconds=0.2) as recorder:
        cell = SyntheticCell(recorder, config)
        cell.calibrate()
        cell.cycle(101)
        time.sleep(0.3)
        cell.cycle(102)
    assert recorder.stats.files >= 2
    files = recording_files(tmp_path)
    assert len(files) == recorder.stats.files
    assert [p.name for p in files] == sorted(p.name for p in files)
    assert replay(files).counts["verified"] == 3


def test_retention_by_size_deletes_the_oldest_closed_files(tmp_path: Path,
                                                           config: CellConfig) -> None:
    """Five closed files of 100 kB and the new one counted at its split size (100 kB):
    600 kB against 400 kB allowed, so the two oldest go and the newest three stay."""
    old = [tmp_path / file_name(datetime(2026, 1, day, tzinfo=UTC)) for day in range(1, 6)]
    for path in old:
        path.write_bytes(b"\0" * 100_000)
    with Recorder(tmp_path, metadata(config), split_bytes=100_000,
                  retention_bytes=400_000) as recorder:
        SyntheticCell(recorder, config).calibrate()
    files = recording_files(tmp_path)
    assert files[:-1] == old[2:] and files[-1] == recorder.path
    with Recorder(tmp_path, metadata(config), retention_files=2) as recorder:  # by count
        SyntheticCell(recorder, config).calibrate()
    assert recording_files(tmp_path)[-2:] == [files[-1], recorder.path]
    assert len(recording_files(tmp_path)) == 2


def test_a_full_queue_drops_and_counts_without_blocking(tmp_path: Path,
                                                        config: CellConfig) -> None:
    recorder = Recorder(tmp_path, metadata(config), queue_size=10)
    markers = np.zeros((10, 3))
    # the writer is not running: the queue fills after 10 events and then refuses
    caller = threading.Thread(target=lambda: [
        recorder.mocap_frame("c1", "measure", i, 0.0, 0.0, markers) for i in range(2000)])
    caller.start()
    caller.join(timeout=30)
    assert not caller.is_alive(), "a recorder call blocked"
    assert recorder.stats.queued == 10 and recorder.stats.dropped == 1990
    recorder.start()
    recorder.close()
    logs = [m.json()["message"] for m in RecordingReader(recorder.path, topics={schemas.LOG})]
    frames = list(RecordingReader(recorder.path, topics={schemas.MOCAP}))
    assert len(frames) == 10
    assert any("dropped 1990" in line for line in logs)  # the file says what it lacks


def test_small_blocks_read_the_same(recording: Path, block: None) -> None:
    reader = RecordingReader(recording)
    assert [(m.topic, m.log_time, m.data) for m in reader] == messages(recording)
    assert reader.report.closed and reader.report.data_crc == "ok" and not reader.report.damaged


def test_encode_is_compact_json_with_null_for_non_finite() -> None:
    from typing import NamedTuple

    class Pair(NamedTuple):
        a: float
        b: float

    payload = {
        "array": np.array([[1.5, np.nan], [np.inf, -2.0]]),
        "transposed": np.arange(6.0).reshape(2, 3).T,  # not C-contiguous
        "scalars": [np.float64(0.1), np.int64(7), np.bool_(True)],
        "floats": [0.1 + 0.2, 1e-7, 1e22, float("nan"), -float("inf")],
        "pair": Pair(1.0, 2.0),
        "int_keys": {1: "x"},
        "set": {"b", "a"},
        "when": datetime(2025, 3, 2, 6, 15, tzinfo=UTC),
        "big": 2**70,  # beyond orjson: the stdlib path
    }
    for case in (payload, {k: v for k, v in payload.items() if k != "big"}):
        data = encode(case)
        assert b", " not in data and b": " not in data  # compact
        assert b"NaN" not in data and b"Infinity" not in data
        got = json.loads(data)
        assert got["array"] == [[1.5, None], [None, -2.0]]
        assert got["transposed"] == [[0.0, 3.0], [1.0, 4.0], [2.0, 5.0]]
        assert got["scalars"] == [0.1, 7, True]
        assert got["floats"] == [0.1 + 0.2, 1e-7, 1e22, None, None]
        assert got["pair"] == [1.0, 2.0] and got["int_keys"] == {"1": "x"}
        assert got["set"] == ["a", "b"] and got["when"] == "2025-03-02 06:15:00+00:00"
    assert json.loads(encode(payload))["big"] == 2**70


def test_a_cycle_end_is_on_disk_without_waiting_for_the_flush(tmp_path: Path,
                                                              config: CellConfig) -> None:
    """end_cycle wakes the writer, which finishes the chunk and fsyncs: the cycle is readable
    from the file while the recorder runs, though the periodic flush is an hour away."""
    with Recorder(tmp_path, metadata(config), flush_seconds=3600.0) as recorder:
        recorder.transition("c1", "Calibrated", "Measuring", "start")
        recorder.cycle_summary({"cycle_id": "c1", "result": "ok"})
        recorder.end_cycle("c1")
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            assert recorder.path is not None
            found = [m.json() for m in RecordingReader(recorder.path, topics={schemas.CYCLE})]
            if found:
                break
            time.sleep(0.01)
        # the summary as given, sealing the chain link of the one transition before it
        assert [{k: v for k, v in m.items() if k != "chain"} for m in found] == [
            {"cycle_id": "c1", "result": "ok"}]
        assert found[0]["chain"]["messages"] == 1


def test_events_after_an_idle_stretch_are_written_at_once_not_at_the_tick(
        tmp_path: Path, config: CellConfig) -> None:
    """With nothing to write the writer stops its 0.1 s rounds (the CPU of an idle cell is
    in bench/cycle.py); the first event after that wakes it, so events do not wait for
    the tick."""
    with Recorder(tmp_path, metadata(config), flush_seconds=3600.0) as recorder:
        time.sleep(0.3)  # idle: the writer dozes
        for n in range(1, 4):
            written = recorder.stats.written
            recorder.transition("c1", "Calibrated", "Measuring", f"start {n}")
            deadline = time.monotonic() + 2.0  # far below the hour to the tick
            while recorder.stats.written == written:
                assert time.monotonic() < deadline, f"event {n} waits for the tick"
                time.sleep(0.01)
            time.sleep(0.3)


def test_nan_markers_are_recorded_as_null_and_read_back_as_nan(tmp_path: Path,
                                                              config: CellConfig) -> None:
    with Recorder(tmp_path, metadata(config)) as recorder:
        recorder.mocap_frame("c1", "measure", 1, 0.0, 0.0,
                             np.array([[1.0, np.nan, 3.0], [np.inf, 5.0, 6.0]]))
    (msg,) = RecordingReader(recorder.path, topics={schemas.MOCAP})
    assert msg.json()["markers"] == [[1.0, None, 3.0], [None, 5.0, 6.0]]
    from cellctl.record.payloads import frame_array
    assert np.isnan(frame_array(msg.json()["markers"])[0, 1])



def test_kill_9_mid_cycle_loses_only_that_cycle(tmp_path: Path) -> None:
    log_dir = tmp_path / "logs"
    # cycles 1-3 done, 4 in progress
    returncode = kill_9_during_weld(tmp_path, log_dir, 4, 104)
    assert returncode == -signal.SIGKILL
    (path,) = recording_files(log_dir)
    result = replay([path])
    assert not result.files[0].closed and not result.files[0].damaged
    verdicts = {r.cycle_id: r.verdict for r in result.rows}
    assert verdicts["cal-0"] is Verdict.VERIFIED
    for cycle_id in ("c000001", "c000002", "c000003"):
        assert verdicts[cycle_id] is Verdict.VERIFIED
    assert verdicts.get("c000004", Verdict.INCOMPLETE) is Verdict.INCOMPLETE
    assert result.ok  # a crash is not damage: what was completed is all there


def test_recover_writes_a_clean_indexed_copy(recording: Path, tmp_path: Path) -> None:
    data = recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    copy = tmp_path / "copy.mcap"
    report = recover(cut, copy)
    assert report.messages > 0 and not report.closed
    assert messages(copy) == messages(cut)
    info = file_info(copy)
    assert info.indexed and info.messages == report.messages
    assert schemas.RECOVERED_METADATA in info.metadata
    assert info.metadata[schemas.RECOVERED_METADATA]["bytes_read"] == str(report.bytes_read)
    audit = replay([copy])  # issue 13: a recovered copy fails unless accepted, and says so
    assert not audit.ok and str(copy) in audit.recovered
    assert all(row.recovered for row in audit.rows)
    assert replay([copy], accept_recovered=True).ok
    with pytest.raises(FileExistsError):
        recover(cut, copy)


def test_info_reads_the_index_or_says_it_scanned(recording: Path, tmp_path: Path) -> None:
    info = file_info(recording)
    full = RecordingReader(recording)
    for _ in full:
        pass
    assert info.indexed and info.messages == full.report.messages
    assert info.cycles == full.report.topics[schemas.CYCLE] == 8
    assert info.faults == full.report.topics[schemas.FAULT]
    assert info.first_ns == full.report.first_ns and info.last_ns == full.report.last_ns
    run = info.run()
    assert run is not None and run.software_version
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recording.read_bytes()[:-100])
    scanned = file_info(cut)
    assert not scanned.indexed and "scanned" in scanned.scan_note
    assert scanned.cycles == 8 and scanned.run() is not None


def test_log_lines_reach_the_recording_as_foxglove_logs(tmp_path: Path,
                                                        config: CellConfig) -> None:
    import structlog

    with Recorder(tmp_path, metadata(config)) as recorder:
        logger = structlog.wrap_logger(
            structlog.ReturnLogger(),
            processors=[structlog.processors.add_log_level, recorder.structlog_processor,
                        structlog.processors.JSONRenderer()])
        logger.warning("robot_stop_sent", cycle_id="c7", reason="guard")
        recorder.log("error", "fault", code=5)
    logs = [m.json() for m in RecordingReader(recorder.path, topics={schemas.LOG})]
    by_message = {entry["message"]: entry for entry in logs}
    assert by_message['robot_stop_sent cycle_id="c7" reason="guard"']["level"] == 3  # WARNING
    assert by_message["fault code=5"]["level"] == 4  # ERROR
