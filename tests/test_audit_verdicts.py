"""Issue 13, items 1 and 6: verdicts that say what is known, and the recording format versions.

Every file here is made by the recorder (SyntheticCell) and then damaged, cut or recovered,
or written by the plain mcap writer without cellctl's metadata. tests/data holds a small
file of each older format version, which today's recorder can no longer write
(format-v1.mcap was written by the code at commit 82f9c85, format-v2.mcap by the recorder
of version 2); today's version is recorded here (`version_file`) the same way: SyntheticCell's
calibrate(frames=30) then cycles 101 ok, 102 ok, 103 markers, 104 limits, 105 estop of
frames=5, the same seed, so the same cycles in each. A format version bump keeps a file
of the version it leaves (`test_every_older_format_version_has_its_file`).
"""

from __future__ import annotations

import dataclasses
import json
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zstandard
from mcap.writer import Writer
from synthetic import SyntheticCell, example_config

from cellctl.audit.replay import replay
from cellctl.audit.verify import Verdict
from cellctl.cli import main
from cellctl.config import CellConfig
from cellctl.record import Recorder, RunMetadata, payloads, schemas
from cellctl.record.info import file_info
from cellctl.record.metadata import FORMAT_VERSION, FORMAT_VERSIONS
from cellctl.record.reader import MAGIC

DATA = Path(__file__).parent / "data"
_CHUNK_OP, _DATA_END_OP = 0x06, 0x0F


@pytest.fixture(scope="module")
def config() -> CellConfig:
    return example_config()


def _record(path: Path, config: CellConfig, chunk_bytes: int = 1 << 20) -> Path:
    metadata = RunMetadata.for_run(config.config_text, config.recipes_json())
    with Recorder(path, metadata, chunk_bytes=chunk_bytes) as recorder:
        cell = SyntheticCell(recorder, config)
        cell.calibrate(frames=30)
        for code, outcome in ((101, "ok"), (102, "ok"), (103, "markers"), (104, "ok")):
            cell.cycle(code, outcome, frames=5)  # type: ignore[arg-type]
    assert recorder.path is not None
    return recorder.path


#: the cycles of every format version's file: (valve code, outcome)
_VERSION_CYCLES = ((101, "ok"), (102, "ok"), (103, "markers"), (104, "limits"), (105, "estop"))


@pytest.fixture(scope="module")
def version_file(tmp_path_factory: pytest.TempPathFactory,
                 config: CellConfig) -> Callable[[int], Path]:
    """The file of a format version: tests/data's for an older one, today's recorded."""
    metadata = RunMetadata.for_run(config.config_text, config.recipes_json())
    with Recorder(tmp_path_factory.mktemp("today"), metadata) as recorder:
        cell = SyntheticCell(recorder, config)
        cell.calibrate(frames=30)
        for code, outcome in _VERSION_CYCLES:
            cell.cycle(code, outcome, frames=5)  # type: ignore[arg-type]
    today = recorder.path
    assert today is not None
    return lambda version: today if version == FORMAT_VERSION else DATA / f"format-v{version}.mcap"


def test_every_older_format_version_has_its_file() -> None:
    assert sorted(p.name for p in DATA.glob("format-v*.mcap")) == [
        f"format-v{v}.mcap" for v in sorted(FORMAT_VERSIONS) if v < FORMAT_VERSION]


@pytest.fixture(scope="module")
def small_chunks(tmp_path_factory: pytest.TempPathFactory, config: CellConfig) -> Path:
    """A recording whose cycles span several chunks, as a long window does on a cell."""
    return _record(tmp_path_factory.mktemp("chunks"), config, chunk_bytes=512)


def _chunks(data: bytes) -> list[tuple[int, int, bytes]]:
    """(offset, record length, decompressed records) of every chunk of an MCAP file."""
    found, offset = [], 8
    while offset + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, offset)
        if opcode == _CHUNK_OP:
            body = data[offset + 9: offset + 9 + length]
            size = struct.unpack_from("<Q", body, 16)[0]
            name_length = struct.unpack_from("<I", body, 28)[0]
            start = 32 + name_length + 8
            raw = zstandard.ZstdDecompressor().decompress(body[start:], max_output_size=size)
            found.append((offset, length, raw))
        if opcode == _DATA_END_OP:
            break
        offset += 9 + length
    return found


