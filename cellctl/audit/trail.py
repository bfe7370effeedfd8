"""The audit of the hash chain: is every file, every cycle and every deletion accounted for?

`FileTrail` refolds one file's chained messages as replay reads them and collects its
links, signed heads and retention entries. `judge` orders the files by the chain (the
link each file continues from), not by their names, so a clock jump is no break; it
finds cycles deleted, reordered or edited (cellctl.record.chain.check_links), a file
missing (its successor continues from a link no file and no retention entry holds,
and the file its metadata names is not on disk), and checks the heads' Ed25519
signatures with the auditor's public key, or says plainly that it did not.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from cellctl.record.chain import (
    GENESIS,
    Break,
    Digest,
    Link,
    check_links,
    read_link,
    read_pruned,
    read_tail,
)
from cellctl.record.trail import HEAD_RECORD, PRUNED_RECORD, TAIL_RECORD, key_id, signature_ok


class FileTrail:
    """One file's chain as read back: a reader refolds its chained messages into `digest`
    and hands it each summary to `seal`, in file order (cellctl.record.reader.ChainFold);
    `begin` takes the file's run record (the link it continues from), `finish` the rest of
    its metadata."""

    def __init__(self, path: Path, run: Mapping[str, str] | None = None) -> None:
        self.path = path
        self.links: list[Link] = []
        self.heads: list[dict[str, str]] = []
        self.pruned: list[dict[str, str]] = []  #: the retention entries recorded in it
        self.unchained = 0  #: summaries without a chain field
        #: messages after the last link, in a file that did not close (a crash): not chained
        self.loose = 0
        self.digest = Digest()  #: the fold of the chained messages since the last summary
        self.begin(run)

    def begin(self, run: Mapping[str, str] | None) -> None:
        """The file's run record (None: a file without the chain)."""
        self.previous = (run or {}).get("chain_previous")  #: None: a file without the chain
        self.previous_file = (run or {}).get("chain_previous_file") or (
            run or {}).get("previous_file", "")
        self.resumed = (run or {}).get("chain_resumed", "")

    def seal(self, data: bytes) -> None:
        """A cycle summary (its bytes as recorded): the link it seals."""
        link = read_link(data, self.digest)
        if link is None:
            self.unchained += 1
        else:
            self.links.append(link)

    def finish(self, metadata: Sequence[tuple[str, dict[str, str]]]) -> None:
        """Take the file's metadata records (read to its end): retention entries, heads."""
        self.pruned = [data for name, data in metadata if name == PRUNED_RECORD]
        # written at the file's open, before any cycle
        self.links[:0] = [read_pruned(data) for data in self.pruned]
        self.heads = [data for name, data in metadata if name == HEAD_RECORD]
        tail = next((data for name, data in metadata if name == TAIL_RECORD), None)
        if tail is not None:
            self.links.append(read_tail(self.path.name, tail, self.digest))
        elif self.digest.count and self.previous is not None:
            self.loose = self.digest.count

    @property
    def last(self) -> str | None:
        return self.links[-1].hash if self.links else self.previous


@dataclass
class ChainReport:
    """The chain's verdict: per file and cycle, and what fails the audit."""

    files: dict[str, str] = field(default_factory=dict)  #: file name -> verdict line
    cycles: dict[str, str] = field(default_factory=dict)  #: cycle id -> break (broken only)
    problems: list[str] = field(default_factory=list)  #: each fails the audit
    notes: list[str] = field(default_factory=list)
    links: int = 0
    signature: str = "signature not checked (no --public-key)"
    #: file name -> the name of its recovered copy, read in its place: the same links
    copied: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        state = "OK" if self.ok else f"BROKEN ({len(self.problems)})"
        return f"chain: {state}, {self.links} links in {len(self.files)} files; {self.signature}"


def judge(trails: Sequence[FileTrail], public_key: Ed25519PublicKey | None,
          copies: Mapping[str, str] | None = None) -> ChainReport:
    """Order `trails` by the chain and judge links, files and signatures. `copies`: the
    recovered copies read (file name -> its original's name, read too): a copy holding
    every link of its original is the same cycles twice, not a fork; the original is then
    left to the copy."""
    report = ChainReport()
    chained = _without_copied(trails, copies or {}, report)
    for t in chained:
        if t.previous is None:
            report.files[t.path.name] = "no chain (recorded before the hash chain)"
    chained = [t for t in chained if t.previous is not None]
    if not chained:
        return report
    if public_key is not None:
        report.signature = f"signatures checked with key {key_id(public_key)}"
    pruned_ends = {entry.get("last", "") for t in chained for entry in t.pruned} - {""}
    by_previous: dict[str, list[FileTrail]] = {}
    for t in sorted(chained, key=lambda t: (bool(t.links), t.path.name)):  # empty ones first
        by_previous.setdefault(t.previous or "", []).append(t)
    for previous, group in by_previous.items():
        if sum(1 for t in group if t.links) > 1:
            report.problems.append(f"chain: {', '.join(t.path.name for t in group)} all continue "
                                   f"from link {previous[:12]}: a fork (a file copied or edited)")
    read = {t.path.name for t in trails}
    for t in _chain_order(chained, by_previous):
        _judge_file(t, report, public_key, start_ok=_start_ok(t, chained, pruned_ends, read))
    report.links = sum(len(t.links) for t in chained)
    return report


