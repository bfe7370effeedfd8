"""The signing cadence of the tamper-evident trail (issue 13 item 2): the chain head is
signed every `sign_links` links or once the oldest unsigned link has waited
`sign_seconds` (a cycle end, or the flush tick of an idle cell), at a file's open and
close, and written only then; a restart after a crash reads the links after the last
head from the data. Real recorders, real files, the auditor's replay."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from mcap.writer import Writer
from synthetic import SyntheticCell, example_config

from cellctl.audit.replay import replay, totals
from cellctl.cli import main
from cellctl.record import Recorder, RunMetadata, chain, schemas
from cellctl.record.reader import RecordingReader
from cellctl.record.rotation import recording_files
from cellctl.record.trail import (
    HEAD_RECORD,
    KEY_FILE,
    PUBLIC_KEY_FILE,
    Trail,
    chain_end,
    last_head,
    load_public_key,
    signature_ok,
)


def metadata() -> RunMetadata:
    config = example_config()
    return RunMetadata.for_run(config.config_text, config.recipes_json())


def links_and_heads(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """The cycle links (hashes, in file order) and the head records of a recording."""
    reader = RecordingReader(path, topics={schemas.CYCLE})
    links = [chain.split_chain(m.data)[1]["hash"] for m in reader]
    return links, [data for name, data in reader.metadata if name == HEAD_RECORD]


def crashed_copy(recorder: Recorder, to: Path) -> Path:
    """What a kill -9 leaves now: the open file as on disk (every cycle end was fsynced,
    no footer), copied while the recorder still runs."""
    assert recorder.drain() and recorder.path is not None
    time.sleep(0.05)  # the cycle end's flush after the last event taken
    to.mkdir(parents=True, exist_ok=True)
    copy = to / recorder.path.name
    shutil.copyfile(recorder.path, copy)
    return copy


def test_the_head_is_signed_every_n_links_and_at_close_not_at_every_cycle(
        tmp_path: Path) -> None:
    state = tmp_path / "state"
    with Recorder(tmp_path / "logs", metadata(), signing_key=state / KEY_FILE,
                  sign_links=3) as recorder:
        cell = SyntheticCell(recorder, example_config())
        cell.calibrate(frames=20)
        for _ in range(8):
            cell.cycle(101)
    assert recorder.path is not None
    links, heads = links_and_heads(recorder.path)
    assert len(links) == 8  # a link per cycle (a calibration is sealed with the next one)
    key = load_public_key(state / PUBLIC_KEY_FILE)
    assert all(h["signature"] and signature_ok(h, key) for h in heads)
    # the file's start, every third link, then the close (and the tail link sealing the
    # robot link summary): 4 records for 8 cycles, where there was one a cycle
    assert [int(h["links"]) for h in heads] == [0, 3, 6, 9]
    assert [h["head"] for h in heads[1:3]] == [links[2], links[5]]
    assert heads[0]["head"] == chain.GENESIS
    result = replay(recording_files(tmp_path / "logs"), public_key=key)
    assert result.ok, "\n".join(totals(result))
    assert not any("after the last signed head" in n for n in result.chain.notes)


def test_the_cadence_by_time_and_count_on_the_trail(tmp_path: Path) -> None:
    trail = Trail(Ed25519PrivateKey.generate(), sign_links=4, sign_seconds=10.0)
    trail.open_file()
    opened = trail.head_record("f.mcap", 100)
    assert opened is not None and opened["signature"]  # a file's start is signed
    body = b'{"cycle_id":"c1"}'
    t0 = time.monotonic()
    trail.seal(body)
    assert not trail.sign_due(t0 + 9.0)
    assert trail.head_record("f.mcap", 200, now=t0 + 9.0) is None  # a cycle end: no record
    assert trail.sign_due(t0 + 10.5)  # the oldest link has waited sign_seconds
    timed = trail.head_record("f.mcap", 300, now=t0 + 10.5)
    assert timed is not None and timed["signature"] and timed["links"] == "1"
    for _ in range(3):
        trail.seal(body)
        assert trail.head_record("f.mcap", 400, now=time.monotonic() + 1.0) is None
    trail.seal(body)  # the fourth link waiting
    counted = trail.head_record("f.mcap", 500, now=time.monotonic() + 1.0)
    assert counted is not None and counted["signature"] and counted["links"] == "5"
    assert not trail.sign_due(t0 + 1e6)  # nothing new since
    with pytest.raises(ValueError, match="sign_links"):
        Trail(None, sign_links=0)


def test_an_idle_cell_signs_the_head_that_waited(tmp_path: Path) -> None:
    state = tmp_path / "state"
    with Recorder(tmp_path / "logs", metadata(), signing_key=state / KEY_FILE,
                  sign_links=100, sign_seconds=0.5, flush_seconds=0.1) as recorder:
        cell = SyntheticCell(recorder, example_config())
        cell.calibrate(frames=20)
        cell.cycle(101)
        assert recorder.drain() and recorder.path is not None
        deadline = time.monotonic() + 10.0
        links: list[str] = []
        while time.monotonic() < deadline:  # no event comes: only the flush tick can sign
            links, _heads = links_and_heads(recorder.path)
            tail = last_head(recorder.path)
            if tail.head is not None and links and tail.head["head"] == links[-1]:
                break
            time.sleep(0.1)
        assert not tail.closed and tail.head is not None
        assert tail.head["head"] == links[-1] and tail.head["signature"]
        assert signature_ok(tail.head, load_public_key(state / PUBLIC_KEY_FILE))


def test_a_crash_continues_the_chain_from_the_last_cycle_after_the_last_head(
        tmp_path: Path) -> None:
    """The links after the last head (not written at every cycle now) come from the data:
    the next run continues from the last cycle on disk, and the auditor is told how many
    links no signature covers."""
    state, crashed = tmp_path / "state", tmp_path / "logs"
    with Recorder(tmp_path / "running", metadata(), signing_key=state / KEY_FILE) as recorder:
        cell = SyntheticCell(recorder, example_config())
        cell.calibrate(frames=20)
        cell.cycle(101)
        cell.cycle(102)
        killed = crashed_copy(recorder, crashed)
    links, heads = links_and_heads(killed)
    assert len(links) == 2 and [h["head"] for h in heads] == [chain.GENESIS]  # the open's
    end = chain_end(killed)
    assert (end.last, end.links, end.after_head, end.closed) == (links[-1], 2, 2, False)

    time.sleep(0.01)  # a distinct file name
    with Recorder(crashed, metadata(), signing_key=state / KEY_FILE) as recorder:
        cell = SyntheticCell(recorder, example_config(), cycles=2, calibrations=1)
        cell.calibrate(frames=20)
        cell.cycle(103)
    restarted = recording_files(crashed)[-1]
    run = RecordingReader(restarted)
    list(run)
    assert run.metadata[0][1]["chain_previous"] == links[-1]
    public = state / PUBLIC_KEY_FILE
    result = replay(recording_files(crashed), public_key=load_public_key(public))
    assert result.ok, "\n".join(totals(result))
    assert f"{killed.name}: the last 2 links are after the last signed head" in " ".join(
        result.chain.notes)


def _crashed_after_one_cycle(tmp_path: Path) -> tuple[Path, Path, Path]:
    """(the state dir, the log dir, the file in it) after a calibration and one cycle, the
    file as kill -9 left it (its last link after its last signed head)."""
    state, logs = tmp_path / "state", tmp_path / "logs"
    with Recorder(tmp_path / "running", metadata(), signing_key=state / KEY_FILE) as recorder:
        cell = SyntheticCell(recorder, example_config())
        cell.calibrate(frames=20)
        cell.cycle(101)
        killed = crashed_copy(recorder, logs)
    return state, logs, killed


def test_a_crashed_file_pruned_by_retention_still_audits_ok(tmp_path: Path) -> None:
    """Retention records the pruned file's last link: for a file a crash ended, the one
    after its last head (read from the data), which is what the next file continued from."""
    state, logs, killed = _crashed_after_one_cycle(tmp_path)
    time.sleep(0.01)
    # a tiny split size: every cycle a new file, and keep 2: the crashed file goes
    with Recorder(logs, metadata(), signing_key=state / KEY_FILE, split_bytes=1,
                  retention_files=2) as recorder:
        cell = SyntheticCell(recorder, example_config(), cycles=1, calibrations=1)
        cell.calibrate(frames=20)
        for code in (102, 103, 104):
            cell.cycle(code)
    assert not killed.exists()
    result = replay(recording_files(logs), public_key=load_public_key(state / PUBLIC_KEY_FILE))
    assert result.ok, "\n".join(totals(result))
    assert any("deleted by retention" in v for v in result.chain.files.values())


def test_replay_with_the_public_key_names_the_links_after_the_last_signature(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    state, logs, killed = _crashed_after_one_cycle(tmp_path)
    public = state / PUBLIC_KEY_FILE
    assert main(["replay", str(logs), "--public-key", str(public)]) == 0
    out = capsys.readouterr().out
    assert "signatures checked with key" in out
    assert f"note: {killed.name}: the last link is after the last signed head" in out


def test_an_edited_head_count_does_not_stop_a_restart(tmp_path: Path) -> None:
    """A head whose `links` was edited into something else: the file's end is still read
    (its count taken as 0), and the next run starts."""
    logs = tmp_path / "logs"
    logs.mkdir()
    path = logs / "cellctl-20260101T000000.000Z.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.add_metadata(HEAD_RECORD, {"file": path.name, "first": chain.GENESIS,
                                          "head": "ab" * 32, "links": "many", "key_id": "",
                                          "signature": ""})
        writer.flush()  # no finish: a file a crash ended
    end = chain_end(path)
    assert (end.last, end.links, end.closed) == ("ab" * 32, 0, False)
    with Recorder(logs, metadata()) as recorder:
        pass
    assert recorder.path is not None
    run = RecordingReader(recorder.path)
    list(run)
    assert run.metadata[0][1]["chain_previous"] == "ab" * 32
