"""The recorder's side of the tamper-evident trail: chain state, signed heads, the key.

The writer thread owns one `Trail`. It folds each chained message (`chain`), seals each
cycle summary (`seal`), and turns a retention deletion into a chain link (`pruned`).
A head record (`cellctl.chain.head`) goes into the file only when it matters
(`head_record`): signed, every `sign_links` links or once the oldest unsigned link has
waited `sign_seconds` (at a cycle end, or at the flush tick of a cell gone idle), at a
file's open and close, and unsigned at least every `_HEAD_EVERY_BYTES` so that one is
always near the end. A signature costs ~60 us, more than the chain itself: signing a
batch of links amortises it (the chain is what makes every link count, the signature
vouches for them all at once). On start, `resume` takes the newest file's last link
(`chain_end`: its last head, then the few records after it, read from the data), so
the chain continues from the last complete cycle after a kill -9 or a power cut. The
hash arithmetic is in cellctl.record.chain (pure); this module adds the key and files.

Key handling: the Ed25519 private key is `<state_dir>/recording_key.pem` (PKCS#8 PEM,
mode 0600, made on first start when absent); its public half is written beside it as
`recording_key.pub.pem` for auditors (`cellctl replay --public-key`).
"""

from __future__ import annotations

import io
import os
import struct
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import orjson
import structlog
import zstandard
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from cellctl.record import schemas
from cellctl.record.chain import (
    GENESIS,
    TOPIC_BYTES,
    ChainField,
    Digest,
    PrunedFile,
    pack_header,
    pruned_link,
    seal,
    seal_tail,
    split_chain,
    with_chain,
)
from cellctl.record.reader import MAGIC

log = structlog.get_logger()

HEAD_RECORD = "cellctl.chain.head"
PRUNED_RECORD = "cellctl.chain.pruned"
TAIL_RECORD = "cellctl.chain.tail"
KEY_FILE = "recording_key.pem"
PUBLIC_KEY_FILE = "recording_key.pub.pem"
#: the most of a file's end `last_head` reads (a head is written at least every
#: `_HEAD_EVERY_BYTES`, so the last one is within this of the end)
TAIL_BYTES = 4 * 1024 * 1024
_HEAD_EVERY_BYTES = 1024 * 1024
#: the signing cadence's defaults (`recording.sign_links`, `recording.sign_seconds`, whose
#: reasoning is in docs/config.md): a head is signed once this many links wait for a
#: signature, or once the oldest of them has waited this long
SIGN_LINKS = 16
SIGN_SECONDS = 900.0
_FIRST_TAIL = 64 * 1024
_METADATA_OPCODE = 0x0C
#: what reading past the last head stops at: the cut (or the damage) a crash left
_READ_ERRORS = (McapError, ValueError, struct.error, zstandard.ZstdError)


# -- keys ----------------------------------------------------------------------------------


def load_or_create_key(path: Path) -> Ed25519PrivateKey:
    """The signing key at `path`, made (mode 0600, public half beside it) when absent.
    Raises OSError or ValueError naming the file when it cannot be read."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        key = Ed25519PrivateKey.generate()
        pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                serialization.NoEncryption())
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as out:
            out.write(pem)
            out.flush()
            os.fsync(out.fileno())
        write_public_key(key, path.with_name(PUBLIC_KEY_FILE))
        log.info("recording_key_created", path=str(path))
        return key
    try:
        loaded = serialization.load_pem_private_key(raw, password=None)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{path}: not a PEM private key: {err}") from None
    if not isinstance(loaded, Ed25519PrivateKey):
        raise ValueError(f"{path}: not an Ed25519 key")
    key = loaded
    public = path.with_name(PUBLIC_KEY_FILE)
    if not public.exists():
        write_public_key(key, public)
    return key


def write_public_key(key: Ed25519PrivateKey, path: Path) -> None:
    path.write_bytes(key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))


def load_public_key(path: Path) -> Ed25519PublicKey:
    """An auditor's public key file; ValueError naming the file when it is not one."""
    try:
        key = serialization.load_pem_public_key(path.read_bytes())
    except (ValueError, TypeError) as err:
        raise ValueError(f"{path}: not a PEM public key: {err}") from None
    if not isinstance(key, Ed25519PublicKey):
        raise ValueError(f"{path}: not an Ed25519 public key")
    return key


