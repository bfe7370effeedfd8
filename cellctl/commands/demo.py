"""`cellctl demo`: the whole cell simulated on this machine, a calibration and N cycles.

PLC, robot and motion-capture simulators start on loopback (free ports), the controller
runs on the reference cell (examples/cell.toml, shipped in the package) pointed at them,
and the simulated PLC drives it as an operator would. By default the cell has tool
markers (closed loop) and the robot is honest (a seeded 1-2 mm absolute error):
each cycle prints the error after the first move, after the corrections, and the drift
at home; `--open-loop` runs the same cell and robot without tool markers. Each phase
prints one line; a table closes the run with, per cycle, the motion sent, the positioning
error against the simulated truth and the cycle time. `--fault` takes one cycle down the
fault path and back (RESET; `drift` bumps the simulated camera, then calibrates again).
Exit 1 when a cycle fails; Ctrl-C or SIGTERM stop it cleanly (the recording is closed)
with exit 130 or 143. `--live` serves the live Foxglove view (`[live]` defaults,
ws://127.0.0.1:8765) during the demo and after it until Ctrl-C (then the exit code is the
demo's), and writes the cell's Foxglove layout next to the log.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
import tempfile
from pathlib import Path

import numpy as np

from cellctl import argtypes
from cellctl.config import CellConfig, load_config
from cellctl.demo import (
    FAULTS,
    CycleReport,
    FaultKind,
    SimCell,
    closed_loop_reference,
    reference_config_path,
    sim_cell,
    summary_table,
    tolerance_text,
)
from cellctl.live import ListenError
from cellctl.live.layout import layout_json
from cellctl.logs import configure_logging
from cellctl.runtime import stamp
from cellctl.sim.robot import RobotErrorModel


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cycles", type=int, default=5, help="cycles to run (default 5)")
    parser.add_argument("--logs", type=Path, default=Path("logs"),
                        help="where the recording and the log go (default ./logs)")
    parser.add_argument("--fault", choices=sorted(FAULTS),
                        help="take one cycle down this fault path, then RESET")
    parser.add_argument("--seed", type=argtypes.non_negative_int, default=0,
                        help="seed of the casting poses, the marker noise and the robot's "
                        "error (default 0)")
    parser.add_argument("--open-loop", action="store_true",
                        help="the same cell and honest robot without tool markers: one MOVE, "
                        "no verification, no correction")
    parser.add_argument("--live", action="store_true",
                        help="serve the live Foxglove view (ws://127.0.0.1:8765) during the "
                             "demo and after it, until Ctrl-C")
    parser.add_argument("--live-port", type=argtypes.non_negative_int, default=None,
                        metavar="PORT", help="the live view's port (default live.port, 8765; "
                                             "0: any free one, printed)")


def _logs_problem(logs: Path) -> str | None:
    """Why `--logs` cannot hold the demo's recording and log, or None when it can."""
    if logs.exists() and not logs.is_dir():
        return f"--logs {logs} is a file: give a directory (it is created if missing)"
    try:
        logs.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        return f"--logs {logs}: cannot create the directory ({err.strerror or err})"
    if not os.access(logs, os.W_OK | os.X_OK):
        return f"--logs {logs}: the directory is not writable: give another one"
    return None


def run(args: argparse.Namespace) -> int:
    if args.cycles < 1:
        print(f"cellctl demo: --cycles must be at least 1, got {args.cycles}", file=sys.stderr)
        return 2
    problem = _logs_problem(args.logs)
    if problem:
        print(f"cellctl demo: {problem}", file=sys.stderr)
        return 2
    if args.fault == "drift" and args.open_loop:
        print("cellctl demo: --fault drift needs the tool markers: drop --open-loop",
              file=sys.stderr)
        return 2
    live = args.live or args.live_port is not None
    return asyncio.run(demo(args.cycles, args.logs, args.fault, args.seed, args.open_loop,
                            live=live, live_port=args.live_port))


def _with_live(base: CellConfig, port: int | None) -> CellConfig:
    update: dict[str, object] = {"enabled": True}
    if port is not None:
        update["port"] = port
    return base.model_copy(update={"live": base.live.model_copy(update=update)})


