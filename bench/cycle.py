"""Controller latency and CPU over simulated cycles: `python bench/cycle.py [--cycles 200]`.

The controller (CellRuntime, with a systemd watchdog feeder as under the service) runs
in this process; the simulated PLC, robot and mocap and the operator run in a child
process and talk to it over loopback, so `time.process_time()` here is the controller's
CPU alone (its recorder and solver threads included). The child marks the start and end
of each measured stretch through a pipe; a thread blocked on the pipe reads the CPU time
then, so that measuring adds no wake-ups of its own. Both processes stamp with
time.monotonic() (CLOCK_MONOTONIC, shared on Linux). Per cycle it measures:

- START edge (the PLC sets the bit) -> `MOVE` received by the robot simulator;
- safety drop seen (the driver's read of the bit) -> `STOP` received by the robot
  simulator, and the same from the PLC's register change (adds up to one poll);
- CPU while idle (Calibrated, nothing to do) and during normal cycles.

With `--closed-loop` the cell has the demo's tool markers and an honest robot
(`RobotErrorModel(seed)`), and per normal cycle it also measures START edge ->
IN_POSITION seen by the PLC, each verification (the robot's DONE -> the next corrective
MOVE on the wire, or IN_POSITION seen) and each correction (corrective MOVE -> its DONE).

Targets: START->MOVE p99 < 3 poll periods + the measuring window; STOP p99 < one poll
period; idle CPU < 2 % of a core; closed loop: verification p99 <= verify.settle_s +
the window (verify.frames at the mocap rate) + 0.1 s. Prints each figure and whether its
target is met; exit 0 when all are met, 1 otherwise.

`--live on` runs the controller with the live Foxglove view on and no client;
`--live viewer` with one viewer (a client in another process, bench/live.py's,
subscribed to every topic and reading all); `--live stuck` with a client that
subscribes to everything and never reads. The idle
CPU target is the one without a client: a viewer of /markers makes the idle cell read
frames at live.markers_hz for it (docs/operation.md has the figures of each).
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import subprocess
import sys
import tempfile
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
from live import VIEWER, stuck_client  # bench/live.py's clients (bench/ is on the path)

from cellctl.config import CellConfig, example_config_path, load_config
from cellctl.contract import Command, StatusBit
from cellctl.demo import Operator, Sims, closed_loop_reference, point_at
from cellctl.io.plc_modbus import PlcEvent, SafetyChanged
from cellctl.logs import configure_logging
from cellctl.record import schemas
from cellctl.runtime import CellRuntime
from cellctl.sim.robot import RobotErrorModel
from cellctl.states import State
from cellctl.systemd import Notifier, WatchdogFeeder

SPEED_SCALE = 40.0
MOCAP_HZ = 100.0
IDLE_SECONDS = 10.0
#: after the calibration: the mocap source's linger and the recorder's flush are over
SETTLE_SECONDS = 2.0
DROPS = ((False, True, True), (True, False, True), (True, True, False))
IDLE_CPU_TARGET = 0.02
#: the unit's WatchdogSec: the runtime's supervision then runs as under the service
WATCHDOG_SEC = 2.0


# --- the cell side (child process) ---------------------------------------------------------


def reference(closed_loop: bool, work: Path) -> CellConfig:
    """The reference cell, or with `closed_loop` the demo's closed-loop one."""
    if closed_loop:
        return closed_loop_reference(work)
    return load_config(example_config_path())


def cell_side(conn: Connection, cycles: int, seed: int, closed_loop: bool) -> None:
    configure_logging("warning", json=True, stream=open("/dev/null", "w"))  # noqa: SIM115
    asyncio.run(_cell_side(conn, cycles, seed, closed_loop))


def closed_loop_times(robot_received: list[tuple[float, str]], robot_sent: list[tuple[float, str]],
                      since: float, t_in: float) -> tuple[list[float], list[float]]:
    """(verifications, corrections) of one cycle in s: DONE -> next MOVE or IN_POSITION,
    and corrective MOVE -> its DONE."""
    moves = [(t, ln.split()[1]) for t, ln in robot_received if t > since and ln.startswith("MOVE ")]
    done = {ln.split()[1]: t for t, ln in robot_sent if t > since and ln.startswith("DONE ")}
    ends = [t for t, _ in moves[1:]] + [t_in]
    verifications = [end - done[seq] for (_, seq), end in zip(moves, ends, strict=True)]
    corrections = [done[seq] - t for t, seq in moves[1:]]
    return verifications, corrections


