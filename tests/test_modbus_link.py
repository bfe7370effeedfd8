"""The PLC poll's Modbus transactions: frames checked against pymodbus's own, answers from
real peers on loopback TCP (scripted bytes) and over a socat pty pair (pymodbus's RTU server).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator

import pytest
from pymodbus.framer import FramerRTU, FramerSocket
from pymodbus.pdu import DecodePDU, ExceptionResponse
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersRequest,
    ReadHoldingRegistersResponse,
    WriteMultipleRegistersRequest,
    WriteMultipleRegistersResponse,
)

from cellctl.config import PlcConfig
from cellctl.io.modbus_link import ModbusLink, ModbusLinkError, open_link
from cellctl.sim.plc import PlcSim

TIMEOUT = 0.15
#: what a peer does with one request: (pause before, bytes) pieces to send back, or None to
#: close the connection
Answer = list[tuple[float, bytes]]
Responder = Callable[[bytes], Answer | None]


@contextlib.contextmanager
def peer(respond: Responder) -> Iterator[tuple[int, list[bytes]]]:
    """A TCP peer on loopback in a thread: every request it gets is answered by `respond`."""
    server = socket.create_server(("127.0.0.1", 0))
    requests: list[bytes] = []
    conns: list[socket.socket] = []

    def serve() -> None:
        with contextlib.suppress(OSError):
            conn, _ = server.accept()
            conns.append(conn)
            with conn:
                while data := conn.recv(512):
                    requests.append(data)
                    pieces = respond(data)
                    if pieces is None:
                        return
                    for pause, piece in pieces:
                        time.sleep(pause)
                        conn.sendall(piece)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield server.getsockname()[1], requests
    finally:
        server.close()
        for conn in conns:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
        thread.join(2)


def link_to(port: int, unit_id: int = 1) -> ModbusLink:
    cfg = PlcConfig(port=port, unit_id=unit_id, request_timeout=TIMEOUT)
    return open_link(cfg, f"test peer :{port}")


def pymodbus_answer(request: bytes, answer_for: Callable[[int], object]) -> Answer:
    """Decode `request` with pymodbus's server-side framer; answer with its PDU, framed."""
    _, req = FramerSocket(DecodePDU(is_server=True)).handleFrame(request, 0, 0)
    assert req is not None, f"pymodbus cannot read our request {request.hex()}"
    pdu = answer_for(req.function_code)
    pdu.transaction_id, pdu.dev_id = req.transaction_id, req.dev_id  # type: ignore[attr-defined]
    return [(0.0, FramerSocket(DecodePDU(is_server=False)).buildFrame(pdu))]  # type: ignore[arg-type]


# --- frames: ours are pymodbus's ----------------------------------------------------------


def test_tcp_requests_are_the_frames_pymodbus_builds() -> None:
    def answer(request: bytes) -> Answer:
        return pymodbus_answer(request, lambda fc: ReadHoldingRegistersResponse(
            registers=[1, 0xFFFF, 3, 4]) if fc == 3 else WriteMultipleRegistersResponse(
            address=103, count=2))

    with peer(answer) as (port, requests):
        link = link_to(port, unit_id=7)
        assert link.read_holding_registers(0, 4) == [1, 0xFFFF, 3, 4]
        link.write_registers(103, [5, 65535])
        link.close()
    framer = FramerSocket(DecodePDU(is_server=False))
    expected = []
    for tid, pdu in enumerate([ReadHoldingRegistersRequest(address=0, count=4),
                               WriteMultipleRegistersRequest(address=103, registers=[5, 65535])],
                              start=1):
        pdu.transaction_id, pdu.dev_id = tid, 7
        expected.append(framer.buildFrame(pdu))
    assert requests == expected


def test_rtu_frames_are_the_frames_pymodbus_builds() -> None:
    from cellctl.io.modbus_link import _RtuFraming

    framing = _RtuFraming()
    pdu = WriteMultipleRegistersRequest(address=100, registers=[1, 2, 3], dev_id=9)
    ours = framing.wrap(0, 9, struct.pack(">BHHB3H", 16, 100, 3, 6, 1, 2, 3))
    assert ours == FramerRTU(DecodePDU(is_server=False)).buildFrame(pdu)
    answer = FramerRTU(DecodePDU(is_server=True)).buildFrame(
        ReadHoldingRegistersResponse(registers=[10, 20], dev_id=9))
    assert framing.length(answer[:3]) == len(answer)
    assert framing.unwrap(answer, 0, 9) == bytes.fromhex("0304000a0014")
    with pytest.raises(ValueError, match="CRC"):
        framing.unwrap(answer[:-1] + bytes([answer[-1] ^ 1]), 0, 9)
    with pytest.raises(ValueError, match="unit id 9, expected 8"):
        framing.unwrap(answer, 0, 8)
    refused = FramerRTU(DecodePDU(is_server=True)).buildFrame(
        ExceptionResponse(3, exception_code=2, device_id=9))
    assert framing.length(refused[:3]) == len(refused) == 5


