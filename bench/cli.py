"""Bench: start-up time of `cellctl --version` and `cellctl --help` against a bare Python.

The CLI imports only the command being run, so listing the commands costs little more
than the interpreter itself. Target: each <= 8x `python -c pass` (median of the runs).
Run: `python bench/cli.py [RUNS]` (default 20).
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time


def _median_s(args: list[str], runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(args, check=True, stdout=subprocess.DEVNULL)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    runs = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    bare = _median_s([sys.executable, "-c", "pass"], runs)
    print(f"python -c pass: median {bare * 1000:.0f} ms ({runs} runs)")
    for flag in ("--version", "--help"):
        took = _median_s([sys.executable, "-m", "cellctl.cli", flag], runs)
        print(f"cellctl {flag}: median {took * 1000:.0f} ms, {took / bare:.1f}x python -c pass "
              "(target <= 8x)")


if __name__ == "__main__":
    main()