def _without_copied(trails: Sequence[FileTrail], copies: Mapping[str, str],
                    report: ChainReport) -> list[FileTrail]:
    """`trails` less each original whose recovered copy holds all its links (noted in
    `report`); a copy that does not is a problem, and both stay to be judged."""
    by_name = {t.path.name: t for t in trails}
    left: list[FileTrail] = []
    for t in trails:
        copy = next((by_name[c] for c, o in copies.items() if o == t.path.name and c in by_name),
                    None)
        if copy is None:
            left.append(t)
            continue
        missing = {link.hash for link in t.links} - {link.hash for link in copy.links}
        # each link read back as the copy's: an original edited after its copy was made
        # recomputes otherwise, and is judged itself
        as_copied = {_read_back(link) for link in t.links} <= {_read_back(c) for c in copy.links}
        if copy.previous == t.previous and not missing and as_copied:
            report.copied[t.path.name] = copy.path.name
            report.files[t.path.name] = (
                f"the same {len(t.links)} links as its recovered copy {copy.path.name}, read "
                "in its place: the same cycles, counted once")
            continue
        if not as_copied and copy.previous == t.previous and not missing:
            left.append(t)  # the original was edited after its copy was made: judged itself
            continue
        why = (f"{len(missing)} of its {len(t.links)} links are not in it" if missing
               else "it continues from another link")
        report.problems.append(f"{copy.path.name}: chain: a recovered copy of {t.path.name} "
                               f"that does not hold the same cycles ({why}): edited, or the "
                               "copy of another file of that name; replay them apart")
        left.append(t)
    return left


def _read_back(link: Link) -> tuple[str, str, bool]:
    return link.hash, link.recomputed, link.digest_ok


def _chain_order(chained: Sequence[FileTrail],
                 by_previous: Mapping[str, list[FileTrail]]) -> list[FileTrail]:
    """The files in chain order: from each start (a file no other file leads to, by name),
    the files that continue from the last link so far; any left over (a loop), by name."""
    ends = {t.last for t in chained if t.links}
    starts = [t for t in chained if t.previous not in ends]
    order: list[FileTrail] = []
    seen: set[str] = set()
    for start in sorted(starts, key=lambda t: t.path.name) + sorted(chained,
                                                                    key=lambda t: t.path.name):
        head = start.previous or ""
        while head not in seen and head in by_previous:
            seen.add(head)
            group = by_previous[head]
            order += [t for t in group if t not in order]
            head = group[-1].last or ""
    return order


def _start_ok(t: FileTrail, chained: Sequence[FileTrail], pruned_ends: set[str],
              read: set[str]) -> str:
    """Why the file's predecessor is accounted for ("" when it is not). A predecessor that
    was read but does not end at the link this file continues from was cut: it is not
    accounted for by being on disk."""
    if t.previous == GENESIS:
        return "the first file of the log directory"
    if any(o is not t and o.last == t.previous for o in chained):
        return "after the file before it"
    if t.previous in pruned_ends:
        return "after a file deleted by retention"
    if t.previous_file and t.previous_file not in read and (
            t.path.parent / t.previous_file).exists():
        return f"after {t.previous_file}, which was not read"
    return ""


def _judge_file(t: FileTrail, report: ChainReport, key: Ed25519PublicKey | None,
                start_ok: str) -> None:
    name = t.path.name
    problems: list[str] = []
    if not start_ok:
        before = t.previous_file or "the file before it"
        problems.append(f"{before} is missing: {name} continues from link "
                        f"{(t.previous or '')[:12]}, which no file read holds and no "
                        "retention entry accounts for")
    breaks: list[Break] = check_links(t.links, t.previous or GENESIS)
    for b in breaks:
        problems.append(b.reason)
        report.cycles[b.name] = b.reason
    if t.unchained:
        problems.append(f"{t.unchained} cycle summaries without their chain link")
    problems += _heads(t, key, report)
    if t.loose:
        report.notes.append(f"{name}: its last {t.loose} messages follow the last link (the "
                            "file did not close): the chain does not cover them")
    report.files[name] = ("OK" if not problems else "BROKEN") + (
        f" ({start_ok})" if start_ok else "") + (f"; resumed {t.resumed}" if t.resumed else "")
    report.problems += [f"{name}: chain: {p}" for p in problems]


def _heads(t: FileTrail, key: Ed25519PublicKey | None, report: ChainReport) -> list[str]:
    """The signed heads: in the chain, and (with a key) signed by it."""
    problems: list[str] = []
    known = {t.previous, *(link.hash for link in t.links)}
    signed = [h for h in t.heads if h.get("signature")]
    for head in t.heads:
        if head.get("head") not in known:
            problems.append(f"a signed head ({head.get('head', '')[:12]}) is not a link of "
                            "the file: links were removed or replaced")
    if key is not None:
        bad = [h for h in signed if not signature_ok(h, key)]
        if bad:
            problems.append(f"{len(bad)} of {len(signed)} head signatures do not verify with "
                            f"key {key_id(key)}: forged, or another cell's key")
        if not signed:
            problems.append("unsigned: no head signature to check")
    if signed and t.links:
        tail = len(t.links) - 1 - max(
            (i for i, link in enumerate(t.links) if link.hash == signed[-1].get("head")),
            default=-1)
        if tail:
            links = "the last link is" if tail == 1 else f"the last {tail} links are"
            report.notes.append(f"{t.path.name}: {links} after the last signed head "
                                "(the file ended before the next signature)")
    elif not signed:
        report.notes.append(f"{t.path.name}: unsigned (no head signature)")
    return problems
