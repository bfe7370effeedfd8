"""Blocking Modbus client transactions, FC3 and FC16 only, over TCP or RTU, for the PLC poll.

The wire contract uses exactly two function codes (docs/contracts.md section 1), so this module
frames exactly those two: Modbus Application Protocol v1.1b3 sections 6.3 and 6.12, the
MBAP header of Modbus Messaging on TCP/IP v1.0b section 3.1.3, and the RTU frame of Modbus
over Serial Line v1.02 section 2.5.1 (CRC from pymodbus). One request, one answer, one
deadline; an answer that is not exactly the one asked for is an error that names what was
wrong, and the caller then drops the link. pymodbus stays the reference: the simulator PLC
is a pymodbus server and the tests check these frames against pymodbus's own.

Why not pymodbus's client: the PLC is polled 50 times a second all shift, and on a small
cell PC its asyncio client (three event-loop turns per transaction) or even its framers
cost more CPU than the whole rest of the idle controller. docs/plc.md has the figures
(`python bench/cycle.py`).
"""

from __future__ import annotations

import contextlib
import ipaddress
import socket
import struct
import termios
import threading
import time
from collections.abc import Sequence
from typing import Any, Protocol

import serial
from pymodbus.framer import FramerRTU

from cellctl.config import PlcConfig

READ_HOLDING_REGISTERS = 3
WRITE_MULTIPLE_REGISTERS = 16
#: FC3 reads at most 125 registers, FC16 writes at most 123 (Application Protocol 6.3, 6.12)
MAX_READ = 125
MAX_WRITE = 123
#: bytes asked of the transport per read: more than the longest answer (5 + 2 * 125 + 2)
RECV_SIZE = 512
#: Modbus over serial line 2.5.1.1: above 19200 baud the silence between frames is fixed
MIN_SILENCE = 0.00175
#: a first read may start this late after the send (s) and still wait the full timeout
REQUEST_SLACK = 0.02
_MBAP = struct.Struct(">HHHB")  # transaction id, protocol id (0), length, unit id


class ModbusLinkError(Exception):
    """The request failed, or its answer was no valid Modbus answer in time; drop the link."""


class _Wire(Protocol):
    def send(self, data: bytes) -> None: ...
    def receive(self, deadline: float) -> bytes: ...
    def close(self) -> None: ...


class _Framing(Protocol):
    def wrap(self, tid: int, unit: int, pdu: bytes) -> bytes: ...
    def length(self, head: bytes) -> int:
        """Length of the whole answer frame, or 0 while `head` is too short to tell."""
        ...
    def unwrap(self, frame: bytes, tid: int, unit: int) -> bytes:
        """The answer's PDU; ValueError saying why the frame is not the answer."""
        ...


class ModbusLink:
    """One Modbus client connection; `where` names it in every error."""

    def __init__(self, wire: _Wire, framing: _Framing, unit_id: int, where: str,
                 timeout: float) -> None:
        self._wire = wire
        self._framing = framing
        self._unit_id = unit_id
        self._where = where
        self._timeout = timeout
        self._tid = 0

    def read_holding_registers(self, address: int, count: int) -> list[int]:
        if not 1 <= count <= MAX_READ:
            raise ValueError(f"FC3 reads 1..{MAX_READ} registers, not {count}")
        what = f"read of registers {address}..{address + count - 1}"
        pdu = struct.pack(">BHH", READ_HOLDING_REGISTERS, address, count)
        answer = self._exchange(pdu, what)
        size = answer[1] if len(answer) > 1 else -1
        if size != len(answer) - 2 or size % 2:
            raise ModbusLinkError(f"{what} failed: no valid answer from {self._where} "
                                  f"(byte count {size} in an answer of {len(answer)} bytes)")
        if size != 2 * count:
            raise ModbusLinkError(f"{what} failed: PLC answered {size // 2} registers, "
                                  f"expected {count}")
        return list(struct.unpack_from(f">{count}H", answer, 2))

    def write_registers(self, address: int, values: Sequence[int]) -> None:
        count = len(values)
        if not 1 <= count <= MAX_WRITE:
            raise ValueError(f"FC16 writes 1..{MAX_WRITE} registers, not {count}")
        what = f"write of {count} registers at {address}"
        pdu = struct.pack(f">BHHB{count}H", WRITE_MULTIPLE_REGISTERS, address, count,
                          2 * count, *values)
        answer = self._exchange(pdu, what)
        if answer[1:] != pdu[1:5]:  # the answer echoes address and count
            raise ModbusLinkError(f"{what} failed: no valid answer from {self._where} "
                                  f"(echo {answer[1:].hex()}, expected {pdu[1:5].hex()})")

    def close(self) -> None:
        self._wire.close()

    def _exchange(self, pdu: bytes, what: str) -> bytes:
        self._tid = self._tid % 0xFFFF + 1
        deadline = time.monotonic() + self._timeout
        try:
            self._wire.send(self._framing.wrap(self._tid, self._unit_id, pdu))
            frame = b""
            while True:
                frame += self._wire.receive(deadline)
                length = self._framing.length(frame)
                if length and len(frame) >= length:
                    break
            if len(frame) > length:
                raise ValueError(f"{len(frame) - length} bytes after the answer")
            answer = self._framing.unwrap(frame, self._tid, self._unit_id)
        except TimeoutError:
            raise ModbusLinkError(
                f"{what} failed: no valid answer within {self._timeout} s from {self._where}"
            ) from None
        except ValueError as err:
            raise ModbusLinkError(
                f"{what} failed: no valid answer from {self._where} ({err})") from None
        except OSError as err:  # serial.SerialException is an OSError too
            raise ModbusLinkError(f"{what} failed: {err or type(err).__name__}") from None
        function = answer[0]
        if function == pdu[0] | 0x80 and len(answer) == 2:
            raise ModbusLinkError(f"PLC refused the {what}: Modbus exception {answer[1]}")
        if function != pdu[0]:
            raise ModbusLinkError(f"{what} failed: no valid answer from {self._where} "
                                  f"(function code {function}, expected {pdu[0]})")
        return answer


