"""PLC driver against the PLC simulator: real pymodbus server, loopback TCP, a socat pty pair."""

from __future__ import annotations

import argparse
import ast
import asyncio
import contextlib
import math
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable
from itertools import product
from pathlib import Path
from typing import Any, TypeVar

import pytest
from pymodbus.client import AsyncModbusTcpClient

from cellctl import contract, runtime, states
from cellctl.commands import sim as sim_command
from cellctl.config import PlcConfig
from cellctl.contract import SAFETY_NONE, Command, Safety, State, StatusBit
from cellctl.io import modbus_link, plc_health, plc_modbus
from cellctl.io.plc_health import HealthLimits, Input, LinkHealth, LinkState, step
from cellctl.io.plc_modbus import (
    CommandEdge,
    PlcClient,
    PlcEvent,
    PlcLink,
    PlcLost,
    PlcRestored,
    SafetyChanged,
    StatusBlock,
)
from cellctl.sim import plc as sim_plc
from cellctl.sim.plc import PlcSim
from cellctl.transform import Oat

FAST: dict[str, Any] = {
    "poll_period": 0.02,
    "watchdog": 0.3,
    "request_timeout": 0.1,
    "reconnect_min": 0.05,
    "reconnect_max": 0.2,
}
E = TypeVar("E", bound=PlcEvent)


def tcp_config(sim: PlcSim, **overrides: Any) -> PlcConfig:
    return PlcConfig(host="127.0.0.1", port=sim.port, **(FAST | overrides))


@pytest.fixture
async def sim() -> AsyncIterator[PlcSim]:
    s = PlcSim()
    s.set_safety(True, True, True)
    s.set_valve_code(7)
    await s.start()
    yield s
    await s.stop()


@contextlib.asynccontextmanager
async def running(cfg: PlcConfig, **inject: Any) -> AsyncIterator[PlcClient]:
    client = PlcClient(cfg, **inject)
    await client.start()
    try:
        yield client
    finally:
        await client.close()


@pytest.fixture
async def client(sim: PlcSim) -> AsyncIterator[PlcClient]:
    async with running(tcp_config(sim)) as c:
        await expect(c, PlcRestored)
        await expect(c, SafetyChanged)
        yield c


async def expect(client: PlcClient, kind: type[E], timeout: float = 3.0) -> E:
    event = await asyncio.wait_for(client.next_event(), timeout)
    assert isinstance(event, kind), f"expected {kind.__name__}, got {event}"
    return event


async def polls(sim: PlcSim, n: int, timeout: float = 3.0) -> None:
    """Wait until cellctl has polled n more times (it bumps pc_heartbeat every poll)."""
    start = sim.pc_heartbeat
    async with asyncio.timeout(timeout):
        while (sim.pc_heartbeat - start) % 65536 < n:
            await asyncio.sleep(0.005)


async def held_bit_counts_only_after_low(sim: PlcSim, client: PlcClient,
                                         command: Command) -> None:
    """A bit high since before the PLC was (back) healthy: no edge and no ack until it has
    been seen at 0 and rises again (the contract's handshake)."""
    await polls(sim, 5)
    assert client.events.empty() and sim.command_ack == 0, f"held {command.name} counted"
    sim.set_command_bits(0)
    await polls(sim, 2)
    await sim.command(command)
    assert (await expect(client, CommandEdge)).command is command


async def test_each_edge_gives_one_event_and_the_handshake_completes(
    sim: PlcSim, client: PlcClient
) -> None:
    for command in Command:
        await sim.command(command, timeout=2.0)
        edge = await expect(client, CommandEdge)
        assert edge.command is command
        assert edge.valve_code == 7
        assert edge.safety == Safety(True, True, True)
    await polls(sim, 5)
    assert client.events.empty()
    assert sim.command_ack == 0


async def test_ack_is_held_while_the_plc_holds_its_bit(sim: PlcSim, client: PlcClient) -> None:
    sim.set_command_bits(Command.START | Command.RESET)
    first = await expect(client, CommandEdge)
    second = await expect(client, CommandEdge)
    assert {first.command, second.command} == {Command.START, Command.RESET}
    await polls(sim, 5)
    assert client.events.empty(), "a held bit must not repeat"
    assert sim.command_ack == Command.START | Command.RESET
    sim.set_command_bits(Command.RESET)
    await polls(sim, 3)
    assert sim.command_ack == Command.RESET
    sim.set_command_bits(0)
    await polls(sim, 3)
    assert sim.command_ack == 0
    assert client.events.empty()


async def test_a_bit_high_at_connect_counts_only_after_seen_low(sim: PlcSim) -> None:
    sim.set_command_bits(Command.START)
    async with running(tcp_config(sim)) as client:
        await expect(client, PlcRestored)
        await expect(client, SafetyChanged)
        await held_bit_counts_only_after_low(sim, client, Command.START)