async def _cell_side(conn: Connection, cycles: int, seed: int, closed_loop: bool) -> None:
    loop = asyncio.get_running_loop()
    work = Path(tempfile.mkdtemp(prefix="cellctl-bench-cell-"))
    base = reference(closed_loop, work)
    sims = await Sims.start(base, seed=seed, speed_scale=SPEED_SCALE, rate_hz=MOCAP_HZ,
                            robot_error=RobotErrorModel(seed=seed) if closed_loop else None)
    conn.send((sims.plc.port, sims.robot.port, sims.mocap.port))
    await loop.run_in_executor(None, conn.recv)  # the controller is up
    op = Operator(sims, base, np.random.default_rng(seed), say=lambda _: None)
    plc, robot = sims.plc, sims.robot
    out: dict[str, Any] = {"start_move": [], "drops": [], "in_position": [], "verify": [],
                           "correct": [], "corrections": []}
    await op.calibrate()
    await asyncio.sleep(SETTLE_SECONDS)
    conn.send(("mark", "idle"))
    await asyncio.sleep(IDLE_SECONDS)
    conn.send(("mark", "idle"))
    codes = sorted(base.recipes)

    async def start() -> tuple[float, float]:
        await op.until(lambda b: bool(b.status & StatusBit.READY), "READY")
        code = int(op.rng.choice(codes))
        op.place_casting(base.recipes[code])
        plc.set_valve_code(code)
        n = len(sims.motions())
        t_edge = time.monotonic()
        await plc.command(Command.START)
        async with asyncio.timeout(10):
            while len(sims.motions()) == n:
                await asyncio.sleep(0.001)
        t_move = max(t for t, ln in robot.received if ln.startswith("MOVE "))
        return t_edge, t_move

    for i in range(cycles):
        # a normal cycle: START -> MOVE latency, and the CPU window
        await op.until(lambda b: bool(b.status & StatusBit.READY), "READY")
        conn.send(("mark", "cycle"))
        t_edge, t_move = await start()
        out["start_move"].append(t_move - t_edge)
        await op.in_state(State.AwaitingWeld)
        t_in = time.monotonic()
        if closed_loop:
            out["in_position"].append(t_in - t_edge)
            verifications, corrections = closed_loop_times(robot.received, robot.sent, t_edge,
                                                           t_in)
            out["verify"] += verifications
            out["correct"] += corrections
            out["corrections"].append(len(corrections))
        await plc.command(Command.WELD_DONE)  # returns in Reset: Calibrated is back home
        await op.in_state(State.Calibrated)
        conn.send(("mark", "cycle"))
        # a safety drop while the robot moves: -> STOP latency, then RESET
        t_edge, t_move = await start()
        out["start_move"].append(t_move - t_edge)
        t_drop = time.monotonic()
        plc.set_safety(*DROPS[i % len(DROPS)])
        async with asyncio.timeout(5):
            while not any(t > t_drop for t, ln in robot.received if ln.startswith("STOP ")):
                await asyncio.sleep(0.001)
        t_stop = min(t for t, ln in robot.received if ln.startswith("STOP ") and t > t_drop)
        out["drops"].append((t_drop, t_stop))
        await op.in_state(State.Fault)
        plc.set_safety(True, True, True)
        await asyncio.sleep(0.05)
        await plc.command(Command.RESET)
        await op.in_state(State.Calibrated)
    conn.send(("result", out))
    await sims.stop()


# --- the controller side (this process) ----------------------------------------------------


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.array(values), q))


Mark = tuple[float, float]  # (monotonic, process CPU seconds)


def listen(conn: Connection, marks: dict[str, list[Mark]]) -> dict[str, Any]:
    """In a thread: note the time and this process's CPU at each mark; return the result."""
    while True:
        kind, value = conn.recv()
        if kind == "result":
            return dict(value)
        marks.setdefault(value, []).append((time.monotonic(), time.process_time()))


def cpu_share(marks: list[Mark]) -> tuple[float, float]:
    """(CPU seconds, wall seconds) summed over the stretches between pairs of marks."""
    pairs = list(zip(marks[::2], marks[1::2], strict=True))
    return (sum(c1 - c0 for (_, c0), (_, c1) in pairs),
            sum(t1 - t0 for (t0, _), (t1, _) in pairs))


