"""The tamper-evident trail (issue 13 item 2): recordings made by the recorder, then edited
the way someone hiding something would (rewritten with the plain mcap writer, so every
CRC is right and only the chain can tell), cut by retention, renamed, killed mid-file."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from crash_helpers import kill_9_during_weld
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from synthetic import SyntheticCell, example_config

from cellctl.audit.replay import replay, totals
from cellctl.audit.trail import FileTrail
from cellctl.audit.verify import FAILING
from cellctl.cli import main
from cellctl.record import Recorder, RunMetadata, chain, schemas
from cellctl.record.payloads import encode, loads
from cellctl.record.reader import RecordingReader
from cellctl.record.rotation import recording_files
from cellctl.record.trail import (
    HEAD_RECORD,
    KEY_FILE,
    PUBLIC_KEY_FILE,
    last_head,
    load_public_key,
    signed_bytes,
)

Msg = tuple[str, int, int, bytes]  # topic, log time, sequence, data


def record(log_dir: Path, state: Path, cycles: list[int], start: int = 0,
           **kwargs: object) -> Recorder:
    """A run of the synthetic cell: a calibration then `cycles` (valve codes); ids after
    `start` (a cell's ids only go up, across runs)."""
    config = example_config()
    metadata = RunMetadata.for_run(config.config_text, config.recipes_json())
    with Recorder(log_dir, metadata, signing_key=state / KEY_FILE, **kwargs) as recorder:
        cell = SyntheticCell(recorder, config, cycles=start, calibrations=start)
        cell.calibrate(frames=20)
        for code in cycles:
            cell.cycle(code)
    return recorder


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two runs of three cycles each (two files, the second continuing the first's chain)."""
    base = tmp_path_factory.mktemp("chain")
    record(base / "logs", base / "state", [101, 102, 103])
    record(base / "logs", base / "state", [101, 102, 103], start=3)
    return base / "logs", base / "state" / PUBLIC_KEY_FILE


def copy_dir(src: Path, dst: Path) -> list[Path]:
    dst.mkdir()
    for path in recording_files(src):
        (dst / path.name).write_bytes(path.read_bytes())
    return recording_files(dst)


def rewrite(path: Path, edit: Callable[[list[Msg]], list[Msg]],
            metadata: Callable[[str, dict[str, str]], dict[str, str]] | None = None) -> None:
    """Rewrite `path` with the plain mcap writer (fresh, correct CRCs) after `edit`."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        records = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        channels: dict[int, tuple[str, str, str, str, bytes]] = {}
        msgs: list[Msg] = []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema is not None
            channels[channel.id] = (channel.topic, channel.message_encoding, schema.name,
                                    schema.encoding, schema.data)
            msgs.append((channel.topic, message.log_time, message.sequence, message.data))
    msgs = edit(msgs)
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start()
        ids: dict[str, int] = {}
        for topic, encoding, schema_name, schema_encoding, data in channels.values():
            schema_id = writer.register_schema(schema_name, schema_encoding, data)
            ids[topic] = writer.register_channel(topic, encoding, schema_id)
        for name, data in records:
            writer.add_metadata(name, metadata(name, data) if metadata else data)
        for topic, t, seq, data in msgs:
            writer.add_message(ids[topic], log_time=t, data=data, publish_time=t, sequence=seq)
        writer.finish()


def cycle_of(msg: Msg) -> str | None:
    if msg[0] not in chain.CHAINED_TOPICS | {schemas.CYCLE}:
        return None
    found = loads(msg[3])
    return found.get("cycle_id") if isinstance(found, dict) else None


def spans(msgs: list[Msg], cycle_id: str) -> tuple[int, int]:
    """The index range of a cycle's messages, from its first to its summary."""
    at = [i for i, m in enumerate(msgs) if cycle_of(m) == cycle_id]
    return at[0], at[-1] + 1


def chain_text(result: object) -> str:
    return "\n".join(totals(result))  # type: ignore[arg-type]


def test_an_intact_log_dir_audits_ok_with_its_signatures_checked(logs: tuple[Path, Path]) -> None:
    log_dir, public = logs
    result = replay(recording_files(log_dir), public_key=load_public_key(public))
    assert result.ok, chain_text(result)
    # the cycles' summaries, and in each file a tail link sealing the robot link summary
    # written at its close (after its last cycle)
    assert result.chain.links == 8
    assert "signatures checked" in result.chain.signature
    assert {r.chain for r in result.rows} == {"ok"}
    first, second = recording_files(log_dir)
    assert "first file of the log directory" in result.chain.files[first.name]
    # the second run read the first's tail and said so in its metadata
    assert result.chain.files[second.name].endswith(f"resumed from the last head of {first.name}")
    unsigned = replay(recording_files(log_dir))
    assert unsigned.ok and "signature not checked" in unsigned.chain.signature


def test_the_key_is_private_and_the_public_half_is_beside_it(logs: tuple[Path, Path]) -> None:
    _log_dir, public = logs
    assert (public.parent / KEY_FILE).stat().st_mode & 0o777 == 0o600
    assert load_public_key(public)


def test_a_removed_cycle_is_detected(logs: tuple[Path, Path], tmp_path: Path) -> None:
    first, _second = copy_dir(logs[0], tmp_path / "logs")

    def drop(msgs: list[Msg]) -> list[Msg]:
        lo, hi = spans(msgs, "c000002")
        return msgs[:lo] + msgs[hi:]
    rewrite(first, drop)
    result = replay(recording_files(tmp_path / "logs"))
    assert not result.ok
    assert "the link before it is missing (a cycle deleted)" in result.chain.cycles["c000003"]


def test_a_changed_byte_with_its_crc_recomputed_only_the_chain_catches(
        logs: tuple[Path, Path], tmp_path: Path) -> None:
    first, _second = copy_dir(logs[0], tmp_path / "logs")

    def edit(msgs: list[Msg]) -> list[Msg]:
        lo, _hi = spans(msgs, "c000002")
        i = next(i for i in range(lo, len(msgs)) if msgs[i][0] == schemas.TRANSITION)
        topic, t, seq, data = msgs[i]
        msgs[i] = (topic, t + 1, seq, data)  # the transition moved by one nanosecond
        return msgs
    rewrite(first, edit)
    result = replay(recording_files(tmp_path / "logs"))
    assert not result.files[0].damaged and not result.problems  # every CRC is right
    assert not any(r.verdict in FAILING for r in result.rows)  # the cycle re-verifies
    assert not result.ok
    assert "its messages were changed" in result.chain.cycles["c000002"]


@pytest.mark.parametrize("topic", [schemas.PLC_IN, schemas.PLC_OUT, schemas.ROBOT_LINES,
                                   schemas.MOCAP])
def test_a_digit_changed_in_a_message_with_its_crc_recomputed_is_caught(
        logs: tuple[Path, Path], tmp_path: Path, topic: str) -> None:
    """Replay folds /plc/in and /plc/out straight from the chunk (no message object is built
    for them): a payload byte changed there is caught as surely as in a decoded topic."""
    first, _second = copy_dir(logs[0], tmp_path / "logs")

    def edit(msgs: list[Msg]) -> list[Msg]:
        _lo, hi = spans(msgs, "c000002")  # the /plc/in of a cycle comes before its START
        i = next(i for i in range(hi - 1, 0, -1) if msgs[i][0] == topic)
        name, t, seq, data = msgs[i]
        at = next(n for n in range(len(data) - 1, 0, -1) if data[n:n + 1].isdigit())
        digit = b"1" if data[at:at + 1] != b"1" else b"2"  # still JSON, still its shape
        msgs[i] = (name, t, seq, data[:at] + digit + data[at + 1:])
        return msgs
    rewrite(first, edit)
    result = replay(recording_files(tmp_path / "logs"))
    assert not result.files[0].damaged and not result.problems  # every CRC is right
    assert not result.ok
    assert result.chain.cycles.keys() == {"c000002"}
    assert "its messages were changed" in result.chain.cycles["c000002"]


def test_the_chain_refolds_from_the_chunks_alone(logs: tuple[Path, Path]) -> None:
    """A reader asked for no message at all still refolds every chained one (the links
    verify), and reads the chain heads as mcap's own reader does."""
    for path in recording_files(logs[0]):
        trail = FileTrail(path)
        reader = RecordingReader(path, topics=(), chain=trail)
        assert list(reader) == []
        trail.finish(reader.metadata)
        assert [link.kind for link in trail.links] == ["cycle"] * 3 + ["tail"]
        assert all(link.digest_ok and link.recomputed == link.hash for link in trail.links)
        assert chain.check_links(trail.links, trail.links[0].previous) == []
        assert sum(reader.report.topics[t] for t in chain.CHAINED_TOPICS) > 3 * 20
        with open(path, "rb") as f:
            expected = [(m.name, m.metadata) for m in make_reader(f).iter_metadata()]
        assert reader.metadata == expected
        assert [name for name, _ in expected].count(HEAD_RECORD) >= 1


def test_two_reordered_cycles_are_detected(logs: tuple[Path, Path], tmp_path: Path) -> None:
    first, _second = copy_dir(logs[0], tmp_path / "logs")

    def swap(msgs: list[Msg]) -> list[Msg]:
        a, b = spans(msgs, "c000002"), spans(msgs, "c000003")
        return msgs[:a[0]] + msgs[b[0]:b[1]] + msgs[a[1]:b[0]] + msgs[a[0]:a[1]] + msgs[b[1]:]
    rewrite(first, swap)
    result = replay(recording_files(tmp_path / "logs"))
    assert not result.ok
    assert any("out of order" in reason for reason in result.chain.cycles.values())


def test_a_summary_edited_is_detected(logs: tuple[Path, Path], tmp_path: Path) -> None:
    first, _second = copy_dir(logs[0], tmp_path / "logs")

    def edit(msgs: list[Msg]) -> list[Msg]:
        i = next(i for i, m in enumerate(msgs)
                 if m[0] == schemas.CYCLE and cycle_of(m) == "c000002")
        topic, t, seq, data = msgs[i]
        summary = loads(data)
        summary["duration_s"] = 123.456  # a field it lacked, so written after the chain field
        msgs[i] = (topic, t, seq, encode(summary))
        return msgs
    rewrite(first, edit)
    result = replay(recording_files(tmp_path / "logs"))
    assert "its summary was changed" in result.chain.cycles["c000002"]


def split_dir(base: Path, keep_files: int) -> Path:
    """A run split after every cycle (a tiny split size), keeping `keep_files` files."""
    record(base / "logs", base / "state", [101, 102, 103, 104], split_bytes=1,
           retention_files=keep_files)
    return base / "logs"


def test_a_file_cut_short_before_the_newest_is_caught(tmp_path: Path) -> None:
    """Its last cycles, heads and footer cut off, a file reads as one a crash ended; but
    the next file continues from a link the cut file no longer holds, and the cut file was
    read: being on disk does not account for it."""
    files = recording_files(split_dir(tmp_path, keep_files=100))
    assert replay(files).ok
    data = files[1].read_bytes()
    files[1].write_bytes(data[: len(data) // 2])
    result = replay(files)
    assert not result.ok
    assert any(f"{files[1].name} is missing" in p and files[2].name in p
               for p in result.chain.problems), chain_text(result)
    # the next file replayed alone: its predecessor, on disk but not read, accounts for it
    assert replay(files[2:]).chain.ok


def test_retention_is_not_tampering_but_a_file_removed_by_hand_is(tmp_path: Path) -> None:
    pruned = split_dir(tmp_path / "pruned", keep_files=3)
    result = replay(recording_files(pruned))
    assert result.ok, chain_text(result)
    assert any("deleted by retention" in v for v in result.chain.files.values())

    by_hand = split_dir(tmp_path / "by_hand", keep_files=100)
    files = recording_files(by_hand)
    assert replay(files).ok
    files[0].unlink()  # the oldest: the shape retention leaves, but no retention entry
    result = replay(recording_files(by_hand))
    assert not result.ok
    assert any(f"{files[0].name} is missing" in p for p in result.chain.problems)
    files[2].unlink()  # and one in the middle
    result = replay(recording_files(by_hand))
    assert any(f"{files[2].name} is missing" in p for p in result.chain.problems)


def test_a_clock_jump_in_the_file_names_is_not_tampering(logs: tuple[Path, Path],
                                                         tmp_path: Path) -> None:
    first, second = copy_dir(logs[0], tmp_path / "logs")
    # the second run started after the clock was set back a year: its name sorts first
    jumped = second.with_name("cellctl-20200101T000000.000Z.mcap")
    second.rename(jumped)
    result = replay(recording_files(tmp_path / "logs"))
    assert recording_files(tmp_path / "logs")[0] == jumped
    assert result.ok, chain_text(result)
    assert list(result.chain.files) == [first.name, jumped.name]  # chain order, not names


def test_a_forged_signature_or_another_key_is_refused(logs: tuple[Path, Path],
                                                      tmp_path: Path) -> None:
    log_dir, public = logs
    other = tmp_path / "other.pub.pem"
    other.write_bytes(Ed25519PrivateKey.generate().public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    result = replay(recording_files(log_dir), public_key=load_public_key(other))
    assert not result.ok
    assert any("do not verify" in p for p in result.chain.problems)

    # a forger edits a cycle and recomputes the whole chain, but signs with their own key
    first, _second = copy_dir(log_dir, tmp_path / "logs")
    forger = Ed25519PrivateKey.generate()
    heads: dict[str, str] = {}  # "last": the forged chain's last link

    def edit(msgs: list[Msg]) -> list[Msg]:
        previous, digest = chain.GENESIS, chain.Digest()
        out = []
        for topic, t, seq, data in msgs:
            if topic == schemas.ROBOT_LINES and b"c000002" in data:
                data = data.replace(b"DONE", b"DONE ")
            if topic in chain.CHAINED_TOPICS:
                digest.add(topic, t, data)
            elif topic == schemas.CYCLE:
                body, _old = chain.split_chain(data)
                link = chain.seal(body, previous, digest)
                previous = link["hash"]
                data = chain.with_chain(body, link)
            out.append((topic, t, seq, data))
        heads["last"] = previous
        return out

    def resign(name: str, data: dict[str, str]) -> dict[str, str]:
        if name != HEAD_RECORD or not data["signature"]:
            return data
        data = {**data, "head": heads.get("last", data["head"])}
        return {**data, "signature": forger.sign(signed_bytes(data)).hex()}
    rewrite(first, edit, resign)
    forged = replay(recording_files(tmp_path / "logs"), public_key=load_public_key(public))
    assert not forged.ok
    assert any("do not verify" in p for p in forged.chain.problems)



def test_after_kill_9_the_next_start_continues_the_chain_and_says_so(tmp_path: Path) -> None:
    log_dir, key = tmp_path / "logs", tmp_path / KEY_FILE
    # two cycles done, the third in progress
    kill_9_during_weld(tmp_path, log_dir, 3, 101, signing_key=key)
    (killed,) = recording_files(log_dir)
    started = time.monotonic()
    tail = last_head(killed)
    assert time.monotonic() - started < 1.0 and tail.head is not None
    time.sleep(0.01)  # a distinct file name
    record(log_dir, tmp_path, [102], start=3)
    killed_now, restarted = recording_files(log_dir)
    assert killed_now == killed
    result = replay(recording_files(log_dir), public_key=load_public_key(
        tmp_path / PUBLIC_KEY_FILE))
    assert result.ok, chain_text(result)
    assert (f"resumed from the last head of {killed.name} (it did not close: a crash or power "
            "cut)") in result.chain.files[restarted.name]
    # two cycles before the kill, one after, and the tail link sealing the robot link
    # summary written when the second run closed its file
    assert result.chain.links == 4
    # heads are signed every recording.sign_links links: the two cycles before the kill came
    # after the killed file's last (its start's), read back from the data, and replay says so
    assert f"{killed.name}: the last 2 links are after the last signed head" in " ".join(
        result.chain.notes)


def test_a_long_stretch_without_cycles_keeps_a_head_near_the_end(tmp_path: Path) -> None:
    """A restart reads at most TAIL_BYTES of the newest file: heads are rewritten at least
    every MB even when no cycle ends (an idle cell streaming frames), so one is in reach."""
    config = example_config()
    metadata = RunMetadata.for_run(config.config_text, config.recipes_json())
    markers = np.random.default_rng(1).normal(0, 500, (20, 3))  # barely compressible
    with Recorder(tmp_path, metadata, flush_seconds=0.2, chunk_bytes=64 * 1024) as recorder:
        assert recorder.path is not None
        for n in range(16_000):  # ~3 MB of frames, no cycle
            recorder.mocap_frame(None, "measure", n, n / 200, n / 200, markers + n / 7)
            if n % 500 == 0:
                recorder.drain()
        recorder.drain()
        time.sleep(0.5)  # a flush tick
        size = recorder.path.stat().st_size
        data = recorder.path.read_bytes()
        assert size > 2 * 1024 * 1024
        assert size - data.rfind(HEAD_RECORD.encode()) < 1024 * 1024 + 256 * 1024
        tail = last_head(recorder.path)
        assert tail.head is not None and not tail.closed


def test_replay_exits_1_on_a_break_and_names_the_key(logs: tuple[Path, Path], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    log_dir, public = logs
    assert main(["replay", str(log_dir), "--public-key", str(public)]) == 0
    assert "signatures checked with key" in capsys.readouterr().out
    first, _second = copy_dir(log_dir, tmp_path / "logs")
    rewrite(first, lambda msgs: [m for m in msgs if cycle_of(m) != "c000001"])
    assert main(["replay", str(tmp_path / "logs")]) == 1
    out = capsys.readouterr().out
    assert "chain: BROKEN" in out and "signature not checked" in out
