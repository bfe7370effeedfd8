"""A long run through the real Recorder: `python bench/soak.py [--cycles N] [--idle-hours H]`.

Prints:
1. RSS at the start (after a warm-up) and at the end of N production cycles (default 5,000,
   tests/synthetic.py's cell: real solver, as the runtime records them), and the growth
   (target < 5 MB: the open file's chunk index is bounded by `recording.split_chunks`);
2. bytes per cycle on disk;
3. bytes per idle hour: H simulated hours (default 4) of the robot link's keep-alive at
   the runtime's rate (robot.ping_interval), PING and PONG for each, with a flush tick's
   chunk each simulated minute as an idle writer makes; RSS after them too.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import structlog

from cellctl.config import RecordingConfig, RobotConfig
from cellctl.record import Recorder, RunMetadata
from cellctl.record.rotation import recording_files

# the synthetic cell is a test fixture (tests/synthetic.py), not part of the package
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from synthetic import SyntheticCell, example_config

MB = 2**20
_OUTCOMES = ("ok",) * 96 + ("markers", "markers", "limits", "estop")
_WARM_UP = 200


def rss() -> int:
    """Resident set size of this process, bytes (Linux)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def disk_bytes(log_dir: Path) -> int:
    return sum(p.stat().st_size for p in recording_files(log_dir))


def soak(log_dir: Path, cycles: int, idle_hours: float, split_chunks: int) -> None:
    config = example_config()
    metadata = RunMetadata.for_run(config.config_text, config.recipes_json())
    ping_interval = RobotConfig.model_fields["ping_interval"].default
    with Recorder(log_dir, metadata, split_chunks=split_chunks) as recorder:
        cell = SyntheticCell(recorder, config, drain_every=10)
        cell.calibrate()
        codes = sorted(config.recipes)
        for n in range(_WARM_UP):
            cell.cycle(codes[n % len(codes)], "ok")
        recorder.drain()
        start_rss, start_bytes, t0 = rss(), disk_bytes(log_dir), time.monotonic()
        print(f"start (after {_WARM_UP} warm-up cycles): RSS {start_rss / MB:.1f} MB")
        for n in range(cycles):
            cell.cycle(codes[n % len(codes)], _OUTCOMES[n % len(_OUTCOMES)])  # type: ignore[arg-type]
            if (n + 1) % 1000 == 0:
                print(f"  {n + 1:6d} cycles: RSS {rss() / MB:.1f} MB, "
                      f"{len(recording_files(log_dir))} files")
        recorder.drain()
        end_rss, t1 = rss(), time.monotonic()
        cycle_bytes = disk_bytes(log_dir) - start_bytes
        # idle: the keep-alive at the runtime's rate, in simulated time
        idle_start = disk_bytes(log_dir)
        t_ns = time.time_ns()
        period_ns, minute_ns = int(ping_interval * 1e9), 60 * 10**9
        next_tick = t_ns + minute_ns
        for seq in range(1, int(idle_hours * 3600 / ping_interval) + 1):
            recorder.robot_line(None, "tx", f"PING {seq}", t_ns=t_ns)
            recorder.robot_line(None, "rx", f"PONG {seq}", t_ns=t_ns + 2_000_000)
            t_ns += period_ns
            if t_ns >= next_tick:  # a flush tick's chunk each minute, as an idle writer makes
                recorder.end_cycle(None)
                recorder.drain()
                next_tick += minute_ns
        recorder.end_cycle(None)
        recorder.drain()
        idle_rss = rss()
        idle_bytes = disk_bytes(log_dir) - idle_start
        files = len(recording_files(log_dir))
    print(f"end ({cycles} cycles, {t1 - t0:.0f} s): RSS {end_rss / MB:.1f} MB, growth "
          f"{(end_rss - start_rss) / MB:+.1f} MB (target < 5 MB)")
    print(f"bytes per cycle: {cycle_bytes / cycles:,.0f} ({files} files, split_chunks "
          f"{split_chunks})")
    print(f"bytes per idle hour: {idle_bytes / idle_hours:,.0f} (PING every {ping_interval} s, "
          f"{idle_hours:g} h simulated); RSS after the idle hours {idle_rss / MB:.1f} MB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=5000)
    parser.add_argument("--idle-hours", type=float, default=4.0)
    parser.add_argument("--split-chunks", type=int,
                        default=RecordingConfig.model_fields["split_chunks"].default,
                        help="the recording.split_chunks to run with (default: the config's)")
    args = parser.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    with tempfile.TemporaryDirectory(prefix="cellctl-soak-") as tmp:
        soak(Path(tmp), args.cycles, args.idle_hours, args.split_chunks)


if __name__ == "__main__":
    main()