def _lose_all_but_the_summary(path: Path, cycle_id: str) -> Path:
    """Damage every chunk holding a message of `cycle_id` except the one with its summary."""
    data = bytearray(path.read_bytes())
    tag = f'"cycle_id":"{cycle_id}"'.encode()
    hit = 0
    for offset, length, raw in _chunks(bytes(data)):
        if tag in raw and b'"result":' not in raw:
            data[offset + 9 + length - 20] ^= 0xFF  # inside the compressed records
            hit += 1
    assert hit, "the cycle's messages span more than its summary's chunk"
    damaged = path.with_name(f"lost-{cycle_id}.mcap")
    damaged.write_bytes(data)
    return damaged


def _foreign(path: Path) -> Path:
    """An MCAP file with a cellctl topic, written by the plain mcap writer: no run metadata."""
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="someone else")
        schema = writer.register_schema("x", "jsonschema", b"{}")
        channel = writer.register_channel(schemas.CYCLE, "json", schema)
        writer.add_message(channel, log_time=1, publish_time=1, data=json.dumps(
            {"cycle_id": "c1", "result": "ok", "motion": None}).encode())
        writer.finish()
    return path


def test_a_file_without_run_metadata_is_not_a_cellctl_recording(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    foreign = _foreign(tmp_path / "foreign.mcap")
    result = replay([foreign])
    assert not result.ok
    assert any("not a cellctl recording" in p for p in result.problems)
    assert main(["replay", str(foreign)]) == 1
    assert "not a cellctl recording" in capsys.readouterr().out
    assert main(["info", str(foreign)]) == 1
    out = capsys.readouterr().out
    assert "NOT A CELLCTL RECORDING" in out and "closed by the recorder" not in out


def test_a_foreign_file_with_no_audited_topic_is_not_a_cellctl_recording(tmp_path: Path) -> None:
    path = tmp_path / "other.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="someone else")
        channel = writer.register_channel("/imu", "json", 0)
        writer.add_message(channel, log_time=1, publish_time=1, data=b"{}")
        writer.finish()
    result = replay([path])
    assert not result.ok and result.rows == []
    assert any("not a cellctl recording" in p for p in result.problems)


def test_a_summary_s_move_without_its_records_is_unverifiable(small_chunks: Path) -> None:
    damaged = _lose_all_but_the_summary(small_chunks, "c000002")
    result = replay([damaged])
    row = next(r for r in result.rows if r.cycle_id == "c000002")
    assert row.result == "ok" and row.verdict == Verdict.UNVERIFIABLE
    assert "summary records a MOVE" in row.detail and "the solution" in row.detail
    assert not result.ok
    others = {r.cycle_id: r.verdict for r in result.rows if r.cycle_id != "c000002"}
    assert others["c000001"] == Verdict.VERIFIED and others["c000004"] == Verdict.VERIFIED


def test_a_recovered_copy_reports_its_damage_on_every_cycle_and_fails(
        small_chunks: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    damaged = _lose_all_but_the_summary(small_chunks, "c000002")
    copy = tmp_path / "copy.mcap"
    assert main(["recover", str(damaged), str(copy)]) == 0
    capsys.readouterr()
    result = replay([copy])
    assert str(copy) in result.recovered and "CRC" in result.recovered[str(copy)]
    assert result.rows and all(r.recovered for r in result.rows)
    lost = next(r for r in result.rows if r.cycle_id == "c000002")
    assert lost.verdict == Verdict.UNVERIFIABLE  # the case: was "not solved", AUDIT OK
    assert not result.ok
    # accepting the copy does not make the lost cycle verifiable
    assert not replay([copy], accept_recovered=True).ok
    assert main(["replay", str(copy), "--accept-recovered"]) == 1
    out = capsys.readouterr().out
    assert "RECOVERED:" in out and "(recovered copy)" in out and "AUDIT FAILED" in out
    assert main(["info", str(copy)]) == 0
    out = capsys.readouterr().out
    assert "cellctl recover" in out and "closed by the recorder" not in out
    assert "recovered: recovered copy of" in out


def test_accept_recovered_passes_a_clean_copy_and_still_prints_it(
        small_chunks: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(small_chunks.read_bytes()[:-3000])  # killed: the footer never written
    copy = tmp_path / "copy.mcap"
    assert main(["recover", str(cut), str(copy)]) == 0
    capsys.readouterr()
    assert main(["replay", str(copy)]) == 1
    assert "AUDIT FAILED" in capsys.readouterr().out
    assert main(["replay", str(copy), "--accept-recovered"]) == 0
    out = capsys.readouterr().out
    assert "RECOVERED:" in out and "AUDIT OK (recovered copies accepted)" in out
    assert main(["replay", str(copy), "--accept-recovered", "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["recovered"] and all(c["recovered"] for c in doc["cycles"])


@pytest.mark.parametrize("content", [b"", b"hello, not a recording\n",
                                     MAGIC + b"garbage that is no record"])
def test_recover_of_nothing_readable_exits_1_and_writes_nothing(
        tmp_path: Path, content: bytes, capsys: pytest.CaptureFixture[str]) -> None:
    source = tmp_path / "in.mcap"
    source.write_bytes(content)
    target = tmp_path / "out.mcap"
    assert main(["recover", str(source), str(target)]) == 1
    assert "cellctl recover:" in capsys.readouterr().err
    assert not target.exists() and list(tmp_path.iterdir()) == [source]


def test_info_checks_every_crc_without_being_asked(
        small_chunks: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = small_chunks.read_bytes()
    assert main(["info", str(small_chunks)]) == 0
    assert "indexed (closed by the recorder), CRCs checked" in capsys.readouterr().out
    offset, length, _ = _chunks(data)[3]
    chunk = bytearray(data)
    chunk[offset + 9 + length - 20] ^= 0x01
    (tmp_path / "chunk.mcap").write_bytes(chunk)
    summary = bytearray(data)
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]
    summary[summary_start + 20] ^= 0x01  # a byte of the summary section, not the footer
    (tmp_path / "summary.mcap").write_bytes(summary)
    for name, says in (("chunk", "chunk"), ("summary", "summary CRC mismatch")):
        info = file_info(tmp_path / f"{name}.mcap")
        assert any(says in p for p in info.problems), (name, info.problems)
        assert main(["info", str(tmp_path / f"{name}.mcap")]) == 1
        out = capsys.readouterr().out
        assert "DAMAGE" in out and "closed by the recorder)" not in out


def test_info_says_when_no_calibration_was_in_force_at_file_open(
        small_chunks: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(small_chunks)]) == 0
    out = capsys.readouterr().out
    assert "calibration: none at file open" in out
    assert f"recording format {FORMAT_VERSION}" in out


def test_info_fails_on_altered_run_metadata(tmp_path: Path, config: CellConfig,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    altered = dataclasses.replace(RunMetadata.for_run(config.config_text, config.recipes_json()),
                                  config_sha256="0" * 64)
    with Recorder(tmp_path, altered) as recorder:
        SyntheticCell(recorder, config).calibrate(frames=30)
    assert recorder.path is not None
    assert main(["info", str(recorder.path)]) == 1
    assert "METADATA ALTERED" in capsys.readouterr().out
    assert not replay([recorder.path]).ok


# -- a file and its recovered copy read together ------------------------------------------------


def _with_copy(original: Path, log_dir: Path) -> tuple[Path, Path]:
    """`original` in `log_dir` beside the copy `cellctl recover` makes of it."""
    log_dir.mkdir()
    moved = log_dir / original.name
    moved.write_bytes(original.read_bytes())
    copy = log_dir / f"{original.stem}.recovered.mcap"
    assert main(["recover", str(moved), str(copy)]) == 0
    return moved, copy


def _summary_damaged(path: Path, target: Path) -> Path:
    """`path` with a byte of its summary section changed: damaged, every message readable."""
    data = bytearray(path.read_bytes())
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]
    data[summary_start + 20] ^= 0x01
    target.write_bytes(data)
    return target


def test_a_file_and_its_recovered_copy_are_the_same_cycles_not_a_fork(
        small_chunks: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    damaged = _summary_damaged(small_chunks, tmp_path / small_chunks.name)
    original, copy = _with_copy(damaged, tmp_path / "logs")
    alone = replay([copy])
    capsys.readouterr()
    result = replay([original, copy])
    assert not any("fork" in p for p in result.chain.problems) and result.chain.ok
    # counted once: the copy's cycles, each marked, and none of them again from the original
    assert [r.cycle_id for r in result.rows] == [r.cycle_id for r in alone.rows]
    assert all(r.recovered and r.file == copy.name for r in result.rows)
    assert not result.problems and not any("more than one cycle" in n for n in result.notes)
    assert result.chain.copied == {original.name: copy.name}
    assert result.chain.links == alone.chain.links
    assert "the same" in result.chain.files[original.name]
    assert any(f.path == original and f.damaged for f in result.files)
    # the original's damage is the copy's: it fails, and passes only accepted knowingly
    assert not result.ok and replay([original, copy], accept_recovered=True).ok
    assert main(["replay", str(tmp_path / "logs")]) == 1
    out = capsys.readouterr().out
    assert f"its recovered copy {copy.name} is read in its place" in out
    assert f"the same {alone.chain.links} links as its recovered copy {copy.name}" in out
    assert "RECOVERED:" in out and "AUDIT FAILED" in out and "fork" not in out
    assert main(["replay", str(tmp_path / "logs"), "--accept-recovered"]) == 0
    assert "AUDIT OK (recovered copies accepted)" in capsys.readouterr().out
    one = main(["replay", str(tmp_path / "logs"), "--jobs", "1", "--json", "-"])
    json_one = capsys.readouterr().out
    assert main(["replay", str(tmp_path / "logs"), "--jobs", "2", "--json", "-"]) == one
    assert capsys.readouterr().out == json_one
    assert json.loads(json_one)["chain"]["copied"] == {original.name: copy.name}


def test_a_damaged_file_and_its_copy_count_the_lost_cycle_once_and_fail(
        small_chunks: Path, tmp_path: Path) -> None:
    original, copy = _with_copy(_lose_all_but_the_summary(small_chunks, "c000002"),
                                tmp_path / "logs")
    result = replay([original, copy], accept_recovered=True)
    lost = [r for r in result.rows if r.cycle_id.startswith("c000002")]
    assert len(lost) == 1 and lost[0].verdict == Verdict.UNVERIFIABLE and lost[0].recovered
    assert result.chain.copied == {original.name: copy.name}
    assert not result.ok  # accepting the copy does not make the lost cycle verifiable


def test_an_original_edited_after_its_copy_was_made_is_judged_itself(
        small_chunks: Path, tmp_path: Path) -> None:
    """The copy holds the link hashes as recorded; an edit of the original afterwards (a
    frame's number changed, every CRC written again) leaves those hashes but not what they
    recompute to: the original is not left to its copy, and its edit is found."""
    from test_chain import rewrite  # the plain mcap writer, fresh CRCs

    original, copy = _with_copy(small_chunks, tmp_path / "logs")
    assert replay([original, copy], accept_recovered=True).ok

    def edit(msgs: list[Any]) -> list[Any]:
        at = next(i for i, m in enumerate(msgs) if m[0] == schemas.MOCAP
                  and b'"cycle_id":"c000002"' in m[3])
        topic, t, seq, data = msgs[at]
        msgs[at] = (topic, t, seq, data.replace(b'"frame":', b'"frame":1', 1))
        return msgs

    rewrite(original, edit)
    result = replay([original, copy], accept_recovered=True)
    assert not result.ok and result.chain.copied == {}
    assert "its messages were changed" in result.chain.cycles["c000002"]


def test_a_copy_without_its_original_s_links_is_not_the_same_cycles(
        small_chunks: Path, tmp_path: Path) -> None:
    cut = tmp_path / "logs" / small_chunks.name
    cut.parent.mkdir()
    data = small_chunks.read_bytes()
    last = max(offset for offset, _, raw in _chunks(data) if b'"result":' in raw)
    cut.write_bytes(data[:last])  # killed before the last cycle's summary reached the disk
    copy = tmp_path / "logs" / "copy.mcap"
    assert main(["recover", str(cut), str(copy)]) == 0
    cut.write_bytes(data)  # the file of that name holds more links
    result = replay([cut, copy], accept_recovered=True)
    assert not result.ok and result.chain.copied == {}
    assert any("copy.mcap: chain: a recovered copy of" in p and "not in it" in p
               for p in result.chain.problems)


def test_a_recovered_copy_larger_than_a_chunk_is_still_a_recovered_copy(
        tmp_path: Path, config: CellConfig) -> None:
    """The copy's damage record is written after its messages: past its first chunks."""
    metadata = RunMetadata.for_run(config.config_text, config.recipes_json())
    with Recorder(tmp_path, metadata) as recorder:
        cell = SyntheticCell(recorder, config)
        cell.calibrate(frames=30)
        for i in range(70):
            cell.cycle(101 + i % 4, frames=100)
    assert recorder.path is not None
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorder.path.read_bytes()[:-3000])
    copy = tmp_path / "copy.mcap"
    assert main(["recover", str(cut), str(copy)]) == 0
    assert len(_chunks(copy.read_bytes())) > 1
    result = replay([copy])
    assert str(copy) in result.recovered and len(result.rows) == 71  # and the calibration
    assert all(r.recovered for r in result.rows) and not result.ok


# -- format versions ---------------------------------------------------------------------------


def test_the_recorder_writes_today_s_format_version(small_chunks: Path) -> None:
    run = file_info(small_chunks).run()
    assert run is not None and run.format_version == FORMAT_VERSION == max(FORMAT_VERSIONS)
    assert RunMetadata.from_mcap(run.to_mcap()) == run


@pytest.mark.parametrize("version", sorted(FORMAT_VERSIONS))
def test_every_format_version_written_so_far_replays(
        version: int, version_file: Callable[[int], Path]) -> None:
    path = version_file(version)
    assert path.stat().st_size < 100_000
    run = file_info(path).run()
    assert run is not None and run.format_version == version
    result = replay([path])
    assert result.ok, result.problems
    got = {r.cycle_id: r.verdict for r in result.rows}
    assert got == {"cal-0": Verdict.VERIFIED, "c000001": Verdict.VERIFIED,
                   "c000002": Verdict.VERIFIED, "c000003": Verdict.FAULT_REPRODUCED,
                   "c000004": Verdict.FAULT_REPRODUCED, "c000005": Verdict.VERIFIED}
    # the older solutions are brought to today's shape, so the batch path takes them too
    moved = [r for r in result.rows if r.motion is not None]
    assert moved and all(r.detail == "re-solved (batch)" for r in moved)
    # and the audit reads the fit from the one casting measurement, whatever the version
    assert all(r.rms_mm is not None and r.residual_max_mm is not None for r in moved)


def _solutions(path: Path, version: int) -> list[dict[str, Any]]:
    """The solutions of the file of `version`, decoded as the audit decodes them."""
    from cellctl.record.reader import RecordingReader

    codec = payloads.codecs_for(version)[schemas.SOLUTION]
    reader = RecordingReader(path, topics={schemas.SOLUTION})
    return [codec.decode(m.data)["solution"] for m in reader]


def _shape(value: Any) -> Any:
    """The keys of `value`, nested: what a reader of it can rely on."""
    return {k: _shape(v) for k, v in value.items()} if isinstance(value, dict) else None


def test_every_version_s_solutions_are_read_in_one_shape_the_casting_held_once(
        version_file: Callable[[int], Path]) -> None:
    newest = _solutions(version_file(FORMAT_VERSION), FORMAT_VERSION)
    assert newest and all(set(s) == {"casting", "motion", "oat", "rpy"} for s in newest)
    assert all({"pose", "rms_mm", "used_frames"} <= set(s["casting"]) for s in newest)
    # the same cycles in each file: version 2 upgraded is exactly what today's recorder writes
    assert _solutions(version_file(2), 2) == newest
    # an older solver: the same shape, the same fit to the last bits
    old = _solutions(version_file(1), 1)
    assert [_shape(s) for s in old] == [_shape(s) for s in newest]
    for before, now in zip(old, newest, strict=True):
        assert before["casting"]["used_frames"] == now["casting"]["used_frames"]
        np.testing.assert_allclose(before["casting"]["pose"], now["casting"]["pose"], atol=1e-9)
        assert before["casting"]["rms_mm"] == pytest.approx(now["casting"]["rms_mm"], abs=1e-12)


def test_a_version_2_solution_gives_its_top_level_fit_to_the_casting() -> None:
    from cellctl.record.reader import RecordingReader

    reader = RecordingReader(DATA / "format-v2.mcap", topics={schemas.SOLUTION})
    raw = next(iter(reader)).data
    old = json.loads(raw)["solution"]
    assert "casting" not in old and "T_C_V" in old
    upgraded = payloads.codecs_for(2)[schemas.SOLUTION].decode(raw)["solution"]
    assert upgraded["casting"] == {"pose": old["T_C_V"], **{
        k: old[k] for k in ("labels", "residuals_mm", "rms_mm", "frames_used", "used_frames",
                            "frames_total", "mean_markers", "rejected")}}
    assert {k: upgraded[k] for k in ("motion", "oat", "rpy")} == {
        k: old[k] for k in ("motion", "oat", "rpy")}
    # today's decode takes only today's shape: a version-2 solution in a version-3 file is
    # refused, naming the field
    with pytest.raises(ValueError, match=r"field 'solution\.casting' is missing"):
        payloads.SOLUTION.decode(raw)
    broken = json.loads(raw)
    broken["solution"] = upgraded | {"casting": upgraded["casting"] | {"rms_mm": "0.1"}}
    with pytest.raises(ValueError, match=r"field 'solution\.casting\.rms_mm' is '0\.1'"):
        payloads.SOLUTION.decode(json.dumps(broken).encode())


def test_a_version_1_file_has_no_format_version_and_its_solutions_are_upgraded() -> None:
    from cellctl.record.reader import RecordingReader

    reader = RecordingReader(DATA / "format-v1.mcap", topics={schemas.SOLUTION})
    raw = [m.data for m in reader]
    assert reader.metadata and "format_version" not in dict(reader.metadata)[schemas.RUN_METADATA]
    old = json.loads(raw[0])["solution"]
    assert "used_frames" not in old
    today = payloads.codecs_for(1)[schemas.SOLUTION].decode(raw[0])["solution"]["casting"]
    assert today["used_frames"] == list(range(old["frames_total"]))
    assert today["rejected"] == []
    stringly = json.loads(raw[0])
    stringly["solution"]["rejected"] = ["frame 2: markers 3.10 mm from the other frames'"]
    upgraded = payloads.codecs_for(1)[schemas.SOLUTION].decode(json.dumps(stringly).encode())
    assert upgraded["solution"]["casting"]["rejected"] == [
        {"frame": 2, "reason": "markers 3.10 mm from the other frames'"}]
    assert 2 not in upgraded["solution"]["casting"]["used_frames"]
    assert payloads.codecs_for(FORMAT_VERSION) == payloads.CODECS


def test_a_format_version_newer_than_this_cellctl_fails_with_its_name(
        tmp_path: Path, config: CellConfig) -> None:
    newer = dataclasses.replace(RunMetadata.for_run(config.config_text, config.recipes_json()),
                                format_version=FORMAT_VERSION + 1)
    with Recorder(tmp_path, newer) as recorder:
        SyntheticCell(recorder, config).calibrate(frames=30)
    assert recorder.path is not None
    result = replay([recorder.path])
    assert not result.ok
    assert any(f"format version {FORMAT_VERSION + 1} is not one this cellctl reads" in p
               for p in result.problems), result.problems