def _announce_live(cell: SimCell, logs: Path) -> None:
    """Where to watch: the URL, and the layout (the one in docs/foxglove/, written here)."""
    endpoints = cell.runtime.monitoring.endpoints
    if endpoints is None or endpoints.live is None:
        return
    layout = logs / "cellctl-foxglove-layout.json"
    layout.write_text(layout_json(), encoding="utf-8")
    print(f"live view: ws://{cell.cfg.live.host}:{endpoints.live.port} (Foxglove: Open "
          f"connection > Foxglove WebSocket); layout: {layout} (Foxglove: Layouts > Import)",
          flush=True)


async def _run_cycles(cell: SimCell, cycles: int, fault: FaultKind | None,
                      reports: list[CycleReport]) -> None:
    """Calibrate, then `cycles` cycles (one down the `fault` path), into `reports`."""
    sims = cell.sims
    print(f"cell up: PLC sim :{sims.plc.port}, robot sim :{sims.robot.port}, "
          f"mocap sim :{sims.mocap.port}; recording to {cell.runtime.recording}", flush=True)
    await cell.operator.calibrate()
    codes = sorted(cell.cfg.recipes)
    fault_at = min(2, cycles) if fault else 0
    for n in range(1, cycles + 1):
        code = int(cell.operator.rng.choice(codes))
        reports.append(await cell.operator.cycle(
            n, cycles, code, fault if n == fault_at else None))


async def demo(cycles: int, logs: Path, fault: FaultKind | None, seed: int,
               open_loop: bool = False, live: bool = False,
               live_port: int | None = None) -> int:
    """Run the demo; Ctrl-C or SIGTERM stops it cleanly and the exit code is 128 + the
    signal number (with `live`, once the cycles are done, it is the end the demo waits for:
    the exit code is then the demo's). A signal cancels the cycles only, never the
    controller's close, so the recording always gets its footer."""
    log_file = logs / f"demo-{stamp()}.log"
    reports: list[CycleReport] = []
    recording = None
    loop = asyncio.get_running_loop()
    work: asyncio.Task[None] | None = None
    stopped_by: list[signal.Signals] = []
    stopped = asyncio.Event()
    lingered = False

    def stop(sig: signal.Signals) -> None:
        stopped.set()
        if not stopped_by and not lingered:
            stopped_by.append(sig)
            if work is not None:
                work.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop, sig)
    with log_file.open("w", encoding="utf-8") as stream, \
            tempfile.TemporaryDirectory(prefix="cellctl-demo-") as state:
        configure_logging("info", json=True, stream=stream)
        base = (load_config(reference_config_path()) if open_loop
                else closed_loop_reference(Path(state)))
        if live:
            base = _with_live(base, live_port)
        try:
            async with sim_cell(base, state_dir=Path(state), log_dir=logs, seed=seed,
                                robot_error=RobotErrorModel(seed=seed)) as cell:
                recording = cell.runtime.recording
                _announce_live(cell, logs)
                if not stopped_by:  # a signal during start-up: straight to the close
                    work = asyncio.create_task(_run_cycles(cell, cycles, fault, reports))
                    await asyncio.wait([work])
                    if not work.cancelled():
                        work.result()  # the failure of a step, if any
                if live and not stopped_by:
                    lingered = True
                    print("demo done; the live view stays up until Ctrl-C", flush=True)
                    await stopped.wait()
        except ListenError as err:
            print(f"cellctl demo: cannot start the live view: {err}", file=sys.stderr)
            return 1
        except (TimeoutError, RuntimeError, OSError) as err:
            print(f"cellctl demo: stopped: {err}", file=sys.stderr)
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
    print()
    for line in summary_table(reports):
        print(line)
    ok = len(reports) == cycles and all(r.ok for r in reports)
    errors = [r.error_mm for r in reports if r.error_mm is not None]
    if errors:
        print(f"positioning error{'' if open_loop else ' after the corrections'}: mean "
              f"{np.mean(errors):.2f} mm, max {max(errors):.2f} mm (the recipes' tolerance: "
              f"{tolerance_text(base)})")
    firsts = [r.first_mm for r in reports if r.first_mm is not None]
    if firsts:
        print(f"error after the first move (what an open-loop cell would weld): mean "
              f"{np.mean(firsts):.2f} mm, max {max(firsts):.2f} mm")
    print(f"recording: {recording} (cellctl info / cellctl replay read it); "
          f"log: {log_file}")
    if stopped_by:
        sig = stopped_by[0]
        print(f"cellctl demo: stopped by {sig.name} after {len(reports)} of {cycles} cycles; "
              f"the recording is closed", file=sys.stderr)
        return 128 + int(sig)
    print("demo OK" if ok else "demo FAILED")
    return 0 if ok else 1
