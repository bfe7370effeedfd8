"""Recorder and replay costs: `python bench/record.py [--cycles N]` prints the figures.

1. recording cost per cycle: CPU (all threads: caller and writer) per production cycle
   as the runtime records it, fsync at the cycle end included;
2. streaming 200 frames/s of 10 markers: CPU % of one core over a few seconds, the
   recorder's own (writer thread + calls; target < 5 %) beside the whole process's and
   that of the same loop without a recorder;
3. replay of N recorded cycles (default 10,000; 2 % markers invalid, 1 % out of limits,
   1 % e-stopped): cycles verified per second, median of 3 runs (target >= 2,000/s),
   beside a bare read of the same file with mcap's own reader (the ratio), and the
   --full path on a sample of 1000 cycles (`--only full`: that alone);
4. the hash chain and the head signatures on the writer thread, us per cycle (target
   < 50 us): the chain alone (every message of a recorded cycle folded, its summary
   sealed); at the signing cadence (recording.sign_links / sign_seconds) with the cycles
   40 s apart, the signatures and their head records amortised; and one signed head
   record a cycle (the cadence's worst case, and the recorder before it);
5. parallel replay: the same number of cycles split over several files of one run,
   replayed with 1 and with N jobs (`replay --jobs`, default N = the CPU count), each
   beside a bare mcap read of the files (target: N jobs close to N times one);
6. `cellctl report` over the N recorded cycles: the replay and the page (target < 10 s
   for 10,000 cycles).
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import io
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from cellctl.audit import cycles
from cellctl.audit.replay import expand_paths, replay, to_json
from cellctl.audit.trail import FileTrail
from cellctl.record import Recorder, RunMetadata, schemas
from cellctl.record.chain import split_chain
from cellctl.record.metadata import FORMAT_VERSION
from cellctl.record.payloads import codecs_for, loads
from cellctl.record.reader import RecordingReader
from cellctl.record.trail import HEAD_RECORD, SIGN_LINKS, SIGN_SECONDS, Trail, load_or_create_key

# the synthetic cell is a test fixture (tests/synthetic.py), not part of the package
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from synthetic import Outcome, SyntheticCell, example_config


def _metadata() -> RunMetadata:
    config = example_config()
    return RunMetadata.for_run(config.config_text, config.recipes_json())


def recording_cost(log_dir: Path, cycles: int = 300) -> tuple[float, float]:
    """(CPU ms per cycle, caller-side ms per cycle), solver excluded: one solved cycle's
    events are recorded `cycles` times."""
    config = example_config()
    with Recorder(log_dir, _metadata()) as recorder:
        cell = SyntheticCell(recorder, config)
        calibration = cell.calibrate().to_dict()
        recipe = config.recipes[101]
        cell.place(recipe, "ok")
        frames = [cell.scene.frame_points(cell.rng) for _ in range(10)]
        from cellctl.solver import solve_cycle

        assert cell.calibration is not None
        solution = solve_cycle(frames, recipe, cell.calibration, config)
        recipe_dict, solution_dict = recipe.model_dump(mode="json"), solution.to_dict()
        recorder.drain()
        cpu0, caller = time.process_time(), 0.0
        for n in range(cycles):
            cid = f"b{n}"
            t0 = time.perf_counter()
            _one_cycle(recorder, cid, frames, recipe_dict, solution_dict, calibration, solution.oat)
            caller += time.perf_counter() - t0
            if n % 50 == 0:
                recorder.drain()
        cpu = time.process_time() - cpu0
    return cpu / cycles * 1e3, caller / cycles * 1e3


def _one_cycle(rec: Recorder, cid: str, frames: list[np.ndarray], recipe: dict[str, Any],
               solution: dict[str, Any], calibration: dict[str, Any], oat: Any) -> None:
    """The events of one production cycle, as cellctl.runtime records them."""
    rec.plc("in", {"command": 1, "valve_code": 101})
    rec.transition(cid, "Calibrated", "Measuring", "start")
    for i, f in enumerate(frames):
        rec.mocap_frame(cid, "measure", i, i / 100, time.monotonic(), f)
    rec.solution(cid, 101, recipe, solution, calibration)
    rec.transition(cid, "Measuring", "Moving", "measured")
    rec.motion(cid, "move", oat, 1)
    for line in ("MOVE 1 1.000 2.000 3.000 4.000 5.000 6.000 100.000", "ACK 1", "DONE 1"):
        rec.robot_line(cid, "rx" if line[0] in "AD" else "tx", line)
    rec.transition(cid, "Moving", "AwaitingWeld", "motion_done")
    rec.plc("out", {"state": 4, "status": 4})
    rec.transition(cid, "AwaitingWeld", "Reset", "weld_done")
    rec.motion(cid, "home", None, 2)
    for line in ("HOME 2", "ACK 2", "DONE 2"):
        rec.robot_line(cid, "rx" if line[0] in "AD" else "tx", line)
    rec.transition(cid, "Reset", "Calibrated", "home_done")
    rec.cycle_summary({"cycle_id": cid, "valve_code": 101, "started": time.time(),
                       "ended": time.time(), "phases": {"measure": 0.1, "move": 2.0},
                       "result": "ok", "fault": None, "motion": oat})
    rec.end_cycle(cid)


@dataclass
class Streaming:
    process: float  #: CPU % of one core, whole process (bench loop included)
    writer: float  #: CPU % of the recorder's writer thread
    caller_us: float  #: time in `mocap_frame` per frame, the control loop's cost (wall)


def _thread_cpu(name: str) -> Callable[[], float]:
    """CPU seconds so far of the thread called `name` (Linux schedstat, ns resolution)."""
    thread = next(t for t in threading.enumerate() if t.name == name)
    path = Path(f"/proc/self/task/{thread.native_id}/schedstat")
    return lambda: int(path.read_text().split()[0]) / 1e9


def streaming_cpu(log_dir: Path | None, seconds: float = 5.0, rate: float = 200.0,
                  markers: int = 10) -> Streaming:
    """CPU while `rate` frames/s of `markers` markers are recorded; `log_dir` None runs the
    same loop without a recorder (the baseline: the frame made, the sleep)."""
    rng = np.random.default_rng(1)
    points = rng.uniform(-500, 500, (markers, 3))
    recorder = None if log_dir is None else Recorder(log_dir, _metadata())
    writer_cpu = None
    if recorder is not None:
        recorder.start()
        writer_cpu = _thread_cpu("cellctl-recorder")
    period = 1.0 / rate
    caller, n = 0.0, 0
    start = time.monotonic()
    cpu0, writer0 = time.process_time(), writer_cpu() if writer_cpu else 0.0
    while (now := time.monotonic()) - start < seconds:
        noisy = points + rng.normal(0.0, 0.4, (markers, 3))  # stands for the mocap driver
        if recorder is not None:
            t0 = time.perf_counter()
            recorder.mocap_frame("s1", "measure", n, now, now, noisy)
            caller += time.perf_counter() - t0
        n += 1
        time.sleep(max(0.0, start + n * period - time.monotonic()))
    cpu = time.process_time() - cpu0
    writer = writer_cpu() - writer0 if writer_cpu else 0.0
    wall = time.monotonic() - start
    if recorder is not None:
        recorder.close()
    return Streaming(100.0 * cpu / wall, 100.0 * writer / wall, caller / n * 1e6)


def make_cycles(log_dir: Path, cycles: int, split_bytes: int | None = None) -> Path:
    """`cycles` cycles of one run in `log_dir` (split into files of `split_bytes`); returns
    the last file."""
    config = example_config()
    codes = sorted(config.recipes)
    mix: list[Outcome] = ["ok"] * 96 + ["markers"] * 2 + ["limits", "estop"]
    split = {} if split_bytes is None else {"split_bytes": split_bytes}
    with Recorder(log_dir, _metadata(), **split) as recorder:
        cell = SyntheticCell(recorder, config, drain_every=50)
        cell.calibrate()
        for i in range(cycles):
            cell.cycle(codes[i % len(codes)], mix[(i * 37) % len(mix)])
    assert recorder.path is not None and recorder.stats.dropped == 0
    return recorder.path


def bare_read(path: Path) -> tuple[float, int]:
    t0 = time.perf_counter()
    with open(path, "rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))
    return time.perf_counter() - t0, n


#: the production cycle time the signing cadence is costed at (docs/config.md: real cycles
#: take ~40 s, START to home)
PRODUCTION_CYCLE_SECONDS = 40.0


@dataclass
class ChainCost:
    """The hash chain and the head signatures on the writer thread, us per cycle."""

    messages: int  #: chained messages of the cycle measured
    sha_us: float  #: SHA-256 alone over the cycle's bytes: the floor on this machine
    chain_us: float  #: fold and seal, no head record (what a cycle end costs between heads)
    sign_us: float  #: one Ed25519 signature of a head, and its record written
    cadence_us: float  #: at the cadence, cycles PRODUCTION_CYCLE_SECONDS apart, amortised
    cycles_per_signature: float  #: ... how many cycles a signature covers there
    every_cycle_us: float  #: a signed head record every cycle: the cadence's worst case
    #: (cycles more than sign_seconds apart), and the recorder before it at real cycle times


def chain_cost(path: Path, key_path: Path, rounds: int = 1000) -> ChainCost:
    """The writer thread's chain work on the messages of one recorded cycle, `rounds`
    times, the cycles `PRODUCTION_CYCLE_SECONDS` apart on a simulated clock (the trail's
    cadence reads it), every head record due written to a real MCAP writer; CPU time of
    this thread (a loaded machine's waits are not counted, its slower caches are)."""
    cycle: list[tuple[str, int, bytes]] = []
    summaries = 0
    for msg in RecordingReader(path):
        if msg.topic == schemas.CYCLE:
            body, _chain = split_chain(msg.data)
            cycle.append((msg.topic, msg.log_time, body))  # as the writer gets it: unsealed
            summaries += 1
            if summaries == 2:  # the second production cycle: the first follows the calibration
                break
            cycle.clear()
        else:
            cycle.append((msg.topic, msg.log_time, msg.data))
    key = load_or_create_key(key_path)
    clock = [0.0]

    def run(trail: Trail) -> tuple[float, int]:
        """(us of CPU per cycle over `rounds` cycles, signatures)."""
        writer = Writer(io.BytesIO())
        writer.start()
        trail.open_file()
        signatures = 0
        t0 = time.thread_time()  # this thread's CPU: what the writer thread spends
        for n in range(rounds):
            clock[0] = n * PRODUCTION_CYCLE_SECONDS
            for topic, t_ns, data in cycle:
                trail.chain(topic, t_ns, data)
            head = trail.head_record(path.name, n * 5000)  # ~5 kB a cycle recorded
            if head is not None:
                writer.add_metadata(HEAD_RECORD, head)
                signatures += bool(head["signature"])
        return (time.thread_time() - t0) / rounds * 1e6, signatures

    def now() -> float:
        return clock[0]

    runs: dict[str, list[float]] = {"chain": [], "cadence": [], "every": []}
    for _ in range(5):  # interleaved, medians: the load drifts less between the three
        runs["chain"].append(run(Trail(None, clock=now))[0])
        cadence, signatures = run(Trail(key, clock=now))
        runs["cadence"].append(cadence)
        runs["every"].append(run(Trail(key, sign_links=1, clock=now))[0])
    chain_us, cadence_us, every_cycle_us = (statistics.median(runs[k])
                                            for k in ("chain", "cadence", "every"))
    everything = b"".join(data for _topic, _t, data in cycle)
    t0 = time.thread_time()
    for _ in range(rounds):
        hashlib.sha256(everything).digest()
    sha_us = (time.thread_time() - t0) / rounds * 1e6
    return ChainCost(len(cycle), sha_us, chain_us, every_cycle_us - chain_us, cadence_us,
                     rounds / max(1, signatures), every_cycle_us)


def print_chain_cost(cost: ChainCost) -> None:
    met = "met" if cost.cadence_us < 50 else "NOT met"
    print(f"hash chain on the writer: {cost.chain_us:.1f} us a cycle ({cost.messages} messages; "
          f"SHA-256 alone over their bytes {cost.sha_us:.1f} us); a signed head record "
          f"{cost.sign_us:.1f} us")
    print(f"  signed every {SIGN_LINKS} links or {SIGN_SECONDS:.0f} s (recording.sign_links, "
          f"sign_seconds), cycles {PRODUCTION_CYCLE_SECONDS:.0f} s apart: "
          f"{cost.cadence_us:.1f} us a cycle, a signature every "
          f"{cost.cycles_per_signature:.1f} cycles (target < 50 us: {met})")
    print(f"  one signed head a cycle: {cost.every_cycle_us:.1f} us (the recorder before the "
          f"cadence, at real cycle times; now only cycles more than {SIGN_SECONDS:.0f} s "
          "apart, at most one signature per that time)")


def parallel_replay(log_dir: Path, cycles: int, jobs: int, files: int = 8) -> None:
    """Replay one run split into `files` files with 1 and `jobs` jobs (median of 3 each)."""
    make_cycles(log_dir, cycles, split_bytes=max(64 * 1024, cycles * 4500 // files))
    paths = expand_paths([log_dir])
    bare = sum(bare_read(p)[0] for p in paths)
    rates: dict[int, float] = {}
    outputs = []
    for n in (1, jobs):
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            result = replay(paths, jobs=n)
            times.append(time.perf_counter() - t0)
        assert result.ok, result.problems
        outputs.append(to_json(result))
        dt = statistics.median(times)
        rates[n] = len(result.rows) / dt
        print(f"replay --jobs {n}: {len(result.rows)} cycles in {len(paths)} files, {dt:.2f} s "
              f"= {rates[n]:.0f} cycles/s, median of 3; replay / bare read = {dt / bare:.2f}")
    assert outputs[0] == outputs[-1], "--jobs changed the result"
    print(f"speed-up with {jobs} jobs: {rates[jobs] / rates[1]:.2f}x "
          f"(bare mcap read of the files: {bare:.2f} s, one process)")


def full_replay(log_dir: Path, cycles: int) -> Path:
    """`replay --full` (every cycle labelled and solved again) of `cycles` recorded cycles:
    prints cycles/s (wall) and the CPU time a cycle; returns the file."""
    path = make_cycles(log_dir, cycles)
    t0, c0 = time.perf_counter(), time.process_time()
    full = replay([path], full=True)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    assert full.ok, full.problems
    print(f"replay --full: {len(full.rows) / dt:.0f} cycles/s on {len(full.rows)} cycles "
          f"(CPU {cpu / len(full.rows) * 1e3:.2f} ms a cycle)")
    return path


def replay_rate(paths: list[Path]) -> None:
    """Replay `paths` 3 times (median) beside a bare mcap read of the same files."""
    reads = [bare_read(p) for p in paths]
    bare, messages = sum(r[0] for r in reads), sum(r[1] for r in reads)
    times, cpu = [], []
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        result = replay(paths)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        assert result.ok, result.problems
    dt, n = statistics.median(times), len(result.rows)
    print(f"replay: {n} cycles verified in {dt:.2f} s = {n / dt:.0f} cycles/s, median of 3 "
          f"({n / max(times):.0f}-{n / min(times):.0f}; target >= 2000/s; CPU "
          f"{statistics.median(cpu):.2f} s); {dict(result.counts)}")
    print(f"bare mcap read of the same files: {messages} messages in {bare:.2f} s; "
          f"replay / bare read = {dt / bare:.2f}")


def replay_phases(paths: list[Path], rounds: int = 5) -> None:
    """Where a replay's CPU goes, min of `rounds` each, interleaved: the read of the audit's
    topics without and with the chain's refold, the bare JSON load and the typed decode
    (the codecs' checks) of the messages read, and the whole replay. The collector is off
    while a phase runs (its cost depends on what else is alive, not on the phase)."""
    messages = [(m.topic, m.data) for p in paths for m in RecordingReader(p, topics=cycles.TOPICS)]
    codecs = codecs_for(FORMAT_VERSION)

    def read(chained: bool) -> None:
        for p in paths:
            for _ in RecordingReader(p, topics=cycles.TOPICS, chain=FileTrail(p) if chained
                                     else None):
                pass

    phases: dict[str, Callable[[], object]] = {
        "read, no chain": lambda: read(False), "read, chain refolded": lambda: read(True),
        "JSON loads alone": lambda: [loads(d) for _t, d in messages],
        "typed decode": lambda: [codecs[t].decode(d) for t, d in messages],
        "whole replay": lambda: replay(paths)}
    cpu: dict[str, list[float]] = {name: [] for name in phases}
    for _ in range(rounds):
        for name, run in phases.items():
            gc.collect()
            gc.disable()
            c0 = time.process_time()
            run()
            cpu[name].append(time.process_time() - c0)
            gc.enable()
    print(f"replay phases over {len(messages)} messages of the audit's topics, CPU s, min of "
          f"{rounds}: " + "; ".join(f"{name} {min(v):.3f}" for name, v in cpu.items()))


def report_time(paths: list[Path]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from cellctl.audit.report import render

    t0, c0 = time.perf_counter(), time.process_time()
    result = replay(paths)
    t1, c1 = time.perf_counter(), time.process_time()
    page = render(result)
    t2, c2 = time.perf_counter(), time.process_time()
    print(f"report of {len(result.rows)} cycles: {t2 - t0:.2f} s (replay {t1 - t0:.2f} s, "
          f"page {t2 - t1:.2f} s, {len(page) / 1e6:.1f} MB; target < 10 s); CPU time "
          f"{c2 - c0:.2f} s (replay {c1 - c0:.2f} s, page {c2 - c1:.2f} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cycles", type=int, default=10_000)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--only", choices=("replay", "phases", "parallel", "report", "chain",
                                                "full"),
                        help="only this part (the others take minutes)")
    args = parser.parse_args()
    if args.only:
        with tempfile.TemporaryDirectory() as tmp:
            if args.only == "parallel":
                parallel_replay(Path(tmp), args.cycles, args.jobs)
            elif args.only == "chain":
                print_chain_cost(chain_cost(make_cycles(Path(tmp) / "r", 20), Path(tmp) / "key"))
            elif args.only == "full":
                full_replay(Path(tmp), min(1000, args.cycles))
            elif args.only == "replay":
                replay_rate(expand_paths([make_cycles(Path(tmp), args.cycles).parent]))
            elif args.only == "phases":
                replay_phases(expand_paths([make_cycles(Path(tmp), args.cycles).parent]))
            else:
                report_time(expand_paths([make_cycles(Path(tmp), args.cycles).parent]))
        return
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        cpu_ms, caller_ms = recording_cost(root / "cost")
        print(f"recording a cycle: {cpu_ms:.2f} ms CPU (caller {caller_ms:.3f} ms, the rest "
              "in the writer thread)")
        stream, base = streaming_cpu(root / "stream"), streaming_cpu(None)
        print(f"streaming 200 frames/s x 10 markers: whole process {stream.process:.2f} % of "
              f"one core (target < 5 %), the same loop without recording {base.process:.2f} %: "
              f"recorder {stream.process - base.process:.2f} % (its writer thread "
              f"{stream.writer:.2f} %; {stream.caller_us:.1f} us a frame in the caller)")
        t0 = time.perf_counter()
        paths = expand_paths([make_cycles(root / "replay", args.cycles).parent])
        print(f"recorded {args.cycles} solved cycles in {time.perf_counter() - t0:.1f} s "
              f"({sum(p.stat().st_size for p in paths) / 1e6:.1f} MB in {len(paths)} files: "
              "recording.split_chunks splits them)")
        replay_rate(paths)
        small = full_replay(root / "sample", min(1000, args.cycles))
        print_chain_cost(chain_cost(small, root / "key.pem"))
        report_time(paths)
        parallel_replay(root / "parallel", args.cycles, args.jobs)


if __name__ == "__main__":
    main()