async def test_status_block_round_trip_with_saturation_and_negatives(
    sim: PlcSim, client: PlcClient
) -> None:
    motion = Oat(-50.06, -5000.0, 5000.0, -179.99, 400.0, 12.34)
    client.set_status(StatusBlock(
        state=4, status=StatusBit.IN_POSITION | StatusBit.CALIBRATED, fault_code=9,
        cycle_count=65537, last_motion=motion,
    ))
    await sim.wait_state(4, timeout=2.0)
    got = sim.status()
    assert (got.state, got.status, got.fault_code, got.cycle_count) == (4, 20, 9, 1)
    assert got.last_motion == pytest.approx(Oat(-50.1, -3276.8, 3276.7, -179.99, 327.67, 12.34))
    words = sim.registers(106, 6)
    assert words == [(-501) & 0xFFFF, 0x8000, 0x7FFF, (-17999) & 0xFFFF, 0x7FFF, 1234]
    with pytest.raises(ValueError, match="last_motion"):
        StatusBlock(last_motion=Oat(math.nan, 0, 0, 0, 0, 0))


async def test_status_is_written_when_it_changes_with_fc3_and_fc16_only(
    sim: PlcSim, client: PlcClient
) -> None:
    full_block = (16, 100, 12)
    client.set_status(StatusBlock(state=1))
    await sim.wait_state(1, timeout=2.0)
    writes = sim.requests.count(full_block)
    await polls(sim, 10)
    assert sim.requests.count(full_block) == writes, "unchanged status must not be rewritten"
    client.set_status(StatusBlock(state=2))
    await sim.wait_state(2, timeout=2.0)
    assert sim.requests.count(full_block) == writes + 1
    assert {fc for fc, _, _ in sim.requests} == {3, 16}


async def test_pc_heartbeat_goes_up_by_one_every_poll(sim: PlcSim, client: PlcClient) -> None:
    def reads() -> int:
        return sim.requests.count((3, 0, 4))

    hb0, reads0 = sim.pc_heartbeat, reads()
    await polls(sim, 10)
    hb1, reads1 = sim.pc_heartbeat, reads()
    assert hb1 - hb0 >= 10
    assert abs((hb1 - hb0) - (reads1 - reads0)) <= 1


async def test_stale_plc_heartbeat_is_lost_then_restored_with_bits_rearmed(
    sim: PlcSim, client: PlcClient
) -> None:
    watchdog = client.cfg.watchdog
    sim.pause_heartbeat()
    paused = time.monotonic()
    lost = await expect(client, PlcLost)
    assert "PLC heartbeat (register 3) unchanged for more than" in lost.reason
    # the last beat came up to one heartbeat period before the pause; 0.5 s of slack above
    assert watchdog - sim.heartbeat_period - 0.02 <= lost.t - paused <= watchdog + 0.5
    assert client.safety == SAFETY_NONE
    assert not client.connected
    sim.set_command_bits(Command.START)  # rises while the PLC is lost: does not count
    await polls(sim, 3)
    sim.resume_heartbeat()
    await expect(client, PlcRestored)
    changed = await expect(client, SafetyChanged)
    assert (changed.previous, changed.safety) == (SAFETY_NONE, Safety(True, True, True))
    await held_bit_counts_only_after_low(sim, client, Command.START)


async def test_server_restart_on_same_port_is_lost_then_restored(
    sim: PlcSim, client: PlcClient
) -> None:
    port = sim.port
    await sim.stop()
    started = time.monotonic()
    lost = await expect(client, PlcLost)
    assert lost.t - started <= client.cfg.watchdog + 0.5  # slack for a busy machine
    sim.set_command_bits(Command.WELD_DONE)  # held across the reconnect
    await sim.start()
    assert sim.port == port
    await expect(client, PlcRestored)
    await expect(client, SafetyChanged)
    await held_bit_counts_only_after_low(sim, client, Command.WELD_DONE)


@contextlib.asynccontextmanager
async def raw_peer(reply: bytes | None) -> AsyncIterator[tuple[int, list[int]]]:
    """A TCP peer that is no Modbus server: answers `reply` to everything, or stays silent."""
    connections: list[int] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connections.append(1)
        with contextlib.suppress(ConnectionError):
            while await reader.read(256):
                if reply is not None:
                    writer.write(reply)
                    await writer.drain()
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    try:
        yield server.sockets[0].getsockname()[1], connections
    finally:
        server.close()


#: a Modbus TCP answer (transaction 1, unit 1, FC3) carrying 2 registers instead of 4
SHORT_ANSWER = bytes.fromhex("00010000000701030400010002")


@pytest.mark.parametrize(("reply", "reason"), [
    (b"\xde\xad\xbe\xef garbage \r\n" * 3, "no valid answer"),
    (b"\x00", "no valid answer"),
    (None, "no valid answer"),
    (SHORT_ANSWER, "answered 2 registers, expected 4"),
])
async def test_non_modbus_peer_is_plc_lost_not_a_crash(reply: bytes | None, reason: str) -> None:
    async with raw_peer(reply) as (port, connections), running(
        PlcConfig(port=port, **FAST)
    ) as client:
        lost = await expect(client, PlcLost)
        assert reason in lost.reason
        async with asyncio.timeout(3.0):  # the driver keeps retrying: it did not die
            while len(connections) < 2:
                await asyncio.sleep(0.02)
        assert not client.connected
        assert all(not isinstance(e, PlcRestored) for e in _drain(client))