def test_transaction_ids_wrap_around_and_never_are_zero() -> None:
    seen: list[int] = []

    def answer(request: bytes) -> Answer:
        seen.append(int.from_bytes(request[:2], "big"))
        return pymodbus_answer(request, lambda _: WriteMultipleRegistersResponse(
            address=103, count=1))

    with peer(answer) as (port, _):
        link = link_to(port)
        link._tid = 0xFFFE
        for _ in range(3):
            link.write_registers(103, [1])
        link.close()
    assert seen == [0xFFFF, 1, 2]


# --- answers that are not the answer ------------------------------------------------------


def _mbap(tid: int, pdu: bytes, unit: int = 1, protocol: int = 0) -> bytes:
    return struct.pack(">HHHB", tid, protocol, len(pdu) + 1, unit) + pdu


#: the PDU of a good answer to "read registers 0..3": byte count 8, then 1, 2, 3, 4
READ_OK = bytes.fromhex("0308" "0001000200030004")


@pytest.mark.parametrize(("reply", "reason"), [
    (lambda tid: [(0.0, _mbap(tid + 1, READ_OK))], "transaction id 2, expected 1"),
    (lambda tid: [(0.0, _mbap(tid, READ_OK, unit=2))], "unit id 2, expected 1"),
    (lambda tid: [(0.0, _mbap(tid, READ_OK, protocol=5))], "protocol id 5, expected 0"),
    (lambda tid: [(0.0, _mbap(tid, bytes.fromhex("1000000004")))],
     "function code 16, expected 3"),
    (lambda tid: [(0.0, _mbap(tid, bytes.fromhex("0306" "000100020003")))],
     "PLC answered 3 registers, expected 4"),
    (lambda tid: [(0.0, _mbap(tid, bytes.fromhex("0309" "0001000200030004")))],
     "byte count 9 in an answer of 10 bytes"),
    (lambda tid: [(0.0, _mbap(tid, READ_OK) + b"\x00")], "1 bytes after the answer"),
    (lambda tid: [(0.0, _mbap(tid, bytes.fromhex("8302")))],
     "PLC refused the read of registers 0..3: Modbus exception 2"),
    (lambda tid: [(0.0, b"\xde\xad\xbe\xef garbage \r\n")], "MBAP length field 8295"),
    (lambda tid: [], f"no valid answer within {TIMEOUT} s"),
    (lambda tid: [(0.0, _mbap(tid, READ_OK)[:9])], f"no valid answer within {TIMEOUT} s"),
    (lambda tid: None, "the PLC closed the connection"),
])
def test_a_wrong_answer_is_an_error_that_says_what_was_wrong(
        reply: Callable[[int], Answer | None], reason: str) -> None:
    def answer(request: bytes) -> Answer | None:
        return reply(int.from_bytes(request[:2], "big"))

    with peer(answer) as (port, _):
        link = link_to(port)
        started = time.monotonic()
        with pytest.raises(ModbusLinkError) as err:
            link.read_holding_registers(0, 4)
        took = time.monotonic() - started
        link.close()
    assert reason in str(err.value)
    assert "registers 0..3" in str(err.value) or "PLC answered" in str(err.value)
    assert took < TIMEOUT + 0.5, "a request is bounded by its timeout"


def test_a_write_answer_must_echo_address_and_count() -> None:
    def answer(request: bytes) -> Answer:
        return [(0.0, _mbap(int.from_bytes(request[:2], "big"), bytes.fromhex("1000680001")))]

    with peer(answer) as (port, _):
        link = link_to(port)
        with pytest.raises(ModbusLinkError, match="echo 00680001, expected 00670001"):
            link.write_registers(103, [7])
        link.close()


def test_an_answer_in_two_pieces_is_one_answer_and_the_deadline_still_holds() -> None:
    def in_pieces(first: float, rest: float) -> Responder:
        def answer(request: bytes) -> Answer:
            frame = _mbap(int.from_bytes(request[:2], "big"), READ_OK)
            return [(first, frame[:5]), (rest, frame[5:])]
        return answer

    with peer(in_pieces(0.0, 0.05)) as (port, _):
        link = link_to(port)
        assert link.read_holding_registers(0, 4) == [1, 2, 3, 4]
        assert link.read_holding_registers(0, 4) == [1, 2, 3, 4]  # timeout restored
        link.close()
    # the head comes late, the rest too late: the second read waits only what is left of
    # the request's 0.6 s, not another 0.6 s (that would end at 1.0 s)
    with peer(in_pieces(0.4, 2.0)) as (port, _):
        link = open_link(PlcConfig(port=port, request_timeout=0.6), "slow peer")
        started = time.monotonic()
        with pytest.raises(ModbusLinkError, match=r"no valid answer within 0\.6 s"):
            link.read_holding_registers(0, 4)
        assert time.monotonic() - started < 0.85
        link.close()


def test_a_refused_connect_is_an_os_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here
    with pytest.raises(OSError):
        link_to(port)