async def bare_timer_cpu(period: float, seconds: float = 3.0) -> float:
    """For scale: a core's share that an asyncio loop doing nothing but waking every
    `period` costs here (on a VM, waking up is most of an idle poll loop's cost)."""
    loop = asyncio.get_running_loop()
    cpu, t0 = time.process_time(), loop.time()
    due = t0
    while loop.time() < t0 + seconds:
        due += period
        await asyncio.sleep(max(0.0, due - loop.time()))
    return (time.process_time() - cpu) / (loop.time() - t0)


LiveMode = str  # "off", "on" (no client), "viewer", "stuck"


def with_live(cfg: Any, mode: LiveMode) -> Any:
    if mode == "off":
        return cfg
    return cfg.model_copy(update={"live": cfg.live.model_copy(update={"enabled": True,
                                                                       "port": 0})})


async def attach_client(rt: CellRuntime, mode: LiveMode) -> Any:
    """The live client of `mode`, subscribed to every topic once this returns."""
    endpoints = rt.monitoring.endpoints
    if mode in ("off", "on") or endpoints is None or endpoints.live is None:
        return None
    live = endpoints.live
    client: Any
    if mode == "viewer":
        client = subprocess.Popen([sys.executable, "-c", VIEWER, str(live.port), "1e6",
                                   str(len(schemas.TOPICS))], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)  # its end: the server closes
    else:
        client = await asyncio.to_thread(stuck_client, live.port)
    async with asyncio.timeout(20):
        while not live.wants(schemas.MOCAP):
            await asyncio.sleep(0.01)
    return client


async def controller(cycles: int, seed: int, closed_loop: bool,
                     live_mode: LiveMode = "off") -> int:
    ctx = mp.get_context("spawn")
    here, there = ctx.Pipe()
    child = ctx.Process(target=cell_side, args=(there, cycles, seed, closed_loop), daemon=True)
    child.start()
    loop = asyncio.get_running_loop()
    ports = await loop.run_in_executor(None, here.recv)
    base = reference(closed_loop, Path(tempfile.mkdtemp(prefix="cellctl-bench-")))
    cfg = with_live(point_at(base, *ports), live_mode)
    floor = await bare_timer_cpu(cfg.plc.poll_period)
    seen: list[float] = []
    marks: dict[str, list[Mark]] = {}
    with tempfile.TemporaryDirectory(prefix="cellctl-bench-") as tmp, \
            open(Path(tmp) / "controller.log", "w") as log:
        configure_logging("info", json=True, stream=log)
        feeder = WatchdogFeeder(Notifier({}), WATCHDOG_SEC)  # the service's supervision
        rt = CellRuntime(cfg, state_dir=Path(tmp) / "state", log_dir=Path(tmp) / "logs",
                         watchdog=feeder)
        next_event = rt.plc.next_event

        async def spy() -> PlcEvent:  # when the driver saw each safety drop
            event = await next_event()
            if isinstance(event, SafetyChanged) and not event.safety.all_ok:
                seen.append(event.t)
            return event

        rt.plc.next_event = spy  # type: ignore[method-assign]

        await rt.start()
        client = await attach_client(rt, live_mode)
        here.send("go")
        result = await loop.run_in_executor(None, listen, here, marks)
        live = rt.monitoring.endpoints.live if rt.monitoring.endpoints else None
        stats = live.stats if live is not None else None
        await rt.close()
        if isinstance(client, subprocess.Popen):
            client.terminate()
            client.wait(10)
        elif client is not None:
            client.close()
    child.join(10)
    print(f"live view: {live_mode}" + ("" if stats is None else
          f" (sent {stats.sent}, dropped {stats.dropped}, marker frames throttled "
          f"{stats.throttled})"))
    verify_target = (cfg.verify.settle_s + cfg.verify.frames / MOCAP_HZ + 0.1
                     if closed_loop else None)
    return report(cfg.plc.poll_period, cfg.solver.measure_frames / MOCAP_HZ, cycles, result,
                  seen, marks, floor, verify_target, idle_judged=live_mode in ("off", "on"))