async def test_wrong_register_map_is_lost_with_the_modbus_exception() -> None:
    sim = PlcSim(command_base=200)
    await sim.start()
    try:
        async with running(tcp_config(sim)) as client:
            lost = await expect(client, PlcLost)
            assert "registers 0..3" in lost.reason and "exception 2" in lost.reason
    finally:
        await sim.stop()


def _drain(client: PlcClient) -> list[PlcEvent]:
    events = []
    while not client.events.empty():
        events.append(client.events.get_nowait())
    return events


async def test_sim_answers_only_fc3_and_fc16_and_keeps_command_block_read_only(
    sim: PlcSim,
) -> None:
    raw = AsyncModbusTcpClient("127.0.0.1", port=sim.port, timeout=1.0, retries=0)
    assert await raw.connect()
    try:
        assert (await raw.write_register(100, 1, device_id=1)).exception_code == 1
        assert (await raw.write_registers(0, [1], device_id=1)).exception_code == 2
        assert (await raw.read_input_registers(0, count=4, device_id=1)).exception_code == 1
        assert sim.command_bits == 0
    finally:
        raw.close()


async def test_rtu_over_a_pty_pair(pty_pair: tuple[str, str]) -> None:
    client_end, plc_end = pty_pair
    # Linux ptys refuse parity bits (EINVAL), so the link here is 8N1, not the 8E1 default
    sim = PlcSim(serial_port=plc_end, parity="N")
    sim.set_safety(True, False, True)
    sim.set_valve_code(12)
    await sim.start()
    cfg = PlcConfig(transport="rtu", serial_port=client_end, parity="N", **FAST)
    try:
        async with running(cfg) as client:
            await expect(client, PlcRestored)
            changed = await expect(client, SafetyChanged)
            assert changed.safety == Safety(True, False, True)
            await sim.command(Command.CALIBRATE)
            edge = await expect(client, CommandEdge)
            assert (edge.command, edge.valve_code) == (Command.CALIBRATE, 12)
            motion = Oat(1, -2, 3, 0, 0, -4)
            client.set_status(StatusBlock(state=1, cycle_count=3, last_motion=motion))
            await sim.wait_state(1, timeout=2.0)
            assert sim.status().last_motion == Oat(1.0, -2.0, 3.0, 0.0, 0.0, -4.0)
            assert sim.status().cycle_count == 3
    finally:
        await sim.stop()


async def _stand_in_cell(client: PlcClient) -> None:
    """A minimal stand-in for the runtime: states follow the commands, one weld a cycle."""
    cycles = 0
    step = {
        Command.CALIBRATE: State.Calibrated,
        Command.START: State.AwaitingWeld,
        Command.WELD_DONE: State.Calibrated,
    }
    while True:
        event = await client.next_event()
        if isinstance(event, CommandEdge) and event.command in step:
            cycles += event.command is Command.WELD_DONE
            client.set_status(StatusBlock(state=step[event.command], cycle_count=cycles))


async def test_operator_script_runs_cycles(sim: PlcSim) -> None:
    sim.set_safety(False, False, False)
    async with running(tcp_config(sim)) as client:
        cell = asyncio.create_task(_stand_in_cell(client))
        operator = sim.operate(valve_code=3, pace=0.01, cycles=2, ack_timeout=0.3)
        done = await asyncio.wait_for(operator, 10.0)
        cell.cancel()
        assert done == 2
        assert sim.status().cycle_count == 2
        assert sim.registers(1, 2) == [7, 3]  # safety all ok, valve code 3


def test_sim_command_dispatches_to_the_plc_simulator() -> None:
    parser = argparse.ArgumentParser()
    sim_command.add_arguments(parser)
    args = parser.parse_args(["plc", "--port", "0", "--cycles", "1"])
    assert args.simulator is sim_plc
    assert (args.port, args.cycles, args.no_operator) == (0, 1, False)


def test_cellctl_sim_plc_serves_until_sigterm() -> None:
    code = (
        "import argparse, sys; from cellctl.sim import plc; p = argparse.ArgumentParser(); "
        "plc.add_cli(p); sys.exit(plc.run_cli(p.parse_args(sys.argv[1:])))"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "--port", "0", "--no-operator"],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stdout is not None
        line = ""
        deadline = time.monotonic() + 10.0
        while "PLC sim on" not in line:
            assert time.monotonic() < deadline and proc.poll() is None, "sim did not start"
            line = proc.stdout.readline()
        port = int(re.search(r":(\d+) ", line).group(1))  # type: ignore[union-attr]

        async def check() -> None:
            async with running(PlcConfig(port=port, **FAST)) as client:
                await expect(client, PlcRestored)

        asyncio.run(check())
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# --- the contract's values, defined once ------------------------------------------------