def key_id(key: Ed25519PublicKey) -> str:
    """A short name of a public key (its first 8 bytes, hex), recorded with each signature."""
    raw = key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return raw[:8].hex()


# -- head records ------------------------------------------------------------------------------


def signed_bytes(head: Mapping[str, str]) -> bytes:
    """What a head's signature covers: every field but the signature, canonical JSON (so
    the record written with an empty signature field signs the same bytes)."""
    return orjson.dumps({k: v for k, v in head.items() if k != "signature"},
                        option=orjson.OPT_SORT_KEYS)


def signature_ok(head: Mapping[str, str], key: Ed25519PublicKey) -> bool:
    try:
        key.verify(bytes.fromhex(head.get("signature", "")), signed_bytes(head))
    except (InvalidSignature, ValueError):
        return False
    return True


@dataclass(frozen=True)
class Tail:
    """The last head found at the end of a file, and whether the file was closed."""

    file: str
    head: dict[str, str] | None
    closed: bool = False  #: the file ends with MCAP's closing magic: the recorder finished it
    offset: int = 0  #: where the head record starts in the file (0: no head found)


def last_head(path: Path) -> Tail:
    """The last `cellctl.chain.head` record in the end of `path` (at most TAIL_BYTES read)."""
    try:
        with open(path, "rb") as stream:
            size = stream.seek(0, os.SEEK_END)
            span = _FIRST_TAIL
            while True:
                start = max(0, size - span)
                stream.seek(start)
                buf = stream.read(size - start)
                found, at = _find_head(buf)
                if found is not None or start == 0 or span >= TAIL_BYTES:
                    return Tail(path.name, found, buf.endswith(MAGIC),
                                start + at if found is not None else 0)
                span *= 8
    except OSError as err:
        log.warning("recording_tail_unreadable", path=str(path), error=str(err))
        return Tail(path.name, None)


def _find_head(buf: bytes) -> tuple[dict[str, str] | None, int]:
    """The last head record in `buf` and where its record starts in `buf`."""
    name = HEAD_RECORD.encode()
    at = len(buf)
    while (at := buf.rfind(name, 0, at)) >= 13:
        start = at - 13  # opcode, u64 length, u32 name length
        if buf[start] == _METADATA_OPCODE:
            length = int.from_bytes(buf[start + 1:start + 9], "little")
            body = buf[start + 9:start + 9 + length]
            if len(body) == length:
                try:
                    record = Metadata.read(ReadDataStream(io.BytesIO(body)))
                except (McapError, ValueError, struct.error):  # a false match: look further back
                    continue
                if record.name == HEAD_RECORD:
                    return dict(record.metadata), start
    return None, 0


@dataclass(frozen=True)
class ChainEnd:
    """Where a file's chain ends: what the next file continues from, or retention records."""

    file: str
    first: str  #: the link the file continued from ("" when it has no chain)
    last: str  #: its last link on disk ("" when it has no chain)
    links: int  #: links in the file
    closed: bool  #: the recorder closed it (else a crash or power cut ended it)
    after_head: int = 0  #: links found after its last head record (read from the data)


def chain_end(path: Path) -> ChainEnd:
    """The last link of `path` on disk. A closed file's last head is its last link (the
    close writes it); in a file a crash ended, heads are only written when signed (or
    every MB), so the links after the last head are read from the records that follow
    it (a few cycles, at most about a MB): every summary's link, every retention or tail
    record, up to the cut. Cost: the tail scan, the first chunk (the channel ids) and
    what follows the last head."""
    tail = last_head(path)
    head = tail.head or {}
    end = ChainEnd(path.name, head.get("first", ""), head.get("head", ""),
                   _count(head.get("links", "")), tail.closed)
    if tail.closed:
        return end
    try:
        with open(path, "rb") as stream:
            return _links_after(stream, tail.offset, end)
    except OSError as err:
        log.warning("recording_tail_unreadable", path=str(path), error=str(err))
        return end