def report(poll: float, window: float, cycles: int, result: dict[str, Any], seen: list[float],
           marks: dict[str, list[Mark]], floor: float, verify_target: float | None = None,
           idle_judged: bool = True) -> int:
    """Print the figures; `idle_judged` False: a live client watches /markers, so the idle
    cell reads frames for it and the idle target (a cell nobody watches) does not apply."""
    start_move = [v * 1e3 for v in result["start_move"]]
    drops = result["drops"]
    # the driver sees each drop once (recovering raises the bits again: no drop event)
    from_seen = [(stop - s) * 1e3 for (_, stop), s in zip(drops, seen, strict=False)]
    from_register = [(stop - drop) * 1e3 for drop, stop in drops]
    idle_cpu, idle_wall = cpu_share(marks["idle"])
    idle = idle_cpu / idle_wall
    busy_cpu, busy_wall = cpu_share(marks["cycle"])
    move_target = (3 * poll + window) * 1e3
    stop_target = poll * 1e3
    met = {"move": percentile(start_move, 99) < move_target,
           "stop": percentile(from_seen, 99) < stop_target, "idle": idle < IDLE_CPU_TARGET}
    if not idle_judged:
        del met["idle"]

    def verdict(name: str) -> str:
        if name not in met:
            return "not judged: a live client watches /markers"
        return "met" if met[name] else "MISSED"

    print(f"cellctl bench/cycle.py: {cycles} cycles + {cycles} safety drops; poll "
          f"{poll * 1e3:.0f} ms, measuring window {window * 1e3:.0f} ms, mocap {MOCAP_HZ:.0f} Hz")
    print(f"START edge -> MOVE on the wire:   median {np.median(start_move):7.1f} ms, p99 "
          f"{percentile(start_move, 99):7.1f} ms  (target p99 < {move_target:.0f} ms: "
          f"{verdict('move')})")
    print(f"safety drop seen -> STOP:         median {np.median(from_seen):7.2f} ms, p99 "
          f"{percentile(from_seen, 99):7.2f} ms  (target p99 < {stop_target:.0f} ms: "
          f"{verdict('stop')})")
    print(f"safety register -> STOP:          median {np.median(from_register):7.2f} ms, p99 "
          f"{percentile(from_register, 99):7.2f} ms  (includes the PLC poll)")
    print(f"controller CPU, idle:             {100 * idle:5.2f} % of a core over {idle_wall:.0f} s"
          f"  (target < {100 * IDLE_CPU_TARGET:.0f} %: {verdict('idle')})")
    print(f"controller CPU, during cycles:    {100 * busy_cpu / busy_wall:5.2f} % of a core over "
          f"{busy_wall:.0f} s")
    print(f"for scale, a bare asyncio timer every {poll * 1e3:.0f} ms: {100 * floor:5.2f} % of a "
          "core on this machine")
    if verify_target is not None:
        met["verify"] = closed_loop_report(result, verify_target)
    ok = all(met.values())
    missed = ", ".join(k for k, v in met.items() if not v)
    print("targets met" if ok else f"TARGET MISSED: {missed}")
    return 0 if ok else 1


def closed_loop_report(result: dict[str, Any], target: float) -> bool:
    """Print the closed loop's figures; whether verification p99 meets `target` (s)."""
    ms = {k: [v * 1e3 for v in result[k]] for k in ("in_position", "verify", "correct")}
    counts = np.bincount(result["corrections"])
    print(f"START edge -> IN_POSITION:        median {np.median(ms['in_position']):7.1f} ms, p99 "
          f"{percentile(ms['in_position'], 99):7.1f} ms  (corrections per cycle: "
          + ", ".join(f"{n}: {c}" for n, c in enumerate(counts) if c) + ")")
    ok = percentile(ms["verify"], 99) <= target * 1e3
    print(f"each verification (DONE -> MOVE / IN_POSITION): median {np.median(ms['verify']):6.1f}"
          f" ms, p99 {percentile(ms['verify'], 99):6.1f} ms  (target p99 <= settle + window + "
          f"100 ms = {target * 1e3:.0f} ms: {'met' if ok else 'MISSED'})")
    if ms["correct"]:
        print(f"each correction (MOVE -> DONE):   median {np.median(ms['correct']):7.1f} ms, p99 "
              f"{percentile(ms['correct'], 99):7.1f} ms  (the robot's motion, "
              f"{SPEED_SCALE:g}x the configured speed)")
    return ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cycles", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--closed-loop", action="store_true",
                        help="tool markers and an honest robot: state 6 and corrections")
    parser.add_argument("--live", choices=("off", "on", "viewer", "stuck"), default="off",
                        help="the live view off, on with no client, on with one viewer "
                             "reading everything, or on with a client that never reads")
    args = parser.parse_args()
    return asyncio.run(controller(args.cycles, args.seed, args.closed_loop, args.live))


if __name__ == "__main__":
    sys.exit(main())