def test_contract_values_are_the_wire_contracts() -> None:
    assert [(s.name, int(s)) for s in contract.State] == [
        ("Idle", 0), ("Calibrated", 1), ("Measuring", 2), ("Moving", 3), ("AwaitingWeld", 4),
        ("Reset", 5), ("Verifying", 6), ("Fault", 9)]
    assert [(b.name, int(b)) for b in contract.StatusBit] == [
        ("READY", 1), ("BUSY", 2), ("IN_POSITION", 4), ("FAULT", 8), ("CALIBRATED", 16),
        ("RECORDING_OK", 32), ("ROBOT_LINK_OK", 64), ("MOCAP_LINK_OK", 128)]
    assert [(c.name, int(c)) for c in contract.Command] == [
        ("START", 1), ("WELD_DONE", 2), ("RESET", 4), ("CALIBRATE", 8)]
    assert contract.ALL_COMMANDS == 15
    assert Safety.from_register(0b101) == Safety(True, False, True)
    assert [Safety(*b).to_register() for b in ((1, 0, 0), (0, 1, 0), (0, 0, 1))] == [1, 2, 4]
    assert (contract.REG_PLC_HEARTBEAT, contract.REG_PC_HEARTBEAT,
            contract.REG_COMMAND_ACK, contract.REG_LAST_MOTION) == (3, 3, 5, 6)
    assert (contract.REG_ACHIEVED_MM, contract.REG_ACHIEVED_DEG, contract.REG_DRIFT_MM,
            contract.REG_CORRECTIONS, contract.CLOSED_LOOP_BLOCK_SIZE) == (12, 13, 14, 15, 16)


def test_a_closed_loop_block_is_16_registers_unsigned_and_saturating() -> None:
    from cellctl.io.plc_modbus import LoopFigures

    open_loop = StatusBlock(state=4).to_registers(1, 0)
    assert len(open_loop) == 12
    block = StatusBlock(state=6, loop=LoopFigures(0.4567, 0.1234, 1.25, 2))
    regs = block.to_registers(1, 0)
    assert len(regs) == 16 and regs[:12] == StatusBlock(state=6).to_registers(1, 0)
    assert regs[12:] == [46, 123, 125, 2]  # 0.01 mm, 0.001 deg, 0.01 mm, count
    assert StatusBlock.from_registers(regs).loop == LoopFigures(0.46, 0.123, 1.25, 2)
    assert StatusBlock.from_registers(open_loop).loop is None
    huge = StatusBlock(loop=LoopFigures(1e9, float("inf"), -3.0, 70000)).to_registers(0, 0)
    assert huge[12:] == [65535, 65535, 0, 65535]


#: module-level names that belong to the contract module alone
CONTRACT_NAMES = re.compile(r"REG_\w+|\w+_BLOCK_SIZE|MOTION_SCALE|ALL_COMMANDS|SAFETY_\w+")


RUNTIME_FILES = sorted(Path(runtime.__file__).parent.glob("*.py"))


@pytest.mark.parametrize("source", [Path(m.__file__) for m in (states, plc_modbus, sim_plc)]
                         + RUNTIME_FILES, ids=lambda p: p.stem)
def test_register_values_are_defined_only_in_the_contract_module(source: Path) -> None:
    """No second enum of register values, safety type or register offset anywhere else."""
    tree = ast.parse(source.read_text(encoding="utf-8"))
    own_enums = [node.name for node in tree.body if isinstance(node, ast.ClassDef) and any(
        ast.unparse(b) in ("IntEnum", "IntFlag", "NamedTuple") for b in node.bases)]
    assert own_enums == []
    assigned = [t.id for node in tree.body if isinstance(node, ast.Assign | ast.AnnAssign)
                for t in (node.targets if isinstance(node, ast.Assign) else [node.target])
                if isinstance(t, ast.Name) and CONTRACT_NAMES.fullmatch(t.id)]
    assert assigned == []
    assert states.State is contract.State and states.StatusBit is contract.StatusBit
    assert plc_modbus.Command is contract.Command and plc_modbus.Safety is contract.Safety


# --- the poll counter (what the systemd watchdog is fed by) ------------------------------


async def test_polls_count_every_poll(sim: PlcSim, client: PlcClient) -> None:
    before = client.polls
    await polls(sim, 10)
    assert client.polls - before >= 10


async def test_polls_advance_while_reconnecting_with_a_long_backoff() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here
    cfg = PlcConfig(host="127.0.0.1", port=port, **(FAST | {
        "reconnect_min": 1.0, "reconnect_max": 1.0}))
    async with running(cfg) as client:
        await expect(client, PlcLost)
        before = client.polls
        await asyncio.sleep(0.6)  # at most one connection attempt in here
        assert client.polls - before >= 2, "waiting out a backoff is progress, not a hang"


# --- the poll thread: closing ----------------------------------------------------------------