class _TcpFraming:
    """The MBAP header: an answer must carry our transaction and unit id."""

    def wrap(self, tid: int, unit: int, pdu: bytes) -> bytes:
        return _MBAP.pack(tid, 0, len(pdu) + 1, unit) + pdu

    def length(self, head: bytes) -> int:
        if len(head) < 6:
            return 0
        size = 6 + int.from_bytes(head[4:6], "big")
        if not 8 < size <= 6 + 1 + 253:  # unit id + a PDU of 2..253 bytes
            raise ValueError(f"MBAP length field {size - 6}")
        return size

    def unwrap(self, frame: bytes, tid: int, unit: int) -> bytes:
        got_tid, protocol, _, got_unit = _MBAP.unpack_from(frame)
        if protocol != 0:
            raise ValueError(f"protocol id {protocol}, expected 0")
        if got_tid != tid:
            raise ValueError(f"transaction id {got_tid}, expected {tid}")
        if got_unit != unit:
            raise ValueError(f"unit id {got_unit}, expected {unit}")
        return frame[7:]


class _RtuFraming:
    """Unit id, PDU, CRC-16 (low byte first); the answer's length follows from its PDU."""

    def wrap(self, tid: int, unit: int, pdu: bytes) -> bytes:
        frame = bytes((unit,)) + pdu
        return frame + FramerRTU.compute_CRC(frame).to_bytes(2, "big")

    def length(self, head: bytes) -> int:
        if len(head) < 3:
            return 0
        function = head[1]
        if function & 0x80:
            return 5  # unit, function, exception code, CRC
        if function == READ_HOLDING_REGISTERS:
            return 5 + head[2]  # unit, function, byte count, data, CRC
        if function == WRITE_MULTIPLE_REGISTERS:
            return 8  # unit, function, address, count, CRC
        raise ValueError(f"function code {function}")

    def unwrap(self, frame: bytes, tid: int, unit: int) -> bytes:
        if not FramerRTU.check_CRC(frame[:-2], int.from_bytes(frame[-2:], "big")):
            raise ValueError("CRC mismatch")
        if frame[0] != unit:
            raise ValueError(f"unit id {frame[0]}, expected {unit}")
        return frame[1:-2]


class _TcpWire:
    """A blocking socket whose receive timeout is the kernel's (SO_RCVTIMEO): one recv() per
    wait and no poll() before it, as a 50 Hz poll wants."""

    def __init__(self, host: str, port: int, timeout: float) -> None:
        self._sock = _connect(host, port, timeout)
        try:
            self._sock.settimeout(None)  # blocking; the kernel options below bound each call
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            _set_timeout(self._sock, socket.SO_SNDTIMEO, timeout)
            self._timeout = timeout
            self._set_recv_timeout(timeout)
        except BaseException:
            self._sock.close()
            raise

    def send(self, data: bytes) -> None:
        try:
            self._sock.sendall(data)
        except BlockingIOError:  # the send timeout ran out
            raise TimeoutError from None

    def receive(self, deadline: float) -> bytes:
        # the first read of an answer waits the whole request timeout (set once, at connect);
        # only a second read of the same answer, which is rare, needs the option changed
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError
        shortened = left < self._timeout - REQUEST_SLACK
        if shortened:
            self._set_recv_timeout(left)
        try:
            data = self._sock.recv(RECV_SIZE)
        except BlockingIOError:  # the receive timeout ran out
            raise TimeoutError from None
        finally:
            if shortened:
                self._set_recv_timeout(self._timeout)
        if not data:
            raise ConnectionError("the PLC closed the connection")
        return data

    def close(self) -> None:
        self._sock.close()

    def _set_recv_timeout(self, seconds: float) -> None:
        _set_timeout(self._sock, socket.SO_RCVTIMEO, seconds)


