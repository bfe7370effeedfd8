"""The hash chain over a recording: pure (hashlib and JSON only, no files, no keys).

Every message on a chained topic is folded, in write order, into a running SHA-256
digest; a cycle summary seals it: the summary carries `chain` {previous, digest,
messages, hash}, where `hash` = SHA-256 over a domain tag, the previous link's hash,
the digest and the summary's own JSON as encoded (the bytes before the `chain` field,
which is written last: `with_chain`, `split_chain`). A retention deletion is a
link too (`pruned_link`), so the signed head covers it. The chain runs across files
and runs: each file's metadata names the link it continues from. `check_links`
verifies a sequence of links as read back; the audit (cellctl.audit.trail) orders
files by the chain and judges them.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal, TypedDict

import orjson

from cellctl.record import schemas

#: the hash before the first link ever recorded in a log directory
GENESIS = "0" * 64
#: the topics whose every message is in the chain (a summary on schemas.CYCLE seals them);
#: the Foxglove views are derived from these and /log is prose: neither is chained
CHAINED_TOPICS = frozenset({schemas.TRANSITION, schemas.PLC_IN, schemas.PLC_OUT, schemas.MOCAP,
                            schemas.SOLUTION, schemas.CALIBRATION, schemas.ROBOT_LINES,
                            schemas.ROBOT_MOTION, schemas.ROBOT_LINK, schemas.FAULT,
                            schemas.RECIPES, schemas.DRIFT, schemas.VERIFICATION,
                            schemas.CORRECTION})
CHAIN_FIELD = "chain"
_DOMAIN = b"cellctl.chain.v1\n"

LinkKind = Literal["cycle", "pruned", "tail"]


class ChainField(TypedDict):
    """A summary's `chain` field: what it seals."""

    previous: str  #: the previous link's hash (hex)
    digest: str  #: SHA-256 of the messages folded since the previous summary (hex)
    messages: int  #: how many
    hash: str  #: this link's hash (hex)


class PrunedFile(TypedDict):
    """A file deleted by retention, as its last signed head described it."""

    file: str
    first: str  #: the link hash the file continued from
    last: str  #: the file's last link hash ("" when it held no head: an empty file)
    links: int


class Digest:
    """The fold of the messages since the last seal: SHA-256 over, per message, its topic
    (UTF-8), its log time and length (two little-endian u64, `fold_head`) and its bytes. The
    parts are kept and hashed in one go at `take` (a few us a cycle, where a hash update per
    part costs a Python call each); a reader walking a file appends to `parts` itself
    (cellctl.record.reader), as `add` would."""

    __slots__ = ("parts",)

    def __init__(self) -> None:
        #: per message folded: its topic, `fold_head(log time, length)` and its bytes
        self.parts: list[bytes] = []

    def add(self, topic: str, log_time: int, data: bytes) -> None:
        self.parts += (_TOPIC_BYTES.get(topic) or topic.encode(),
                       fold_head(log_time, len(data)), data)

    @property
    def count(self) -> int:
        return len(self.parts) // 3

    def take(self) -> tuple[str, int]:
        """The digest and count so far; starts over (the same list, emptied)."""
        found = hashlib.sha256(b"".join(self.parts)).hexdigest(), self.count
        self.parts.clear()
        return found


_TOPIC_BYTES = {topic: topic.encode() for topic in CHAINED_TOPICS}
#: a folded message's log time and length, as hashed
fold_head = struct.Struct("<QQ").pack


def canonical(fields: Mapping[str, Any]) -> bytes:
    """The JSON hashed for a retention or tail link's fields: sorted keys."""
    return orjson.dumps(fields, option=orjson.OPT_SORT_KEYS)


_CHAIN_KEY = b',"' + CHAIN_FIELD.encode() + b'":'


def with_chain(body: bytes, chain: ChainField) -> bytes:
    """A summary's JSON `body` (an object with fields) with its chain field added last."""
    return body[:-1] + _CHAIN_KEY + orjson.dumps(chain) + b"}"


def split_chain(data: bytes) -> tuple[bytes, Any]:
    """(the bytes a summary's link hashes, its chain field or None). The bytes are its JSON
    as recorded with the chain field cut off, when that field is last exactly as
    `with_chain` wrote it; else all of `data` (which then cannot match: a field added
    after the chain is an edit too). Only the chain field is parsed (replay reads every
    summary)."""
    at = data.rfind(_CHAIN_KEY)
    if at < 0:
        return data, None
    body = data[:at] + b"}"
    try:
        chain = orjson.loads(data[at + len(_CHAIN_KEY):-1])
    except orjson.JSONDecodeError:  # not last: an edit; the field, from the whole JSON
        try:
            whole = orjson.loads(data)
        except orjson.JSONDecodeError:
            return data, None
        return data, whole.get(CHAIN_FIELD) if type(whole) is dict else None
    if type(chain) is not dict or with_chain(body, chain) != data:  # type: ignore[arg-type]
        return data, chain
    return body, chain