class Meddler:
    """Opens real links (modbus_link.open_link) and runs a test's hook before a request or
    the close: a request that hangs, a poll held up, a close that raises (a bug) are what
    the simulator cannot do. A hook that should run once clears itself."""

    def __init__(self) -> None:
        self.before_read: Callable[[], None] | None = None
        self.before_write: Callable[[], None] | None = None
        self.before_close: Callable[[], None] | None = None

    def open(self, cfg: PlcConfig, where: str) -> PlcLink:
        return _MeddledLink(modbus_link.open_link(cfg, where), self)


class _MeddledLink:
    def __init__(self, link: PlcLink, meddler: Meddler) -> None:
        self._link, self._meddler = link, meddler

    def read_holding_registers(self, address: int, count: int) -> list[int]:
        if (hook := self._meddler.before_read) is not None:
            hook()
        return self._link.read_holding_registers(address, count)

    def write_registers(self, address: int, values: list[int]) -> None:
        if (hook := self._meddler.before_write) is not None:
            hook()
        self._link.write_registers(address, values)

    def close(self) -> None:
        self._link.close()
        if (hook := self._meddler.before_close) is not None:
            hook()


def poll_threads() -> set[threading.Thread]:
    """The live poll threads (docs/plc.md: the thread is named plc-poll)."""
    return {t for t in threading.enumerate() if t.name == "plc-poll"}


async def started(cfg: PlcConfig, **inject: Any) -> tuple[PlcClient, threading.Thread]:
    """A client started and seen healthy, with the poll thread it started."""
    before = poll_threads()
    client = PlcClient(cfg, **inject)
    await client.start()
    (thread,) = poll_threads() - before
    await expect(client, PlcRestored)
    await expect(client, SafetyChanged)
    return client, thread



async def test_close_ends_the_poll_thread_at_once_and_nothing_follows(sim: PlcSim) -> None:
    client, thread = await started(tcp_config(sim))
    started_at = time.monotonic()
    await client.close()
    assert time.monotonic() - started_at < (
        client.cfg.poll_period + client.cfg.request_timeout + 0.2)
    assert not thread.is_alive()
    assert not client.connected and client.safety == SAFETY_NONE
    assert client.link_state is LinkState.CLOSED
    heartbeat = sim.pc_heartbeat
    sim.set_command_bits(0)
    await asyncio.sleep(0.05)
    sim.set_command_bits(Command.START)
    await asyncio.sleep(0.2)
    assert sim.pc_heartbeat == heartbeat, "no poll after close"
    assert client.events.empty()


async def test_a_poll_thread_that_outlives_close_emits_nothing(sim: PlcSim) -> None:
    """close() gives up on a poll that hangs; when that poll comes back with an edge and a
    stale heartbeat, CLOSED lets nothing through."""
    meddler = Meddler()
    client, thread = await started(tcp_config(sim), open_link=meddler.open)
    released = threading.Event()
    meddler.before_read = released.wait
    await asyncio.sleep(0.05)  # a read hangs now
    await client.close()
    assert thread.is_alive() and client.link_state is LinkState.CLOSED
    sim.set_command_bits(Command.START)  # what the late read will see
    meddler.before_read = None
    released.set()
    await asyncio.to_thread(thread.join, 2.0)
    assert not thread.is_alive()
    await asyncio.sleep(0.05)  # anything handed to the loop has arrived
    assert client.events.empty()
    assert sim.command_ack == 0


async def test_close_does_not_wait_out_a_reconnect_backoff() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here
    cfg = PlcConfig(port=port, **(FAST | {"reconnect_min": 5.0, "reconnect_max": 5.0}))
    before = poll_threads()
    client = PlcClient(cfg)
    await client.start()
    (thread,) = poll_threads() - before
    await expect(client, PlcLost)
    await asyncio.sleep(0.05)  # in the backoff now
    started = time.monotonic()
    await client.close()
    assert time.monotonic() - started < plc_modbus.BACKOFF_TICK / 2, "close waited for a tick"
    assert thread is not None and not thread.is_alive()


# --- the health watch: a poll thread that stops is no PLC ----------------------------------


async def test_a_stuck_poll_thread_reads_as_lost_at_once_and_is_reported(
        sim: PlcSim) -> None:
    meddler = Meddler()
    client, _ = await started(tcp_config(sim), open_link=meddler.open)
    released = threading.Event()
    # a request that does not return (a driver bug, tcdrain, ...)
    meddler.before_read = released.wait
    try:
        stuck_since = time.monotonic()
        async with asyncio.timeout(client.cfg.watchdog + 0.5):
            while client.connected:  # the gate stops trusting the last reading ...
                await asyncio.sleep(0.005)
        assert client.safety == SAFETY_NONE
        assert client.link_state is LinkState.STALE  # ... before any loss is reported
        lost = await expect(client, PlcLost)  # ... and the loop reports it
        assert "the PLC poll made no progress" in lost.reason
        max_poll_time = HealthLimits.from_config(client.cfg).max_poll_time
        assert lost.t - stuck_since < client.cfg.watchdog + 2 * max_poll_time
        sim.set_command_bits(Command.START)  # rises while the PLC is lost: must not count
        meddler.before_read = None
    finally:
        released.set()
    try:
        await expect(client, PlcRestored)  # the thread goes on: the PLC is back
        changed = await expect(client, SafetyChanged)
        assert changed.safety == Safety(True, True, True) == client.safety
        await held_bit_counts_only_after_low(sim, client, Command.START)
    finally:
        await client.close()


