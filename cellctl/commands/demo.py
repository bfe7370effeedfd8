"""`cellctl demo`: the whole cell simulated on this machine, a calibration and N cycles.

PLC, robot and motion-capture simulators start on loopback (free ports), the controller
runs on examples/cell.toml pointed at them, and the simulated PLC drives it as an
operator would. Each phase prints one line; a table closes the run with, per cycle, the
motion sent, the positioning error against the simulated truth and the cycle time.
`--fault` takes one cycle down the fault path and back (RESET). Exit 1 when a cycle fails.
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.config import example_config_path, load_config
from cellctl.demo import FAULTS, CycleReport, FaultKind, sim_cell, summary_table
from cellctl.logs import configure_logging
from cellctl.runtime import stamp


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cycles", type=int, default=5, help="cycles to run (default 5)")
    parser.add_argument("--logs", type=Path, default=Path("logs"),
                        help="where the recording and the log go (default ./logs)")
    parser.add_argument("--fault", choices=sorted(FAULTS),
                        help="take one cycle down this fault path, then RESET")
    parser.add_argument("--seed", type=int, default=0, help="casting poses and marker noise")


def run(args: Any) -> int:
    if args.cycles < 1:
        print("cellctl demo: --cycles must be at least 1")
        return 2
    return asyncio.run(demo(args.cycles, args.logs, args.fault, args.seed))


async def demo(cycles: int, logs: Path, fault: FaultKind | None, seed: int) -> int:
    logs.mkdir(parents=True, exist_ok=True)
    log_file = logs / f"demo-{stamp()}.log"
    reports: list[CycleReport] = []
    recording = None
    with log_file.open("w", encoding="utf-8") as stream, \
            tempfile.TemporaryDirectory(prefix="cellctl-demo-") as state:
        configure_logging("info", json=True, stream=stream)
        base = load_config(example_config_path(), log_warnings=False)
        fault_at = min(2, cycles) if fault else 0
        try:
            async with sim_cell(base, state_dir=Path(state), log_dir=logs, seed=seed) as cell:
                recording = cell.runtime.recording
                sims = cell.sims
                print(f"cell up: PLC sim :{sims.plc.port}, robot sim :{sims.robot.port}, "
                      f"mocap sim :{sims.mocap.port}; recording to {recording}")
                await cell.operator.calibrate()
                codes = sorted(cell.cfg.recipes)
                for n in range(1, cycles + 1):
                    code = int(cell.operator.rng.choice(codes))
                    reports.append(await cell.operator.cycle(
                        n, cycles, code, fault if n == fault_at else None))
        except (TimeoutError, RuntimeError, OSError) as err:
            print(f"demo stopped: {err}")
    print()
    for line in summary_table(reports):
        print(line)
    ok = len(reports) == cycles and all(r.ok for r in reports)
    errors = [r.error_mm for r in reports if r.error_mm is not None]
    if errors:
        print(f"positioning error: mean {np.mean(errors):.2f} mm, max {max(errors):.2f} mm")
    print(f"recording: {recording} (cellctl info / cellctl replay read it); "
          f"log: {log_file}")
    print("demo OK" if ok else "demo FAILED")
    return 0 if ok else 1