def link_hash(kind: LinkKind, previous: str, digest: str, body: bytes) -> str:
    h = hashlib.sha256(_DOMAIN)
    h.update(kind.encode())
    h.update(bytes.fromhex(previous))
    h.update(bytes.fromhex(digest))
    h.update(body)
    return h.hexdigest()


def seal(body: bytes, previous: str, digest: Digest) -> ChainField:
    """The chain field of the summary encoded as `body` after the link `previous`."""
    folded, count = digest.take()
    return {"previous": previous, "digest": folded, "messages": count,
            "hash": link_hash("cycle", previous, folded, body)}


def seal_tail(file: str, previous: str, digest: Digest) -> ChainField:
    """The link that seals the messages after a file's last summary, at its close."""
    folded, count = digest.take()
    return {"previous": previous, "digest": folded, "messages": count,
            "hash": link_hash("tail", previous, folded, canonical({"file": file}))}


def pruned_link(previous: str, entry: PrunedFile) -> str:
    """The link hash of a retention deletion after `previous`."""
    return link_hash("pruned", previous, GENESIS, canonical(entry))


@dataclass(frozen=True, slots=True)
class Link:
    """A link as read back: what was recorded and what the reader recomputed."""

    kind: LinkKind
    #: the pruned file's or the tail's name; a summary's JSON (its cycle id, parsed only
    #: when a break names it: `name`)
    source: str | bytes
    previous: str  #: as recorded
    hash: str  #: as recorded
    recomputed: str  #: the hash from the recorded previous, the refolded digest and the body
    digest_ok: bool  #: the refolded messages give the recorded digest

    @property
    def name(self) -> str:
        """The cycle id, or the pruned file's name."""
        if isinstance(self.source, str):
            return self.source
        try:
            found = orjson.loads(self.source)
        except orjson.JSONDecodeError:
            return "?"
        return str(found.get("cycle_id", "?")) if isinstance(found, dict) else "?"


def read_link(data: bytes, digest: Digest) -> Link | None:
    """A summary's link as read back (`data` as recorded), with `digest` the refold of the
    messages before it (taken: it starts over); None when the summary has no chain field
    (older files)."""
    folded, _count = digest.take()
    body, chain = split_chain(data)
    if type(chain) is not dict:
        return None
    previous, recorded = str(chain.get("previous", "")), str(chain.get("hash", ""))
    try:
        recomputed = link_hash("cycle", previous, folded, body)
    except ValueError:  # not hex: an edit
        recomputed = ""
    return Link("cycle", data, previous, recorded, recomputed, folded == chain.get("digest"))


def read_pruned(entry: Mapping[str, str]) -> Link:
    """A retention deletion's link as read back (the metadata record's string map)."""
    pruned: PrunedFile = {"file": entry.get("file", ""), "first": entry.get("first", ""),
                          "last": entry.get("last", ""), "links": int(entry.get("links", 0))}
    previous = entry.get("previous", "")
    try:
        recomputed = pruned_link(previous, pruned)
    except ValueError:
        recomputed = ""
    return Link("pruned", pruned["file"], previous, entry.get("hash", ""), recomputed, True)


def read_tail(file: str, record: Mapping[str, str], digest: Digest) -> Link:
    """A file's tail link as read back (its metadata record), `digest` the refold of the
    messages after its last summary."""
    folded, _count = digest.take()
    previous = record.get("previous", "")
    try:
        # hashed under the name the file was written with (`file` for older records)
        written_as = record.get("file", file)
        recomputed = link_hash("tail", previous, folded, canonical({"file": written_as}))
    except ValueError:
        recomputed = ""
    return Link("tail", f"the end of {file}", previous, record.get("hash", ""), recomputed,
                folded == record.get("digest"))


@dataclass(frozen=True, slots=True)
class Break:
    """Where a sequence of links stops being one chain, and how."""

    index: int  #: the link (in the sequence given) at which it breaks
    name: str
    reason: str


def check_links(links: Iterable[Link], start: str) -> list[Break]:
    """The breaks in `links`, read in order after the link hash `start`.

    A link whose recomputed hash differs was edited (its messages, when the digest
    differs); one whose `previous` is not the hash before it follows a cycle deleted,
    or, when that hash is elsewhere in the sequence, cycles reordered."""
    seq = list(links)
    recorded = {link.hash for link in seq}
    breaks: list[Break] = []
    expected = start
    for i, link in enumerate(seq):
        what = {"cycle": "cycle ", "pruned": "retention entry for ", "tail": ""}[link.kind]
        reasons = []
        if link.previous != expected:
            reasons.append("out of order: it follows a link recorded elsewhere"
                           if link.previous in recorded
                           else "the link before it is missing (a cycle deleted)")
        if link.recomputed != link.hash:
            reasons.append("its messages were changed (the digest differs)" if not link.digest_ok
                           else "its summary was changed (the link hash differs)")
        if reasons:
            breaks.append(Break(i, link.name, f"{what}{link.name}: {'; '.join(reasons)}"))
        expected = link.hash
    return breaks
