"""The hash chain over a recording: pure (hashlib and JSON only, no files, no keys).

Every message on a chained topic is folded, in write order, into a running SHA-256
digest; a cycle summary seals it: the summary carries `chain` {previous, digest,
messages, hash}, where `hash` = SHA-256 over a domain tag, the previous link's hash,
the digest and the summary's own fields (canonical JSON). A retention deletion is a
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
                            schemas.ROBOT_MOTION, schemas.FAULT, schemas.RECIPES})
CHAIN_FIELD = "chain"
_DOMAIN = b"cellctl.chain.v1\n"
_HEADER = struct.Struct("<QQ")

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
    """The running fold of the messages since the last seal (cheap: one hash update each)."""

    __slots__ = ("_h", "count")

    def __init__(self) -> None:
        self._h = hashlib.sha256()
        self.count = 0

    def add(self, topic: str, log_time: int, data: bytes) -> None:
        h = self._h
        h.update(topic.encode())
        h.update(_HEADER.pack(log_time, len(data)))
        h.update(data)
        self.count += 1

    def take(self) -> tuple[str, int]:
        """The digest and count so far; starts over."""
        found = self._h.hexdigest(), self.count
        self._h, self.count = hashlib.sha256(), 0
        return found


def canonical(fields: Mapping[str, Any]) -> bytes:
    """The JSON hashed for a link's own fields: sorted keys, the `chain` field left out."""
    return orjson.dumps({k: v for k, v in fields.items() if k != CHAIN_FIELD},
                        option=orjson.OPT_SORT_KEYS)


def link_hash(kind: LinkKind, previous: str, digest: str, body: bytes) -> str:
    h = hashlib.sha256(_DOMAIN)
    h.update(kind.encode())
    h.update(bytes.fromhex(previous))
    h.update(bytes.fromhex(digest))
    h.update(body)
    return h.hexdigest()


def seal(summary: Mapping[str, Any], previous: str, digest: Digest) -> ChainField:
    """The chain field of `summary` (as it will be read back from JSON) after `previous`."""
    folded, count = digest.take()
    return {"previous": previous, "digest": folded, "messages": count,
            "hash": link_hash("cycle", previous, folded, canonical(summary))}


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
    name: str  #: the cycle id, or the pruned file's name
    previous: str  #: as recorded
    hash: str  #: as recorded
    recomputed: str  #: the hash from the recorded previous, the refolded digest and the body
    digest_ok: bool  #: the refolded messages give the recorded digest


def read_link(summary: Mapping[str, Any], digest: Digest) -> Link | None:
    """A summary's link as read back, with `digest` the refold of the messages before it
    (taken, so it starts over); None when the summary has no chain field (older files)."""
    folded, _count = digest.take()
    chain = summary.get(CHAIN_FIELD)
    if not isinstance(chain, dict):
        return None
    previous, recorded = str(chain.get("previous", "")), str(chain.get("hash", ""))
    try:
        recomputed = link_hash("cycle", previous, folded, canonical(summary))
    except ValueError:  # not hex: an edit
        recomputed = ""
    return Link("cycle", str(summary.get("cycle_id", "")), previous, recorded, recomputed,
                folded == chain.get("digest"))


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
        recomputed = link_hash("tail", previous, folded, canonical({"file": file}))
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