def _links_after(stream: IO[bytes], offset: int, end: ChainEnd) -> ChainEnd:
    """`end` (the last head's, or nothing at `offset` 0) advanced over the records from
    `offset` to where the file stops being readable."""
    first, last, links, after = end.first, end.last, end.links, 0
    cycle_channel = _channel_id(stream, schemas.CYCLE)
    if offset:
        stream.seek(offset)
    else:  # no head: from the start (the run metadata names where the file's chain began)
        stream.seek(len(MAGIC))
    try:
        for record in StreamReader(stream, skip_magic=True, validate_crcs=True).records:
            if isinstance(record, Message):
                if record.channel_id == cycle_channel:
                    _body, field = split_chain(record.data)
                    if isinstance(field, dict) and isinstance(field.get("hash"), str):
                        last, links, after = field["hash"], links + 1, after + 1
            elif isinstance(record, Channel) and record.topic == schemas.CYCLE:
                cycle_channel = record.id
            elif isinstance(record, Metadata):
                data = record.metadata
                if record.name in (PRUNED_RECORD, TAIL_RECORD):
                    last, links, after = data.get("hash", last), links + 1, after + 1
                elif record.name == HEAD_RECORD:
                    first, last = data.get("first", first), data.get("head", last)
                    links = _count(data.get("links", ""))
                elif record.name == schemas.RUN_METADATA and "chain_previous" in data:
                    first = last = data["chain_previous"]
    except _READ_ERRORS:
        pass  # the cut: everything before it counts
    return ChainEnd(end.file, first, last, links, end.closed, after)


def _count(text: str) -> int:
    """A head's `links` field (0 when it is not a count: an edited record)."""
    return int(text) if text.isdigit() else 0


def _channel_id(stream: IO[bytes], topic: str) -> int | None:
    """The channel id of `topic`, from a file's first chunk (the recorder registers every
    channel there, before any message)."""
    stream.seek(0)
    try:
        for record in StreamReader(stream, validate_crcs=True).records:
            if isinstance(record, Channel) and record.topic == topic:
                return record.id
            if isinstance(record, Message):
                return None
    except _READ_ERRORS:
        pass
    return None


def describe_pruned(path: Path) -> PrunedFile:
    """What a file about to be deleted by retention held of the chain (its last link)."""
    end = chain_end(path)
    return {"file": path.name, "first": end.first, "last": end.last, "links": end.links}