def _set_timeout(sock: socket.socket, option: int, seconds: float) -> None:
    """Set a struct timeval option; never zero, which the kernel reads as "wait for ever".
    Two longs, or two 64-bit fields where a 32-bit C library has a 64-bit time_t."""
    micros = max(1, round(seconds * 1e6))
    whole, part = divmod(micros, 1_000_000)
    try:
        sock.setsockopt(socket.SOL_SOCKET, option, struct.pack("ll", whole, part))
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, option, struct.pack("qq", whole, part))


def _connect(host: str, port: int, timeout: float) -> socket.socket:
    """A connected socket within `timeout` in all: the name lookup and the attempts at each
    address it gives, in its order (as socket.create_connection, but bounded in all)."""
    deadline = time.monotonic() + timeout
    error: OSError = ConnectionError(f"no address for {host!r}")
    for family, address in _addresses(host, port, timeout):
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"no connection to {host!r} within {timeout} s")
        sock = None
        try:
            sock = socket.socket(family, socket.SOCK_STREAM)
            sock.settimeout(left)
            sock.connect(address)
            return sock
        except OSError as err:  # refused, unreachable, or a family this host lacks
            if sock is not None:
                sock.close()
            error = err
    raise error


Addresses = list[tuple[int, tuple[Any, ...]]]


class _Lookup:
    """A name lookup in a thread of its own: getaddrinfo has no timeout, and a dead DNS
    server must not hold the poll. One per host at a time; a late answer is kept for the
    next connect."""

    def __init__(self, host: str, port: int) -> None:
        self.answer: Addresses | OSError | None = None
        self.thread = threading.Thread(target=self._run, args=(host, port), daemon=True,
                                       name="plc-name-lookup")
        self.thread.start()

    def _run(self, host: str, port: int) -> None:
        try:
            found = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
            self.answer = [(family, address) for family, _, _, _, address in found]
        except OSError as err:
            self.answer = err


_lookups: dict[tuple[str, int], _Lookup] = {}
_lookups_lock = threading.Lock()


def _addresses(host: str, port: int, timeout: float) -> Addresses:
    with contextlib.suppress(ValueError):
        ipaddress.ip_address(host)  # a literal (a scope id too): numeric, never DNS
        found = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                   flags=socket.AI_NUMERICHOST)
        return [(family, address) for family, _, _, _, address in found]
    with _lookups_lock:
        lookup = _lookups.get((host, port))
        if lookup is None:
            lookup = _lookups[(host, port)] = _Lookup(host, port)
    lookup.thread.join(timeout)
    answer = lookup.answer
    if answer is None:
        raise TimeoutError(f"no answer to the name lookup of {host!r} within {timeout} s")
    with _lookups_lock:
        _lookups.pop((host, port), None)  # taken: the next connect looks up afresh
    if isinstance(answer, OSError):
        raise answer
    return answer


class _SerialWire:
    """A serial port; before each request the line stays silent for 3.5 characters, so the
    PLC sees the end of the previous frame (Modbus over serial line 2.5.1.1)."""

    def __init__(self, cfg: PlcConfig) -> None:
        self._port = serial.Serial(
            cfg.serial_port, baudrate=cfg.baudrate, bytesize=cfg.bytesize,
            parity=cfg.parity, stopbits=cfg.stopbits, timeout=cfg.request_timeout,
            write_timeout=cfg.request_timeout,
        )
        bits_per_char = 1 + cfg.bytesize + (cfg.parity != "N") + cfg.stopbits
        self._silence = max(MIN_SILENCE, 3.5 * bits_per_char / cfg.baudrate)
        self._last_byte = 0.0

    def send(self, data: bytes) -> None:
        wait = self._last_byte + self._silence - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        try:
            self._port.reset_input_buffer()  # what came after the last answer is no answer
            self._port.write(data)  # no flush(): tcdrain has no timeout
        except serial.SerialTimeoutException:
            raise TimeoutError from None
        except termios.error as err:  # pyserial lets these through; they are I/O errors
            raise OSError(*err.args) from None
        self._last_byte = time.monotonic()

    def receive(self, deadline: float) -> bytes:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError
        try:
            self._port.timeout = left
            data = self._port.read(max(1, self._port.in_waiting))
        except termios.error as err:
            raise OSError(*err.args) from None
        if not data:
            raise TimeoutError
        self._last_byte = time.monotonic()
        return bytes(data)

    def close(self) -> None:
        self._port.close()


def open_link(cfg: PlcConfig, where: str) -> ModbusLink:
    """Connect as `cfg` says; OSError when that fails."""
    wire: _Wire
    framing: _Framing
    if cfg.transport == "tcp":
        wire, framing = _TcpWire(cfg.host, cfg.port, cfg.request_timeout), _TcpFraming()
    else:
        wire, framing = _SerialWire(cfg), _RtuFraming()
    return ModbusLink(wire, framing, cfg.unit_id, where, cfg.request_timeout)