def test_requests_out_of_the_function_codes_range_are_refused_before_the_wire() -> None:
    with peer(lambda _: []) as (port, requests):
        link = link_to(port)
        with pytest.raises(ValueError, match=r"1\.\.125"):
            link.read_holding_registers(0, 126)
        with pytest.raises(ValueError, match=r"1\.\.123"):
            link.write_registers(0, [])
        link.close()
    assert requests == []


# --- RTU over a pty pair, against pymodbus's serial server ----------------------------------


async def test_rtu_link_reads_and_writes_the_pymodbus_server(pty_pair: tuple[str, str]) -> None:
    import asyncio

    client_end, plc_end = pty_pair
    sim = PlcSim(serial_port=plc_end, parity="N", heartbeat_period=10.0)
    sim.set_valve_code(42)
    await sim.start()
    try:
        cfg = PlcConfig(transport="rtu", serial_port=client_end, parity="N",
                        request_timeout=0.5)
        link = await asyncio.to_thread(open_link, cfg, "pty")
        try:
            regs = await asyncio.to_thread(link.read_holding_registers, 0, 4)
            assert regs[2] == 42
            await asyncio.to_thread(link.write_registers, 100, [1, 2, 3])
            assert sim.registers(100, 3) == [1, 2, 3]
            with pytest.raises(ModbusLinkError, match="Modbus exception 2"):
                await asyncio.to_thread(link.read_holding_registers, 50, 4)
        finally:
            link.close()
    finally:
        await sim.stop()


@contextlib.contextmanager
def rtu_responder(path: str,
                  answers: Callable[[bytes], bytes]) -> Iterator[list[tuple[str, float]]]:
    """The PLC end of a pty pair, raw: reads each request whole, answers `answers(request)`;
    notes when each request began to arrive (when read: never before it came) and when each
    answer was about to be written (never after the client could read it)."""
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    log: list[tuple[str, float]] = []
    stop = threading.Event()

    def serve() -> None:
        buffer = b""
        while not stop.is_set():
            ready, _, _ = select.select([fd], [], [], 0.05)
            if not ready:
                continue
            chunk = os.read(fd, 256)
            if not buffer:
                log.append(("request", time.monotonic()))
            buffer += chunk
            size = 8 if buffer[1:2] == b"\x03" else 9 + buffer[6] if len(buffer) > 6 else 99
            if len(buffer) >= size:
                answer = answers(buffer[:size])
                # noted before the write: the client cannot have the answer earlier, so a
                # thread held up after the write (a loaded machine) cannot shrink a gap
                log.append(("answer", time.monotonic()))
                os.write(fd, answer)
                buffer = b""

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield log
    finally:
        stop.set()
        thread.join(2)
        os.close(fd)


def _rtu(pdu: object) -> bytes:
    return FramerRTU(DecodePDU(is_server=True)).buildFrame(pdu)  # type: ignore[arg-type]


def _rtu_answer(request: bytes) -> bytes:
    if request[1] == 3:
        return _rtu(ReadHoldingRegistersResponse(registers=[1, 2, 3, 4], dev_id=1))
    return _rtu(WriteMultipleRegistersResponse(address=103, count=1, dev_id=1))


def rtu_link(path: str) -> ModbusLink:
    cfg = PlcConfig(transport="rtu", serial_port=path, parity="N", request_timeout=0.3)
    return open_link(cfg, "pty")


def test_rtu_keeps_the_line_silent_for_3_5_characters_between_frames(
        pty_pair: tuple[str, str]) -> None:
    client_end, plc_end = pty_pair
    with rtu_responder(plc_end, _rtu_answer) as log:
        link = rtu_link(client_end)
        for _ in range(5):
            assert link.read_holding_registers(0, 4) == [1, 2, 3, 4]
            link.write_registers(103, [1])
        link.close()
    silence = 3.5 * 10 / 19200  # 8N1: 10 bits a character; 1.82 ms
    gaps = [b - a for (what, a), (_, b) in itertools.pairwise(log) if what == "answer"]
    assert len(gaps) == 9 and min(gaps) >= 0.9 * silence, gaps


@pytest.mark.parametrize(("answer", "reason"), [
    (lambda req: _rtu_answer(req)[:-1] + bytes([_rtu_answer(req)[-1] ^ 0xFF]), "CRC mismatch"),
    (lambda req: _rtu(ReadHoldingRegistersResponse(registers=[1, 2, 3, 4], dev_id=2)),
     "unit id 2, expected 1"),
    (lambda req: _rtu(ExceptionResponse(3, exception_code=4, device_id=1)),
     "PLC refused the read of registers 0..3: Modbus exception 4"),
    (lambda req: b"", "no valid answer within 0.3 s"),
])
def test_rtu_answers_that_are_not_the_answer(pty_pair: tuple[str, str],
                                             answer: Callable[[bytes], bytes],
                                             reason: str) -> None:
    client_end, plc_end = pty_pair
    with rtu_responder(plc_end, answer):
        link = rtu_link(client_end)
        with pytest.raises(ModbusLinkError) as err:
            link.read_holding_registers(0, 4)
        link.close()
    assert reason in str(err.value)
