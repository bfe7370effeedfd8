"""Bench: PLC Modbus poll round trip and command-bit -> event latency; then the robot figures.

PlcSim (in the event loop) and PlcClient (its poll thread) share one process, over
loopback TCP (and Modbus RTU over a socat pty pair when socat is installed), with the
default config (20 ms poll). Latency is from the moment the simulated PLC sets a command bit to the
`CommandEdge` time stamp in cellctl; bits are set at a random phase of the poll.
Target: p99 < 2 poll periods. Run: `python bench/io.py`.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import random
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from cellctl.config import PlcConfig
from cellctl.io.plc_modbus import Command, CommandEdge, PlcClient, PlcRestored
from cellctl.logs import configure_logging
from cellctl.sim.plc import PlcSim

EDGES = 200


def _ms(samples: Sequence[float]) -> str:
    median, p99 = np.percentile(np.asarray(samples) * 1000.0, [50, 99])
    return f"median {median:6.2f} ms   p99 {p99:6.2f} ms   (n={len(samples)})"


async def _wait_event(client: PlcClient, kind: type) -> CommandEdge | PlcRestored:
    while True:
        event = await asyncio.wait_for(client.next_event(), 5.0)
        if isinstance(event, kind):
            return event  # type: ignore[return-value]


async def _ack_becomes(sim: PlcSim, value: bool) -> None:
    while bool(sim.command_ack) != value:
        await asyncio.sleep(0.001)


async def measure(sim: PlcSim, config: Callable[[PlcSim], PlcConfig], label: str) -> None:
    sim.set_safety(True, True, True)
    await sim.start()
    cfg = config(sim)
    client = PlcClient(cfg)
    await client.start()
    try:
        await _wait_event(client, PlcRestored)
        client.round_trips.clear()
        rng = random.Random(1)
        latencies = []
        for _ in range(EDGES):
            await asyncio.sleep(rng.uniform(0.0, cfg.poll_period))
            sim.set_command_bits(Command.START)
            t_set = time.monotonic()
            edge = await _wait_event(client, CommandEdge)
            latencies.append(edge.t - t_set)
            await _ack_becomes(sim, True)  # the rest of the four-phase handshake
            sim.set_command_bits(0)
            await _ack_becomes(sim, False)
        trips = list(client.round_trips)
    finally:
        await client.close()
        await sim.stop()
    period_ms = cfg.poll_period * 1000
    p99_periods = np.percentile(latencies, 99) / cfg.poll_period
    print(f"PLC over {label}, poll period {period_ms:.0f} ms")
    print(f"  poll round trip (FC3 read + FC16 write) : {_ms(trips)}")
    print(f"  command bit set -> CommandEdge          : {_ms(latencies)}")
    verdict = "ok" if p99_periods < 2 else "MISSED"
    print(f"  edge latency p99 = {p99_periods:.2f} poll periods (target < 2: {verdict})")


@contextlib.contextmanager
def pty_pair() -> Iterator[tuple[str, str] | None]:
    if shutil.which("socat") is None:
        yield None
        return
    with tempfile.TemporaryDirectory() as tmp:
        a, b = f"{tmp}/plc-a", f"{tmp}/plc-b"
        proc = subprocess.Popen(
            ["socat", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        try:
            deadline = time.monotonic() + 5.0
            while not (Path(a).exists() and Path(b).exists()) and time.monotonic() < deadline:
                time.sleep(0.02)
            yield a, b
        finally:
            proc.terminate()
            proc.wait(timeout=5)


async def bench_plc() -> None:
    await measure(PlcSim(), lambda sim: PlcConfig(port=sim.port), "Modbus TCP loopback")
    with pty_pair() as pair:
        if pair is None:
            print("PLC over RTU: skipped (socat not installed)")
            return
        # Linux ptys refuse parity bits, so 8N1 here; baud rate does not apply to a pty
        client_end, plc_end = pair
        await measure(PlcSim(serial_port=plc_end, parity="N"),
                      lambda _: PlcConfig(transport="rtu", serial_port=client_end, parity="N"),
                      "Modbus RTU on a pty pair (8N1)")


def run_robot_bench() -> None:
    path = Path(__file__).with_name("io_robot.py")
    if not path.exists():
        return
    spec = importlib.util.spec_from_file_location("io_robot", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    print()
    module.run()


if __name__ == "__main__":
    configure_logging("error")
    asyncio.run(bench_plc())
    run_robot_bench()