class Trail:
    """The chain as the writer keeps it: the head, the fold in progress, the signer, and the
    cadence of its signatures (`sign_links`, `sign_seconds`: `sign_due`)."""

    def __init__(self, key: Ed25519PrivateKey | None, *, sign_links: int = SIGN_LINKS,
                 sign_seconds: float = SIGN_SECONDS,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if sign_links < 1 or not sign_seconds > 0:
            raise ValueError("sign_links must be >= 1 and sign_seconds > 0")
        self._key = key
        self._key_id = key_id(key.public_key()) if key is not None else ""
        self._sign_links = sign_links
        self._sign_seconds = sign_seconds
        self._clock = clock  #: the cadence's time (the bench simulates a cell's cycle time)
        self.head = GENESIS
        self._digest = Digest()
        self._parts = self._digest.parts
        self._first = GENESIS
        self._links = 0
        self._written = ""  #: the head last written to the file
        self._written_at = 0  #: file offset of that write
        self._signed = ""  #: the head last signed (in this file)
        self._waiting = 0  #: links sealed since the last signature
        self._waiting_since = 0.0  #: monotonic time the first of them was sealed
        self._opened = False  #: a file was just opened: its first head is written (signed)
        self.resumed: dict[str, str] = {}  #: what the run continued from (file metadata)

    def resume(self, newest: Path | None) -> None:
        """Continue from the last link of `newest` (the newest recording on disk, or None)."""
        if newest is None:
            self.resumed = {"chain_resumed": "new log directory"}
            return
        end = chain_end(newest)
        if not end.last:
            self.resumed = {"chain_resumed": f"no chain head in {newest.name}: chain restarts",
                            "chain_previous_file": newest.name}
            log.warning("recording_chain_restarts", newest=str(newest))
            return
        self.head = end.last
        how = "" if end.closed else " (it did not close: a crash or power cut)"
        self.resumed = {"chain_resumed": f"from the last head of {newest.name}{how}",
                        "chain_previous_file": newest.name}
        log.info("recording_chain_resumed", newest=str(newest), head=self.head,
                 unsigned_links=end.after_head)

    def open_file(self) -> dict[str, str]:
        """The chain fields of a new file's run metadata: where its links continue from."""
        self._first, self._links, self._written, self._written_at = self.head, 0, "", 0
        self._signed, self._opened = "", True
        self._digest = Digest()
        self._parts = self._digest.parts
        fields = {"chain_previous": self.head, **self.resumed}
        self.resumed = {}
        return fields

    def chain(self, topic: str, t_ns: int, data: bytes) -> bytes:
        """A message about to be added to the file, as it is to be written: folded into the
        chain, or, a cycle summary, sealing it (its `chain` field added)."""
        prefix = TOPIC_BYTES.get(topic)
        if prefix is not None:  # Digest.add, inline: this runs for every message recorded
            self._parts += (prefix, pack_header(t_ns, len(data)), data)
        elif topic == schemas.CYCLE:
            return with_chain(data, self.seal(data))
        return data

    def seal(self, body: bytes) -> ChainField:
        chain = seal(body, self.head, self._digest)
        self._advance(chain["hash"])
        return chain

    def pruned(self, entry: PrunedFile) -> dict[str, str]:
        """The chain link of a file retention deleted, as a metadata map to record."""
        previous = self.head
        self._advance(pruned_link(previous, entry))
        return {**{k: str(v) for k, v in entry.items()}, "previous": previous, "hash": self.head}

    def tail_record(self, file: str) -> dict[str, str] | None:
        """At a file's close: the link sealing what came after its last summary (None when
        nothing did), so that the next file continues from there."""
        if not self._digest.count:
            return None
        tail = seal_tail(file, self.head, self._digest)
        self._advance(tail["hash"])
        # the name it was written under: a copy or a renamed file still checks
        return {"file": file, **{k: str(v) for k, v in tail.items()}}

    def _advance(self, link: str) -> None:
        self.head = link
        self._links += 1
        if not self._waiting:
            self._waiting_since = self._clock()
        self._waiting += 1

    def sign_due(self, now: float) -> bool:
        """The head is to be signed at this flush: a new file's first, or links that have
        waited long enough (`sign_links` of them, or the oldest `sign_seconds`)."""
        return self._key is not None and self.head != self._signed and (
            self._opened or (self._waiting > 0 and (
                self._waiting >= self._sign_links
                or now - self._waiting_since >= self._sign_seconds)))

    def head_record(self, file: str, offset: int, *, close: bool = False,
                    now: float | None = None) -> dict[str, str] | None:
        """The head record to write at a flush at file `offset`, or None when none is due:
        one is written when signed (`sign_due`, or a file's `close`), at a file's open and
        close (signed or, without a key, not), and at least every `_HEAD_EVERY_BYTES` (so
        that `last_head` finds one near the end). A cycle end between writes none: a
        restart reads the links after the last head from the data (`chain_end`)."""
        now = self._clock() if now is None else now
        forced = close or self._opened
        sign = self._key is not None and self.head != self._signed and (
            close or self.sign_due(now))
        if not (sign or (forced and self.head != self._written)
                or offset - self._written_at >= _HEAD_EVERY_BYTES):
            return None
        record = {"file": file, "first": self._first, "head": self.head,
                  "links": str(self._links), "key_id": self._key_id, "signature": ""}
        if sign and self._key is not None:
            record["signature"] = self._key.sign(signed_bytes(record)).hex()
            self._signed, self._waiting = self.head, 0
        self._written, self._written_at, self._opened = self.head, offset, False
        return record
