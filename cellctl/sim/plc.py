"""PLC simulator: a real pymodbus server holding the contract's registers, playing the PLC.

It keeps the PLC's side of the wire contract (section 1): a heartbeat every 50 ms, the
safety bits, the valve code and the four-phase command handshake; and it only answers
function codes 3 and 16, so a driver that strays from the contract fails against it.
`cellctl sim plc` runs it with an operator script that drives cycles through a real cellctl.
The register values come from cellctl.contract and the status block codec from the
driver, so the map exists once.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from collections import deque
from collections.abc import Callable
from enum import IntEnum
from typing import Any

import structlog
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.server.base import ModbusBaseServer
from pymodbus.simulator import DataType, SimData, SimDevice

from cellctl import argtypes
from cellctl.config import ConfigError, PlcConfig, load_config
from cellctl.contract import (
    CLOSED_LOOP_BLOCK_SIZE,
    COMMAND_BLOCK_SIZE,
    REG_COMMAND,
    REG_COMMAND_ACK,
    REG_PC_HEARTBEAT,
    REG_PLC_HEARTBEAT,
    REG_SAFETY,
    REG_VALVE_CODE,
    STATUS_BLOCK_SIZE,
    Command,
    Safety,
    State,
    StatusBit,
)
from cellctl.faults import FaultCode
from cellctl.io.plc_modbus import StatusBlock

log = structlog.get_logger()

#: the only function codes the contract allows: read and write holding registers
ALLOWED_FUNCTION_CODES = (3, 16)


#: what the operator does next in each state that waits for them
OPERATOR_STEP: dict[int, Command] = {
    State.Idle: Command.CALIBRATE,
    State.Calibrated: Command.START,
    State.AwaitingWeld: Command.WELD_DONE,
    State.Fault: Command.RESET,
}


class PlcSim:
    """Modbus TCP server on `host:port` (port 0 picks a free one), or RTU on `serial_port`.

    `closed_loop`: map the 16-register status block of a cell with tool markers (112-115:
    achieved error, drift, corrections); else the 12 of every other cell."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        unit_id: int = 1,
        *,
        serial_port: str | None = None,
        baudrate: int = 19200,
        bytesize: int = 8,
        parity: str = "E",
        stopbits: int = 1,
        command_base: int = 0,
        status_base: int = 100,
        heartbeat_period: float = 0.05,
        closed_loop: bool = False,
    ) -> None:
        self.host = host
        self.port = port
        self.unit_id = unit_id
        self.serial_port = serial_port
        self._line = (baudrate, bytesize, parity, stopbits)
        self.command_base = command_base
        self.status_base = status_base
        self.heartbeat_period = heartbeat_period
        self.status_size = CLOSED_LOOP_BLOCK_SIZE if closed_loop else STATUS_BLOCK_SIZE
        self._regs = {a: 0 for a in range(command_base, command_base + COMMAND_BLOCK_SIZE)}
        self._regs.update({a: 0 for a in range(status_base, status_base + self.status_size)})
        #: (function code, address, count) of recent requests, newest last
        self.requests: deque[tuple[int, int, int]] = deque(maxlen=1000)
        self._written = asyncio.Event()
        self._beating = True
        self._server: ModbusBaseServer | None = None
        self._heartbeat_task: asyncio.Task[None] | None = None

    @property
    def where(self) -> str:
        if self.serial_port:
            return f"rtu {self.serial_port} unit {self.unit_id}"
        return f"tcp {self.host}:{self.port} unit {self.unit_id}"

    async def start(self) -> None:
        """Listen (again on the same port after a stop) and start the heartbeat."""
        device = SimDevice(
            id=self.unit_id,
            simdata=[
                SimData(self.command_base, count=COMMAND_BLOCK_SIZE,
                        datatype=DataType.REGISTERS, readonly=True),
                SimData(self.status_base, count=self.status_size, datatype=DataType.REGISTERS),
            ],
            action=self._on_request,
        )
        server: ModbusBaseServer
        if self.serial_port:
            baudrate, bytesize, parity, stopbits = self._line
            server = ModbusSerialServer(
                device, port=self.serial_port, baudrate=baudrate, bytesize=bytesize,
                parity=parity, stopbits=stopbits,
            )
        else:
            server = ModbusTcpServer(device, address=(self.host, self.port))
        try:
            await server.serve_forever(background=True)
        except RuntimeError:
            raise OSError(f"PLC sim cannot listen on {self.where}") from None
        if not self.serial_port:
            self.port = server.transport.sockets[0].getsockname()[1]  # type: ignore[attr-defined]
        self._server = server
        self._heartbeat_task = asyncio.create_task(self._heartbeat(), name="plc-sim-heartbeat")
        log.info("plc_sim_listening", where=self.where)

    async def stop(self) -> None:
        """Close the server and every connection; the registers keep their values."""
        if self._heartbeat_task:
            self._heartbeat_task.cancel()
            await asyncio.gather(self._heartbeat_task, return_exceptions=True)
            self._heartbeat_task = None
        if self._server:
            await self._server.shutdown()
            self._server = None

    # -- what the PLC program sets ---------------------------------------------------------

    def pause_heartbeat(self) -> None:
        self._beating = False

    def resume_heartbeat(self) -> None:
        self._beating = True

    def set_safety(self, estop_ok: bool = True, guard_ok: bool = True,
                   robot_ready: bool = True) -> None:
        self._set(REG_SAFETY, Safety(estop_ok, guard_ok, robot_ready).to_register())

    def set_valve_code(self, code: int) -> None:
        self._set(REG_VALVE_CODE, code & 0xFFFF)

    def set_command_bits(self, bits: int) -> None:
        """Hold exactly these command bits (raw; `command` does the whole handshake)."""
        self._set(REG_COMMAND, int(bits) & 0xFFFF)

    async def command(self, command: Command, timeout: float = 2.0) -> None:
        """The PLC's side of the handshake: set, wait for the ack, drop, wait for the ack drop."""
        self.set_command_bits(self.command_bits | command)
        try:
            await self._until(lambda: bool(self.command_ack & command), timeout,
                              f"ack of {command.name}")
        finally:
            self.set_command_bits(self.command_bits & ~command)
        await self._until(lambda: not self.command_ack & command, timeout,
                          f"ack drop of {command.name}")

    # -- what cellctl wrote ------------------------------------------------------------------

    @property
    def command_bits(self) -> int:
        return self._regs[self.command_base + REG_COMMAND]

    @property
    def command_ack(self) -> int:
        return self._regs[self.status_base + REG_COMMAND_ACK]

    @property
    def pc_heartbeat(self) -> int:
        return self._regs[self.status_base + REG_PC_HEARTBEAT]

    def registers(self, address: int, count: int = 1) -> list[int]:
        """Raw register words as a PLC program would see them."""
        return [self._regs[a] for a in range(address, address + count)]

    def status(self) -> StatusBlock:
        return StatusBlock.from_registers(self.registers(self.status_base, self.status_size))

    async def wait_state(self, state: int, timeout: float) -> None:
        await self._until(lambda: self.status().state == state, timeout, f"state {state}")

    async def show_status(self, say: Callable[[str], object], period: float = 0.05) -> None:
        """Say the status block (`describe`) whenever cellctl changes it, as a PLC's
        display would: state, fault, the status bits by name, cycles."""
        shown = ""
        while True:
            text = describe(self.status())
            if text != shown:
                shown = text
                say(text)
            await asyncio.sleep(period)

    # -- the operator ------------------------------------------------------------------------

    async def operate(self, valve_code: int = 1, pace: float = 1.0, cycles: int = 0,
                      ack_timeout: float = 2.0, step_timeout: float = 30.0) -> int:
        """Play the operator: safety ok, calibrate, start, weld done, reset after a fault.

        Looks at the state every `pace` seconds and gives the command that state waits
        for, then waits for cellctl to reach the next state that waits for the operator
        (so a weld counts once the robot is home). A command not acknowledged within
        `ack_timeout` is dropped and given again later, as a PLC program should. Runs
        `cycles` welds (0: forever) and returns how many were done.
        """
        self.set_safety(True, True, True)
        self.set_valve_code(valve_code)
        done = 0
        while not cycles or done < cycles:
            await asyncio.sleep(pace)
            block = self.status()
            step = OPERATOR_STEP.get(block.state)
            if step is None or block.status & StatusBit.BUSY:
                continue
            log.info("plc_sim_operator", state=State(block.state).name, command=step.name,
                     fault_code=block.fault_code)
            try:
                await self.command(step, ack_timeout)
                await self._wait_next_stop(block.state, step_timeout)
            except TimeoutError as err:
                log.warning("plc_sim_no_progress", error=str(err))
                continue
            if step is Command.WELD_DONE:
                done += 1
                log.info("plc_sim_cycle_done", cycles=done)
        return done

    # -- internals ---------------------------------------------------------------------------

    async def _wait_next_stop(self, left: int, timeout: float) -> None:
        def arrived() -> bool:
            state = self.status().state
            return state != left and state in OPERATOR_STEP

        await self._until(arrived, timeout, f"cellctl going from state {left} to the next stop")

    def _set(self, offset: int, value: int) -> None:
        self._regs[self.command_base + offset] = value

    async def _until(self, done: Callable[[], bool], timeout: float, what: str) -> None:
        try:
            async with asyncio.timeout(timeout):
                while not done():
                    self._written.clear()
                    await self._written.wait()
        except TimeoutError:
            raise TimeoutError(f"PLC sim: {what} not seen within {timeout} s") from None

    async def _heartbeat(self) -> None:
        reg = self.command_base + REG_PLC_HEARTBEAT
        while True:
            await asyncio.sleep(self.heartbeat_period)
            if self._beating:
                self._regs[reg] = (self._regs[reg] + 1) & 0xFFFF

    async def _on_request(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        """pymodbus hook on every request: the sim's own dict is the register truth."""
        self.requests.append((function_code, address, count))
        if function_code not in ALLOWED_FUNCTION_CODES:
            return ExcCodes.ILLEGAL_FUNCTION
        if set_values is None:
            for i in range(count):
                registers[address - start_address + i] = self._regs[address + i]
        else:
            for i, value in enumerate(set_values):
                self._regs[address + i] = int(value)
            self._written.set()
        return None


def describe(block: StatusBlock) -> str:
    """`state Calibrated, fault 0, cycles 2: READY CALIBRATED RECORDING_OK ...`: the bits
    set by name; a link or the recording that is not ok is named with `!`."""
    names = [b.name for b in StatusBit if block.status & b and b.name]
    missing = [f"!{b.name}" for b in (StatusBit.RECORDING_OK, StatusBit.ROBOT_LINK_OK,
                                      StatusBit.MOCAP_LINK_OK) if not block.status & b]
    state, fault = _name(State, block.state), _name(FaultCode, block.fault_code)
    loop = "" if block.loop is None else (
        f"; achieved {block.loop.achieved_mm:.2f} mm / {block.loop.achieved_deg:.3f} deg, "
        f"drift {block.loop.drift_mm:.2f} mm, corrections {block.loop.corrections}")
    return (f"state {state}, fault {block.fault_code} {fault}, cycles {block.cycle_count}: "
            + " ".join([*names, *missing]) + loop)


def _name(enum: type[IntEnum], value: int) -> str:
    try:
        return enum(value).name
    except ValueError:
        return str(value)


# -- `cellctl sim plc` ---------------------------------------------------------------------


def add_cli(parser: argparse.ArgumentParser) -> None:
    """Options of `cellctl sim plc`."""
    parser.add_argument("--config", metavar="FILE",
                        help="cell TOML: take port, unit id, register bases and serial line "
                        "settings from its [plc] section (the options below override it)")
    parser.add_argument("--host", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=argtypes.port,
                        help="TCP port, 0 = any free one (default 5020)")
    parser.add_argument("--unit-id", type=argtypes.unit_id, help="Modbus unit id (default 1)")
    parser.add_argument("--serial-port", metavar="DEVICE",
                        help="serve Modbus RTU instead of TCP on this serial device (the far "
                        "end of cellctl's plc.serial_port)")
    parser.add_argument("--valve-code", type=argtypes.register_value, default=1,
                        help="valve code the operator puts in register 2 (default 1)")
    parser.add_argument("--pace", type=argtypes.non_negative, default=1.0,
                        help="seconds the operator takes between steps (default 1)")
    parser.add_argument("--cycles", type=argtypes.non_negative_int, default=0,
                        help="welds to do, then stop; 0 = forever (default 0)")
    parser.add_argument("--quiet", action="store_true",
                        help="do not print the status block when cellctl changes it")
    parser.add_argument("--no-operator", action="store_true",
                        help="only serve the registers and the heartbeat; no operator script")


def _sim_from_args(args: argparse.Namespace) -> PlcSim:
    # the layout warnings are check-config's and the controller's to log, once
    cell = load_config(args.config) if args.config else None
    cfg = cell.plc if cell is not None else PlcConfig(port=5020)
    return PlcSim(
        closed_loop=cell is not None and cell.closed_loop,
        host=args.host or "127.0.0.1",
        port=cfg.port if args.port is None else args.port,
        unit_id=cfg.unit_id if args.unit_id is None else args.unit_id,
        serial_port=args.serial_port,
        baudrate=cfg.baudrate,
        bytesize=cfg.bytesize,
        parity=cfg.parity,
        stopbits=cfg.stopbits,
        command_base=cfg.command_base,
        status_base=cfg.status_base,
    )


async def _serve(sim: PlcSim, args: argparse.Namespace) -> int:
    await sim.start()
    print(f"PLC sim on {sim.where}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    tasks: list[asyncio.Task[Any]] = [asyncio.create_task(stop.wait())]
    if not args.quiet:
        tasks.append(asyncio.create_task(sim.show_status(lambda text: print(text, flush=True))))
    if not args.no_operator:
        tasks.append(asyncio.create_task(sim.operate(args.valve_code, args.pace, args.cycles)))
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        await sim.stop()
    return 0


def run_cli(args: argparse.Namespace) -> int:
    """Serve until Ctrl-C / SIGTERM (or until the operator has done --cycles welds)."""
    try:
        sim = _sim_from_args(args)
        return asyncio.run(_serve(sim, args))
    except ConfigError as err:
        print(f"cellctl sim plc: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"cellctl sim plc: cannot serve: {err.strerror or err}", file=sys.stderr)
        return 1