async def test_a_poll_held_up_past_the_watchdog_is_a_loss_even_if_the_plc_is_fine(
        sim: PlcSim) -> None:
    """Held up longer than the watchdog but not long enough for the health watch: the
    thread itself reports it, and what happened meanwhile counts as during a loss."""
    meddler = Meddler()
    async with running(tcp_config(sim), open_link=meddler.open) as client:
        await expect(client, PlcRestored)
        await expect(client, SafetyChanged)
        held = threading.Event()

        def held_up() -> None:  # after a poll's read: the next one is late
            meddler.before_write = None
            held.set()
            time.sleep(client.cfg.watchdog + 0.15)  # below watchdog + the max poll time

        meddler.before_write = held_up
        await asyncio.to_thread(held.wait, 2.0)
        sim.set_command_bits(Command.START)  # while nobody reads the PLC
        lost = await expect(client, PlcLost)
        assert "the poll was held up" in lost.reason
        await expect(client, PlcRestored)
        await expect(client, SafetyChanged)
        await held_bit_counts_only_after_low(sim, client, Command.START)


async def test_the_gate_follows_the_injected_clock(sim: PlcSim) -> None:
    """`connected`, `safety` and `link_state` judge the last reading by the driver's clock,
    at the instant they are asked; the poll thread's next reading, by that clock, is past
    the watchdog and reports the loss itself (held up or unchanged, as the heartbeat went)."""
    skew = 0.0
    meddler = Meddler()
    client, _ = await started(tcp_config(sim), open_link=meddler.open,
                              clock=lambda: time.monotonic() + skew)
    released = threading.Event()
    meddler.before_read = released.wait  # no reading changes the health meanwhile
    try:
        await asyncio.sleep(0.05)
        assert client.link_state is LinkState.HEALTHY and client.connected
        skew = client.cfg.watchdog + 0.01
        assert client.link_state is LinkState.STALE
        assert not client.connected and client.safety == SAFETY_NONE
        meddler.before_read = None
        released.set()
        lost = await expect(client, PlcLost)
        assert lost.reason.startswith("PLC heartbeat (register 3)"), lost.reason
        await expect(client, PlcRestored)
        assert client.link_state is LinkState.HEALTHY
    finally:
        released.set()
        await client.close()


