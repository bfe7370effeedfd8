"""Robot driver against the robot simulator, over real loopback sockets and ptys."""

from __future__ import annotations

import asyncio
import math
import os
import socket
import time
import tty
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import numpy as np
import pytest
import structlog
from pydantic import ValidationError

from cellctl.config import RobotConfig
from cellctl.faults import CellFault, FaultCode
from cellctl.io.backoff import Backoff
from cellctl.io.lines import LineLink, TcpLineLink, open_fd
from cellctl.io.robot import (
    RobotClient,
    RobotError,
    RobotLost,
    RobotStopped,
    RobotTimeout,
    format_number,
)
from cellctl.sim.robot import RobotSim
from cellctl.transform import Oat, Transform

#: short timeouts so that failures show up in tenths of a second
FAST: dict[str, Any] = {"ack_timeout": 0.3, "ping_interval": 0.1, "motion_margin": 0.5}
ZERO = Oat(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class Recorder:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []
        self.faults: list[CellFault] = []

    def line(self, direction: str, line: str) -> None:
        self.lines.append((direction, line))

    def fault(self, fault: CellFault) -> None:
        self.faults.append(fault)


async def wait_until(pred: Callable[[], bool], timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)


@pytest.fixture
async def sim() -> AsyncIterator[RobotSim]:
    s = RobotSim(speed_scale=20.0)
    await s.start()
    yield s
    await s.stop()


ClientFactory = Callable[..., Awaitable[tuple[RobotClient, Recorder]]]


@pytest.fixture
async def make_client(sim: RobotSim) -> AsyncIterator[ClientFactory]:
    clients: list[RobotClient] = []

    async def make(**overrides: Any) -> tuple[RobotClient, Recorder]:
        rec = Recorder()
        cfg = RobotConfig(**{"host": "127.0.0.1", "port": sim.port, **FAST, **overrides})
        client = RobotClient(cfg, on_line=rec.line, on_fault=rec.fault)
        await client.connect()
        clients.append(client)
        return client, rec

    yield make
    for c in clients:
        await c.close()


def sent_lines(sim: RobotSim, verb: str) -> list[str]:
    return [line for _, line in sim.received if line.startswith(verb + " ")]


def assert_oat_close(a: Oat, b: Oat, tol: float = 2e-3) -> None:
    assert np.allclose(a, b, atol=tol), (a, b)


# ------------------------------------------------------------------ motion


async def test_move_reaches_target_and_writes_the_contract_line(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    client, rec = await make_client()
    target = Oat(10.0, -20.5, 3.25, 5.0, 10.0, -15.0)
    motion = client.move(target, speed=200.0)
    await asyncio.wait_for(motion.ack, 1.0)
    await asyncio.wait_for(motion.done, 2.0)
    expected = f"MOVE {motion.seq} 10.000 -20.500 3.250 5.000 10.000 -15.000 200.000"
    assert sent_lines(sim, "MOVE") == [expected]
    assert ("tx", expected) in rec.lines
    assert ("rx", f"DONE {motion.seq}") in rec.lines
    assert sim.pose.distance_to(Transform.from_oat(*target))[0] < 1e-6
    assert not sim.moving


async def test_home_and_where_track_the_pose(sim: RobotSim, make_client: ClientFactory) -> None:
    client, _ = await make_client()
    target = Oat(30.0, 40.0, 0.0, 20.0, 15.0, -30.0)
    await client.move(target).done
    assert_oat_close(await client.where(), target)
    home = client.home()
    # HOME's limit is measured from the last known pose (50 mm away)
    cfg = client.cfg
    assert home.time_limit == pytest.approx(50.0 / cfg.home_speed * cfg.motion_factor + 0.5)
    await asyncio.wait_for(home.done, 2.0)
    assert sent_lines(sim, "HOME") == [f"HOME {home.seq}"]
    assert_oat_close(await client.where(), ZERO)
    assert sim.pose.distance_to(Transform.identity()) == pytest.approx((0.0, 0.0), abs=1e-6)


async def test_err_reply_raises_robot_error_with_code_and_text(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    client, rec = await make_client()
    sim.inject("err", code=42, text="J5 limit reached")
    motion = client.move(Oat(5.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    await motion.ack
    with pytest.raises(RobotError) as info:
        await motion.done
    assert info.value.code is FaultCode.ROBOT_ERROR
    assert (info.value.robot_code, info.value.text) == (42, "J5 limit reached")
    # an ERR instead of ACK fails both futures
    sim.inject("err", code=7, text="unreachable", ack=False)
    refused = client.move(Oat(5.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(RobotError):
        await refused.ack
    with pytest.raises(RobotError):
        await refused.done
    # the link is fine and the next motion runs
    assert client.connected and rec.faults == []
    await asyncio.wait_for(client.move(Oat(1.0, 0.0, 0.0, 0.0, 0.0, 0.0)).done, 2.0)


async def test_missing_done_times_out_at_the_computed_limit(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    client, rec = await make_client(motion_factor=1.0, motion_margin=0.3, speed=100.0)
    sim.inject("hang")
    t0 = time.monotonic()
    motion = client.move(Oat(20.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert motion.time_limit == pytest.approx(20.0 / 100.0 * 1.0 + 0.3)
    await motion.ack
    with pytest.raises(RobotTimeout) as info:
        await motion.done
    elapsed = time.monotonic() - t0
    assert info.value.code is FaultCode.ROBOT_TIMEOUT
    assert motion.time_limit - 0.01 <= elapsed < motion.time_limit + 2.0
    # a timeout is a motion fault, not a link fault: pings still answered
    assert client.connected and rec.faults == []


async def test_stop_goes_out_while_a_move_is_pending(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    client, rec = await make_client()
    # 100 mm at 5 mm/s, 20x faster: 1 s of motion
    motion = client.move(Oat(100.0, 0.0, 0.0, 0.0, 0.0, 0.0), speed=5.0)
    await motion.ack
    await asyncio.sleep(0.3)
    stopped = client.stop()
    # written before stop() returned: no queue, no await in between
    assert rec.lines[-1][0] == "tx" and rec.lines[-1][1].startswith("STOP ")
    await asyncio.wait_for(stopped, 1.0)
    with pytest.raises(RobotStopped):
        await motion.done
    await asyncio.sleep(0.05)
    stop_t = next(t for t, line in sim.received if line.startswith("STOP "))
    move_t = next(t for t, line in sim.received if line.startswith("MOVE "))
    assert move_t < stop_t
    assert f"DONE {motion.seq}" not in [line for _, line in sim.sent]
    x = float(sim.pose.translation[0])
    assert 5.0 < x < 95.0, x  # held where it got
    assert not sim.moving
    # the robot is somewhere on [0, 100] mm: HOME's limit covers the far end ...
    cfg = client.cfg
    home = client.home()
    assert home.time_limit == pytest.approx(100.0 / cfg.home_speed * cfg.motion_factor + 0.5)
    await asyncio.wait_for(client.stop(), 1.0)  # (a STOP also discards a HOME)
    with pytest.raises(RobotStopped):
        await home.done
    # ... until WHERE tells where it is
    pose = await client.where()
    assert_oat_close(pose, sim.pose.to_oat())
    home = client.home()
    assert home.time_limit == pytest.approx(pose.x / cfg.home_speed * cfg.motion_factor + 0.5)
    await asyncio.wait_for(home.done, 2.0)


# -------------------------------------------------------------------- link


async def test_ping_keeps_the_link_alive(sim: RobotSim, make_client: ClientFactory) -> None:
    client, rec = await make_client()
    await asyncio.sleep(0.65)
    assert len(sent_lines(sim, "PING")) >= 4
    assert client.connected and rec.faults == []
    assert client.stats.protocol_errors == 0


async def test_unanswered_ping_loses_the_robot(sim: RobotSim, make_client: ClientFactory) -> None:
    client, rec = await make_client()
    motion = client.move(Oat(100.0, 0.0, 0.0, 0.0, 0.0, 0.0), speed=1.0)
    await motion.ack
    sim.inject("mute_ping")
    await wait_until(lambda: bool(rec.faults))
    fault = rec.faults[0]
    assert isinstance(fault, RobotLost) and fault.code is FaultCode.ROBOT_LOST
    assert "PING" in fault.reason
    with pytest.raises(RobotLost):
        await motion.done
    await asyncio.sleep(0.3)
    assert len(rec.faults) == 1 and not client.connected
    # a last STOP was attempted on the still-open socket
    await wait_until(lambda: sent_lines(sim, "STOP") != [])


async def test_dropped_socket_fails_pending_once_and_reconnects(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    client, rec = await make_client()
    motion = client.move(Oat(100.0, 0.0, 0.0, 0.0, 0.0, 0.0), speed=1.0)
    await motion.ack
    sim.inject("drop")
    with pytest.raises(RobotLost) as info:
        await motion.done
    assert info.value.code is FaultCode.ROBOT_LOST
    await asyncio.sleep(0.3)
    assert len(rec.faults) == 1 and isinstance(rec.faults[0], RobotLost)
    assert not client.connected
    with pytest.raises(RobotLost):
        client.move(ZERO)
    with pytest.raises(RobotLost):
        client.stop()
    # the sim held the robot when its client went away; the runtime may reconnect
    assert not sim.moving
    await client.connect()
    assert client.connected
    await asyncio.wait_for(client.home().done, 3.0)
    assert len(rec.faults) == 1


async def test_a_burst_of_garbage_loses_the_robot_and_old_errors_expire(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    client, rec = await make_client(max_protocol_errors=3, protocol_error_window=0.3)
    with structlog.testing.capture_logs() as logs:
        sim.inject("garbage", count=2)
        await wait_until(lambda: client.stats.protocol_errors == 2)
        await asyncio.sleep(0.35)  # both now older than the window
        sim.inject("garbage", count=2)
        await wait_until(lambda: client.stats.protocol_errors == 4)
        await asyncio.sleep(0.15)
        assert client.connected and rec.faults == []
        sim.inject("garbage", count=3)
        await wait_until(lambda: bool(rec.faults))
    assert isinstance(rec.faults[0], RobotLost)
    assert "3 bad lines within 0.3 s" in rec.faults[0].reason
    bad = [e for e in logs if e["event"] == "robot_protocol_error"]
    assert repr(b"\xff\xfe\x00\x81 binary noise") in [e["raw"] for e in bad]
    await asyncio.sleep(0.2)
    assert len(rec.faults) == 1


async def test_garbage_between_good_lines_adds_up_to_robot_lost(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    """Good lines do not wash out bad ones: 2 bad lines between PONGs, 5 in the window."""
    client, rec = await make_client(max_protocol_errors=5)

    async def garbage_then_a_pong(errors: int) -> None:
        sim.inject("garbage", count=2)
        await wait_until(lambda: client.stats.protocol_errors == errors)
        mark = len(rec.lines)
        await wait_until(lambda: any(x.startswith("PONG ") for _, x in rec.lines[mark:]))

    await garbage_then_a_pong(2)
    await garbage_then_a_pong(4)
    assert client.connected and rec.faults == []
    sim.inject("garbage", count=2)
    await wait_until(lambda: bool(rec.faults))
    assert client.stats.protocol_errors == 5 and not client.connected
    assert isinstance(rec.faults[0], RobotLost)
    assert "5 bad lines within 10 s" in rec.faults[0].reason


async def test_out_of_sequence_replies_are_ignored_and_counted(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    client, rec = await make_client(max_protocol_errors=5)
    motion = client.move(Oat(20.0, 0.0, 0.0, 0.0, 0.0, 0.0), speed=2.0)  # 0.5 s
    await motion.ack
    sim.send_raw(b"DONE 99999\r\n")  # never issued
    sim.send_raw(f"POSE {motion.seq} 1 2 3 4 5 6\r\n".encode())  # wrong reply for a MOVE
    sim.send_raw(b"A" * 3000 + b"\r\n")  # far too long
    await wait_until(lambda: client.stats.protocol_errors == 3)
    assert not motion.done.done() and client.connected
    sim.send_raw(b"POSE 1 0 0 0 0 0 0\r\n")  # seq 1 (connect's WHERE) already answered: late
    await wait_until(lambda: client.stats.late_replies == 1)
    assert client.stats.protocol_errors == 3
    await asyncio.wait_for(motion.done, 2.0)
    assert rec.faults == []


async def test_padded_numbers_are_accepted_and_blank_lines_counted() -> None:
    """AS's $ENCODE(/F9.3, ...) pads with spaces; LF-only line ends are accepted too."""

    async def robot(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(b"\r\n")  # one blank line
        while line := await reader.readline():
            verb, seq = line.split()[:2]
            if verb == b"WHERE":
                pose = b"   10.000   -2.500    0.000    1.000   90.000 -180.000"
                writer.write(b"POSE " + seq + pose + b"\n")
            elif verb == b"PING":
                writer.write(b"PONG " + seq + b"\n")
        writer.close()

    server = await asyncio.start_server(robot, "127.0.0.1", 0)
    client = RobotClient(RobotConfig(port=server.sockets[0].getsockname()[1], **FAST))
    await client.connect()
    assert_oat_close(await client.where(), Oat(10.0, -2.5, 0.0, 1.0, 90.0, -180.0))
    await asyncio.sleep(0.15)
    assert client.connected and client.stats.protocol_errors == 1  # the blank line
    await client.close()
    server.close()
    await server.wait_closed()


async def test_silent_robot_fails_connect_with_robot_lost() -> None:
    # accepts the connection, never answers
    server = await asyncio.get_running_loop().create_server(asyncio.Protocol, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    client = RobotClient(RobotConfig(port=port, **FAST))
    t0 = time.monotonic()
    with pytest.raises(RobotLost, match="no reply to 'WHERE 1'"):
        await client.connect()
    assert time.monotonic() - t0 >= FAST["ack_timeout"] - 0.01
    assert not client.connected
    server.close()
    await server.wait_closed()


async def test_refused_connection_is_robot_lost() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    client = RobotClient(RobotConfig(port=port, **FAST))
    with pytest.raises(RobotLost, match=f"cannot connect to tcp 127.0.0.1:{port}") as info:
        await client.connect()
    assert info.value.code is FaultCode.ROBOT_LOST


async def test_close_fails_pending_without_on_fault(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    client, rec = await make_client()
    motion = client.move(Oat(100.0, 0.0, 0.0, 0.0, 0.0, 0.0), speed=1.0)
    await motion.ack
    await client.close()
    with pytest.raises(RobotLost):
        await motion.done
    assert rec.faults == [] and not client.connected


async def test_bad_arguments_are_refused_before_sending(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    client, _ = await make_client()
    with pytest.raises(ValueError, match="y = nan"):
        client.move(Oat(0.0, math.nan, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="speed"):
        client.move(ZERO, speed=0.0)
    assert sent_lines(sim, "MOVE") == []


def test_numbers_are_plain_fixed_decimals() -> None:
    assert format_number(-0.0004) == "0.000"
    assert format_number(1e-9) == "0.000"
    assert format_number(-1.5) == "-1.500"
    assert format_number(12345.6789) == "12345.679"
    assert format_number(1e16) == "10000000000000000.000"


def test_backoff_doubles_to_its_cap_and_resets() -> None:
    b = Backoff(0.1, 0.5)
    assert [b.next_delay() for _ in range(5)] == pytest.approx([0.1, 0.2, 0.4, 0.5, 0.5])
    b.reset()
    assert b.next_delay() == pytest.approx(0.1)


# ------------------------------------------------------------------ serial


async def _serial_round_trip(device: str) -> None:
    rec = Recorder()
    cfg = RobotConfig(transport="serial", serial_port=device, **FAST)
    client = RobotClient(cfg, on_line=rec.line, on_fault=rec.fault)
    await client.connect()
    try:
        motion = client.move(Oat(10.0, 5.0, 0.0, 0.0, 0.0, 0.0))
        await asyncio.wait_for(motion.done, 2.0)
        assert_oat_close(await client.where(), Oat(10.0, 5.0, 0.0, 0.0, 0.0, 0.0))
        await asyncio.wait_for(client.stop(), 1.0)
        await asyncio.sleep(0.25)  # some pings over the line
        assert client.connected and rec.faults == []
        assert client.stats.protocol_errors == 0
    finally:
        await client.close()


async def test_serial_over_a_socat_pty_pair(pty_pair: tuple[str, str]) -> None:
    a, b = pty_pair
    sim = RobotSim(speed_scale=20.0)
    try:
        await sim.start_serial(b)
        await _serial_round_trip(a)
        assert sent_lines(sim, "MOVE") and sent_lines(sim, "PING")
    finally:
        await sim.stop()


async def test_serial_on_the_simulators_own_pty() -> None:
    sim = RobotSim(speed_scale=20.0)
    try:
        path = await sim.start_serial()
        assert os.path.exists(path)
        await _serial_round_trip(path)
    finally:
        await sim.stop()


# ------------------------------------------------ a scripted robot end (tcp and pty)


class ScriptedRobot:
    """Robot end for tests: answers PING and WHERE, ACKs MOVE/HOME; the test sends the rest."""

    def __init__(self) -> None:
        self.link: LineLink | None = None
        self.pose = "0 0 0 0 0 0"
        self.where_reply: str | None = None  #: e.g. "ERR {seq} 21 not running"; "" = silent
        self.commands: list[list[str]] = []

    def line_received(self, raw: bytes) -> None:
        fields = raw.decode("ascii").split()
        verb, seq = fields[:2]
        self.commands.append(fields)
        if verb == "PING":
            self.send(f"PONG {seq}")
        elif verb == "WHERE" and self.where_reply is not None:
            if self.where_reply:
                self.send(self.where_reply.format(seq=seq))
        elif verb == "WHERE":
            self.send(f"POSE {seq} {self.pose}")
        elif verb in ("MOVE", "HOME"):
            self.send(f"ACK {seq}")

    def link_lost(self, reason: str) -> None:
        pass

    def send(self, line: str) -> None:
        assert self.link is not None
        self.link.write_line(line)

    def last(self, verb: str) -> list[str]:
        return [f for f in self.commands if f[0] == verb][-1]


#: a ScriptedRobot and a factory of (not yet connected) clients reaching it
Scripted = tuple[ScriptedRobot, Callable[..., tuple[RobotClient, Recorder]]]


@pytest.fixture(params=["tcp", "pty"])
async def scripted(request: pytest.FixtureRequest) -> AsyncIterator[Scripted]:
    robot = ScriptedRobot()
    clients: list[RobotClient] = []
    keys: dict[str, Any] = dict(FAST)

    def make(**overrides: Any) -> tuple[RobotClient, Recorder]:
        rec = Recorder()
        client = RobotClient(RobotConfig(**keys, **overrides), on_fault=rec.fault)
        clients.append(client)
        return client, rec

    server: asyncio.Server | None = None
    slave: int | None = None
    if request.param == "tcp":

        def accept() -> TcpLineLink:
            robot.link = TcpLineLink(robot, "scripted robot")
            return robot.link

        server = await asyncio.get_running_loop().create_server(accept, "127.0.0.1", 0)
        keys["port"] = server.sockets[0].getsockname()[1]
    else:
        master, slave = os.openpty()
        tty.setraw(slave)
        robot.link = open_fd(master, robot, "scripted robot pty")
        keys.update(transport="serial", serial_port=os.ttyname(slave))
    yield robot, make
    for client in clients:
        await client.close()
    if robot.link is not None:
        robot.link.close()
    if server is not None:
        server.close()
        await server.wait_closed()
    if slave is not None:
        os.close(slave)


async def cancel_a_waiter(awaitable: Awaitable[Any]) -> None:
    """Cancel a task awaiting `awaitable`, as the runtime does (a future is cancelled too)."""

    async def wait() -> None:
        await awaitable

    task = asyncio.create_task(wait())
    await asyncio.sleep(0)  # the task now waits (its request is on the wire, no reply yet)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


async def test_err_to_the_connect_where_is_robot_lost_then_connect_works(
    scripted: Scripted,
) -> None:
    robot, make = scripted
    client, rec = make()
    robot.where_reply = "ERR {seq} 21 robot program not running"
    with pytest.raises(RobotLost, match=r"start-up WHERE failed.*ERR 21 robot program") as info:
        await client.connect()
    assert info.value.code is FaultCode.ROBOT_LOST and not client.connected
    robot.where_reply = None  # the robot program was started
    await client.connect()
    assert client.connected
    assert_oat_close(await client.where(), ZERO)
    assert rec.faults == []


@pytest.mark.parametrize("pose", ["1e308 1e308 0 0 0 0", "3000 3000 3000 0 0 0", "0 0 0 0 360.5 0"])
async def test_an_absurd_pose_is_a_protocol_error(scripted: Scripted, pose: str) -> None:
    robot, make = scripted
    robot.pose = pose
    client, _ = make()
    with structlog.testing.capture_logs() as logs, pytest.raises(RobotLost, match="to 'WHERE"):
        await client.connect()
    assert client.stats.protocol_errors == 1 and not client.connected
    [bad] = [e for e in logs if e["event"] == "robot_protocol_error"]
    assert "beyond" in bad["problem"]


async def test_every_motion_limit_is_capped_so_a_timeout_always_fires(
    scripted: Scripted,
) -> None:
    robot, make = scripted
    robot.pose = "4000 0 0 0 0 0"  # in reach, but 60 s from home at 100 mm/s
    client, _ = make(max_motion_time=0.6)
    await client.connect()
    with pytest.raises(ValueError, match="beyond max_reach_mm"):
        client.move(Oat(0.0, 0.0, 5001.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="beyond"):
        client.move(Oat(0.0, 0.0, 0.0, 0.0, 0.0, -400.0))
    home = client.home()  # the robot ACKs and never sends DONE
    assert home.time_limit == pytest.approx(0.6)
    await home.ack
    with pytest.raises(RobotTimeout):
        await home.done
    assert client.connected


def test_max_motion_time_must_exceed_the_margin() -> None:
    with pytest.raises(ValidationError, match="max_motion_time"):
        RobotConfig(motion_margin=5.0, max_motion_time=5.0)


async def test_a_mute_robot_is_lost_even_if_the_waiter_gave_up(
    scripted: Scripted,
) -> None:
    robot, make = scripted
    client, rec = make()
    await client.connect()
    robot.where_reply = ""  # answers PING, not WHERE
    await cancel_a_waiter(client.where())
    await wait_until(lambda: bool(rec.faults))
    assert "no reply to 'WHERE" in rec.faults[0].reason and not client.connected


@pytest.mark.parametrize("cancelled", [False, True], ids=["awaited", "waiter-cancelled"])
@pytest.mark.parametrize("done_first", [True, False], ids=["DONE-ACK", "ACK-DONE"])
async def test_stop_ack_resolves_next_to_a_late_done_in_one_chunk(
    scripted: Scripted, done_first: bool, cancelled: bool
) -> None:
    """The motion ended as the STOP went out: DONE and the STOP's ACK in one read."""
    robot, make = scripted
    client, rec = make()
    await client.connect()
    motion = client.move(Oat(10.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    await motion.ack
    if cancelled:
        await cancel_a_waiter(motion.done)
    stopped = client.stop()
    await wait_until(lambda: any(f[0] == "STOP" for f in robot.commands))
    done, ack = f"DONE {motion.seq}\r\n", f"ACK {robot.last('STOP')[1]}\r\n"
    assert robot.link is not None
    robot.link.write_raw((done + ack if done_first else ack + done).encode())
    await asyncio.wait_for(stopped, 1.0)
    if not cancelled and done_first:
        await motion.done  # it arrived: no RobotStopped
    elif not cancelled:
        with pytest.raises(RobotStopped):
            await motion.done
    await asyncio.sleep(0.15)  # pings go on
    assert client.connected and rec.faults == []
    assert client.stats.protocol_errors == 0
    assert client.stats.late_replies == (0 if done_first and not cancelled else 1)
    assert_oat_close(await client.where(), ZERO)


# --------------------------------------------------- replies to cancelled waiters (sim)


async def test_a_pose_for_a_cancelled_where_is_late_not_fatal(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    client, rec = await make_client()
    await cancel_a_waiter(client.where())
    await wait_until(lambda: client.stats.late_replies == 1)
    await asyncio.sleep(0.15)
    assert client.connected and rec.faults == [] and client.stats.protocol_errors == 0
    assert_oat_close(await client.where(), ZERO)


async def test_ack_and_done_for_cancelled_motion_waiters_are_late_not_fatal(
    sim: RobotSim, make_client: ClientFactory
) -> None:
    client, rec = await make_client()
    motion = client.move(Oat(20.0, 0.0, 0.0, 0.0, 0.0, 0.0), speed=10.0)  # 0.1 s in the sim
    await cancel_a_waiter(motion.ack)
    await cancel_a_waiter(motion.done)
    assert motion.ack.cancelled() and motion.done.cancelled()
    await wait_until(lambda: f"DONE {motion.seq}" in [line for _, line in sim.sent])
    await wait_until(lambda: client.stats.late_replies == 2)  # its ACK and its DONE
    await asyncio.sleep(0.15)
    assert client.connected and rec.faults == [] and client.stats.protocol_errors == 0
    # the late DONE still told where the robot is: the next limit starts from the target
    back = client.move(ZERO)
    cfg = client.cfg
    assert back.time_limit == pytest.approx(20.0 / cfg.speed * cfg.motion_factor + 0.5)
    await asyncio.wait_for(back.done, 2.0)


async def test_a_failing_line_handler_ends_the_link() -> None:
    class Handler:
        def __init__(self) -> None:
            self.lines: list[bytes] = []
            self.lost: list[str] = []

        def line_received(self, raw: bytes) -> None:
            self.lines.append(raw)
            if raw == b"BOOM":
                raise RuntimeError("boom")

        def link_lost(self, reason: str) -> None:
            self.lost.append(reason)

    handler = Handler()
    master, slave = os.openpty()
    tty.setraw(slave)
    link = open_fd(master, handler, "test pty")
    try:
        os.write(slave, b"one\r\nBOOM\r\nthree\r\n")
        await wait_until(lambda: bool(handler.lost))
        assert handler.lines == [b"one", b"BOOM"] and not link.is_open
        assert handler.lost == ["test pty: line handler failed: RuntimeError('boom')"]
    finally:
        link.close()
        os.close(slave)
