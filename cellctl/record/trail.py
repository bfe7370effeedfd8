"""The recorder's side of the tamper-evident trail: chain state, signed heads, the key.

The writer thread owns one `Trail`. It folds each chained message (`add`), seals each
cycle summary (`seal`), writes a signed head record (`cellctl.chain.head`) into the
file at every flush that has something new to vouch for (`head_record`), and turns a
retention deletion into a chain link (`pruned`). On start, `resume` reads the tail of
the newest file on disk (bounded: `TAIL_BYTES` at most) for its last head, so the
chain continues from the last complete cycle after a kill -9 or a power cut. The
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
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import orjson
import structlog
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Metadata

from cellctl.record import schemas
from cellctl.record.chain import (
    CHAINED_TOPICS,
    GENESIS,
    ChainField,
    Digest,
    PrunedFile,
    pruned_link,
    seal,
    seal_tail,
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
#: a head is signed at most this often (a signature costs ~30-120 us): the flush tick signs
#: the newest head once it is due, and closing a file signs its last
SIGN_SECONDS = 1.0
_FIRST_TAIL = 64 * 1024
_METADATA_OPCODE = 0x0C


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
                found = _find_head(buf)
                if found is not None or start == 0 or span >= TAIL_BYTES:
                    return Tail(path.name, found, buf.endswith(MAGIC))
                span *= 8
    except OSError as err:
        log.warning("recording_tail_unreadable", path=str(path), error=str(err))
        return Tail(path.name, None)


def _find_head(buf: bytes) -> dict[str, str] | None:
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
                    return dict(record.metadata)
    return None


def describe_pruned(path: Path) -> PrunedFile:
    """What a file about to be deleted by retention held of the chain (from its last head)."""
    head = last_head(path).head or {}
    return {"file": path.name, "first": head.get("first", ""), "last": head.get("head", ""),
            "links": int(head.get("links", 0))}


class Trail:
    """The chain as the writer keeps it: the head, the fold in progress, the signer."""

    def __init__(self, key: Ed25519PrivateKey | None) -> None:
        self._key = key
        self._key_id = key_id(key.public_key()) if key is not None else ""
        self.head = GENESIS
        self._digest = Digest()
        self._first = GENESIS
        self._links = 0
        self._written = ""  #: the head last written to the file
        self._written_at = 0  #: file offset of that write
        self._signed = ""  #: the head last signed
        self._signed_time = -SIGN_SECONDS
        self.resumed: dict[str, str] = {}  #: what the run continued from (file metadata)

    def resume(self, newest: Path | None) -> None:
        """Continue from the last head of `newest` (the newest recording on disk, or None)."""
        if newest is None:
            self.resumed = {"chain_resumed": "new log directory"}
            return
        tail = last_head(newest)
        if tail.head is None or not tail.head.get("head"):
            self.resumed = {"chain_resumed": f"no chain head in {newest.name}: chain restarts",
                            "chain_previous_file": newest.name}
            log.warning("recording_chain_restarts", newest=str(newest))
            return
        self.head = tail.head["head"]
        how = "" if tail.closed else " (it did not close: a crash or power cut)"
        self.resumed = {"chain_resumed": f"from the last head of {newest.name}{how}",
                        "chain_previous_file": newest.name}
        log.info("recording_chain_resumed", newest=str(newest), head=self.head)

    def open_file(self) -> dict[str, str]:
        """The chain fields of a new file's run metadata: where its links continue from."""
        self._first, self._links, self._written, self._written_at = self.head, 0, "", 0
        self._signed = ""
        self._digest = Digest()
        fields = {"chain_previous": self.head, **self.resumed}
        self.resumed = {}
        return fields

    def chain(self, topic: str, t_ns: int, data: bytes) -> bytes:
        """A message about to be added to the file, as it is to be written: folded into the
        chain, or, a cycle summary, sealing it (its `chain` field added)."""
        if topic == schemas.CYCLE:
            return with_chain(data, self.seal(data))
        if topic in CHAINED_TOPICS:
            self._digest.add(topic, t_ns, data)
        return data

    def seal(self, body: bytes) -> ChainField:
        chain = seal(body, self.head, self._digest)
        self.head = chain["hash"]
        self._links += 1
        return chain

    def pruned(self, entry: PrunedFile) -> dict[str, str]:
        """The chain link of a file retention deleted, as a metadata map to record."""
        previous, self.head = self.head, pruned_link(self.head, entry)
        self._links += 1
        return {**{k: str(v) for k, v in entry.items()}, "previous": previous, "hash": self.head}

    def tail_record(self, file: str) -> dict[str, str] | None:
        """At a file's close: the link sealing what came after its last summary (None when
        nothing did), so that the next file continues from there."""
        if not self._digest.count:
            return None
        tail = seal_tail(file, self.head, self._digest)
        self.head = tail["hash"]
        self._links += 1
        # the name it was written under: a copy or a renamed file still checks
        return {"file": file, **{k: str(v) for k, v in tail.items()}}

    @property
    def unsigned(self) -> bool:
        """A head newer than the last signature: the next flush tick signs it."""
        return self._key is not None and self.head != self._signed

    def head_record(self, file: str, offset: int, *, sign: bool = False) -> dict[str, str] | None:
        """The head record to write at a flush at file `offset`, or None when the last one
        written still holds (same head, signed if due, and near enough to the end for
        `last_head`). Signed when due (SIGN_SECONDS) or `sign` (a file's close)."""
        now = time.monotonic()
        due = self.unsigned and (sign or now - self._signed_time >= SIGN_SECONDS)
        if (self.head == self._written and not due
                and offset - self._written_at < _HEAD_EVERY_BYTES):
            return None
        record = {"file": file, "first": self._first, "head": self.head,
                  "links": str(self._links), "key_id": self._key_id, "signature": ""}
        if due and self._key is not None:
            record["signature"] = self._key.sign(signed_bytes(record)).hex()
            self._signed, self._signed_time = self.head, now
        self._written, self._written_at = self.head, offset
        return record