async def test_a_name_lookup_that_hangs_is_bounded_and_named(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A dead DNS server cannot run here: getaddrinfo is made to hang."""
    def dead_dns(*args: Any, **kwargs: Any) -> None:
        time.sleep(3.0)
        raise socket.gaierror("test: no DNS server answers")

    monkeypatch.setattr(socket, "getaddrinfo", dead_dns)
    cfg = PlcConfig(host="plc.cell.invalid", port=502, **FAST)
    started = time.monotonic()
    async with running(cfg) as client:
        lost = await expect(client, PlcLost)
        assert "no answer to the name lookup of 'plc.cell.invalid' within 0.1 s" in lost.reason
        assert time.monotonic() - started < cfg.watchdog + 0.3
        before = client.polls
        await asyncio.sleep(0.5)
        assert client.polls > before, "the poll loop turns while the lookup hangs"


async def test_a_host_name_is_looked_up(sim: PlcSim) -> None:
    async with running(PlcConfig(host="localhost", port=sim.port, **FAST)) as client:
        await expect(client, PlcRestored)


def _break_once(meddler: Meddler) -> list[str]:
    """Make the next link close raise (a bug outside a poll); return the calls."""
    calls: list[str] = []

    def broken_once() -> None:
        meddler.before_close = None
        calls.append("raised")
        raise RuntimeError("a bug in the link's close")

    meddler.before_close = broken_once
    return calls


async def test_a_failure_outside_a_poll_before_first_contact_is_a_lost_plc() -> None:
    sim = PlcSim(command_base=200)  # every read fails: the link is dropped, and closed
    await sim.start()
    meddler = Meddler()
    calls = _break_once(meddler)
    client = PlcClient(tcp_config(sim, watchdog=2.0, reconnect_max=3.0),
                       open_link=meddler.open)
    await client.start()
    try:
        lost = await expect(client, PlcLost, timeout=1.0)  # before the 2 s watchdog
        assert lost.reason == (
            "internal error in the PLC driver: RuntimeError(\"a bug in the link's close\")")
        assert calls == ["raised"]
        before = client.polls
        await asyncio.sleep(0.6)  # waiting reconnect_max (3 s) to go on counts as turns
        assert client.polls - before >= 2, "the systemd watchdog must stay fed"
    finally:
        await client.close()
        await sim.stop()


async def test_the_poll_thread_outlives_a_failure_and_the_plc_comes_back(sim: PlcSim) -> None:
    meddler = Meddler()
    client, thread = await started(tcp_config(sim), open_link=meddler.open)
    try:
        calls = _break_once(meddler)
        await sim.stop()
        await expect(client, PlcLost)  # the link drop; the failure after it adds no second one
        await sim.start()
        await expect(client, PlcRestored, timeout=5.0)
        assert calls == ["raised"] and thread.is_alive()
    finally:
        await client.close()


# --- the link-health machine, state by state (plc_health.step, pure) ---------------------

S, In = LinkState, Input
RESTORED = "PlcRestored"
#: every state against every input, as docs/plc.md states it: (state, input, condition,
#: the state after, what is emitted: PlcRestored, or a PlcLost with this in its reason).
#: Written out here, not taken from the code: plc_health.cases() builds the inputs only.
EXPECTED_TRANSITIONS = [
    (S.CONNECTING, In.OPENED, "", S.CONNECTING, None),
    (S.CONNECTING, In.READ, "heartbeat changed", S.HEALTHY, RESTORED),
    (S.CONNECTING, In.READ, "heartbeat unchanged", S.CONNECTING, None),
    (S.CONNECTING, In.FAILED, "", S.CONNECTING, None),
    (S.CONNECTING, In.CRASHED, "", S.LOST, "<the failure>"),
    (S.CONNECTING, In.WATCH, "before the deadline", S.CONNECTING, None),
    (S.CONNECTING, In.WATCH, "past the deadline", S.LOST,
     "no healthy PLC within the watchdog after start: <the last failure>"),
    (S.CONNECTING, In.CLOSE, "", S.CLOSED, None),
    (S.HEALTHY, In.OPENED, "", S.HEALTHY, None),
    (S.HEALTHY, In.READ, "heartbeat changed", S.HEALTHY, None),
    (S.HEALTHY, In.READ, "heartbeat unchanged", S.HEALTHY, None),
    (S.HEALTHY, In.FAILED, "", S.LOST, "<the failure>"),
    (S.HEALTHY, In.CRASHED, "", S.LOST, "<the failure>"),
    (S.HEALTHY, In.WATCH, "", S.HEALTHY, None),
    (S.HEALTHY, In.CLOSE, "", S.CLOSED, None),
    (S.STALE, In.OPENED, "", S.STALE, None),
    (S.STALE, In.READ, "heartbeat changed", S.LOST, "the poll was held up"),
    (S.STALE, In.READ, "heartbeat unchanged", S.LOST, "unchanged for more than 0.5 s"),
    (S.STALE, In.FAILED, "", S.LOST, "<the failure>"),
    (S.STALE, In.CRASHED, "", S.LOST, "<the failure>"),
    (S.STALE, In.WATCH, "a live poll may still see it", S.STALE, None),
    (S.STALE, In.WATCH, "stale longer than a live poll takes", S.LOST,
     "the PLC poll made no progress"),
    (S.STALE, In.CLOSE, "", S.CLOSED, None),
    (S.LOST, In.OPENED, "", S.LOST, None),
    (S.LOST, In.READ, "", S.RESYNC, None),
    (S.LOST, In.FAILED, "", S.LOST, None),
    (S.LOST, In.CRASHED, "", S.LOST, None),
    (S.LOST, In.WATCH, "", S.LOST, None),
    (S.LOST, In.CLOSE, "", S.CLOSED, None),
    (S.RESYNC, In.OPENED, "", S.LOST, None),
    (S.RESYNC, In.READ, "heartbeat changed", S.HEALTHY, RESTORED),
    (S.RESYNC, In.READ, "heartbeat unchanged", S.RESYNC, None),
    (S.RESYNC, In.FAILED, "", S.LOST, None),
    (S.RESYNC, In.CRASHED, "", S.LOST, None),
    (S.RESYNC, In.WATCH, "", S.RESYNC, None),
    (S.RESYNC, In.CLOSE, "", S.CLOSED, None),
    *((S.CLOSED, what, "", S.CLOSED, None) for what in Input),
]
NOW = 100.0
LIMITS = plc_health.DOC_LIMITS


def test_every_state_against_every_input() -> None:
    cases = list(plc_health.cases(LIMITS, NOW))
    assert {(c.state, c.what) for c in cases} == set(product(LinkState, Input))
    assert [(c.state, c.what, c.when) for c in cases] == [r[:3] for r in EXPECTED_TRANSITIONS]
    for case, (*_, goes_to, emits) in zip(cases, EXPECTED_TRANSITIONS, strict=True):
        assert case.health.at(NOW) is case.state
        after = step(case.health, case.what, NOW, LIMITS, **case.kwargs)
        assert after.at(NOW) is goes_to, case
        if emits is None:
            assert after.event is None, case
        elif emits == RESTORED:
            assert after.event == PlcRestored(NOW), case
        else:
            assert isinstance(after.event, PlcLost), case
            assert after.event.t == NOW and emits in after.event.reason, case


def _healthy(heartbeat: int = 7, deadline: float = NOW + 0.2) -> LinkHealth:
    return LinkHealth(LinkState.HEALTHY, heartbeat, deadline)


def test_a_heartbeat_change_is_fresh_for_the_watchdog_from_when_its_request_went_out() -> None:
    after = step(_healthy(), Input.READ, NOW, LIMITS, heartbeat=8)
    assert (after.state, after.heartbeat, after.deadline) == (LinkState.HEALTHY, 8, NOW + 0.5)
    assert after.at(NOW + 0.5) is LinkState.HEALTHY and after.at(NOW + 0.51) is LinkState.STALE
    restored = step(LinkHealth(LinkState.RESYNC, 3), Input.READ, NOW, LIMITS, heartbeat=4)
    assert restored.deadline == NOW + 0.5 and restored.event == PlcRestored(NOW)


def test_a_steady_heartbeat_builds_nothing() -> None:
    """The poll thread calls `step` 50 times a second: between two heartbeat changes it
    hands back the very health it was given (no allocation)."""
    health = _healthy()
    assert step(health, Input.READ, NOW, LIMITS, heartbeat=7) is health
    assert step(health, Input.WATCH, NOW, LIMITS) is health
    resync = LinkHealth(LinkState.RESYNC, 7)
    assert step(resync, Input.READ, NOW, LIMITS, heartbeat=7) is resync
    waiting = step(plc_health.starting(NOW, LIMITS), Input.READ, NOW, LIMITS, heartbeat=7)
    assert step(waiting, Input.READ, NOW, LIMITS, heartbeat=7) is waiting


def test_after_any_loss_the_heartbeat_must_be_seen_changing_anew() -> None:
    """A reading in flight when the watch declares a loss, or the reading that reports it,
    is no proof of life: PlcRestored needs a change between two readings after the loss."""
    lost = step(_healthy(7, NOW - 1.0), Input.WATCH, NOW, LIMITS)  # the watch: no progress
    assert lost.state is LinkState.LOST and lost.heartbeat is None
    in_flight = step(lost, Input.READ, NOW, LIMITS, heartbeat=9)  # 9 != 7: not a change
    assert (in_flight.state, in_flight.heartbeat, in_flight.event) == (LinkState.RESYNC, 9, None)
    assert step(in_flight, Input.READ, NOW, LIMITS, heartbeat=10).state is LinkState.HEALTHY

    held_up = step(_healthy(7, NOW - 0.1), Input.READ, NOW, LIMITS, heartbeat=8)
    assert held_up.state is LinkState.LOST and isinstance(held_up.event, PlcLost)
    assert "not read for 0.60 s: the poll was held up" in held_up.event.reason
    baseline = step(held_up, Input.READ, NOW + 0.02, LIMITS, heartbeat=9)
    assert baseline.state is LinkState.RESYNC
    reopened = step(baseline, Input.OPENED, NOW, LIMITS)  # a new link: its own baseline
    assert reopened.state is LinkState.LOST and reopened.heartbeat is None


def test_the_first_contact_loss_names_the_last_failure() -> None:
    health = plc_health.starting(NOW, LIMITS)
    assert health.deadline == NOW + 0.5
    failed = step(health, Input.FAILED, NOW + 0.1, LIMITS, reason="connection refused")
    read = step(failed, Input.READ, NOW + 0.2, LIMITS, heartbeat=1)
    for before, why in ((health, "no connection attempt yet"), (failed, "connection refused"),
                        (read, "the PLC heartbeat (register 3) is not changing")):
        lost = step(before, Input.WATCH, NOW + 0.5, LIMITS).event
        assert lost == PlcLost(f"no healthy PLC within the watchdog after start: {why}",
                               NOW + 0.5)


def test_the_health_watch_looks_again_when_a_live_poll_would_have_reported() -> None:
    assert plc_health.watch_delay(plc_health.starting(NOW, LIMITS), NOW, LIMITS) == 0.5
    assert plc_health.watch_delay(_healthy(7, NOW + 0.3), NOW, LIMITS) == pytest.approx(
        0.3 + LIMITS.max_poll_time)
    assert plc_health.watch_delay(LinkHealth(LinkState.RESYNC, 1), NOW, LIMITS) == 0.25
    assert plc_health.watch_delay(LinkHealth(LinkState.CLOSED), NOW, LIMITS) is None


def test_doc_transition_table_is_generated_from_step() -> None:
    text = (Path(__file__).parents[1] / "docs" / "plc.md").read_text(encoding="utf-8")
    match = re.search(r"<!-- link-states:begin -->\n(.*?)<!-- link-states:end -->", text, re.S)
    assert match, "docs/plc.md has no link-states block"
    assert match.group(1) == plc_health.table(), (
        "regenerate with: python -m cellctl.io.plc_health")
