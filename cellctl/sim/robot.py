"""Robot simulator: the robot side of the line protocol (docs/contracts.md section 2).

It tracks a tool pose relative to home, moves it linearly in time
(distance / speed / speed_scale), stops it where it got on STOP (or when its
client goes away, as the reference robot program does) and can misbehave on
demand (`inject`). Lines it received and sent are kept with monotonic stamps so
tests can assert what went over the wire.

Error codes it answers: 1 injected (default), 2 busy (a motion is running),
3 bad command.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import signal
import sys
import time
import tty
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import structlog

from cellctl import argtypes
from cellctl.io.lines import LineLink, TcpLineLink, open_fd, open_serial
from cellctl.io.robot import format_number
from cellctl.transform import (
    FloatArray,
    Transform,
    rotation_vectors,
    rotations_from_vectors,
)

log = structlog.get_logger()

ERR_BUSY = 2
ERR_BAD_COMMAND = 3
GARBAGE = (b"\xff\xfe\x00\x81 binary noise", b"HELLO ROBOT", b"ACK not-a-number")


class SimFault(StrEnum):
    ERR = "err"  #: answer the next MOVE/HOME with ERR (after ACK unless ack=False)
    HANG = "hang"  #: ACK the next MOVE/HOME, then neither move nor send DONE
    DROP = "drop"  #: close every client connection now
    GARBAGE = "garbage"  #: send `count` garbage lines now
    MUTE_PING = "mute_ping"  #: stop answering PING (until clear())


@dataclass(frozen=True)
class RobotErrorModel:
    """An honest robot: told `HOME + TRANS(T)` it goes to `T E(T)`, plus repeatability noise.

    `E(T)` is a smooth systematic error in the tool frame (an absolute-accuracy error:
    kinematic parameters, compliance), a seeded random field over the pose:
    `v(q) = sum_k a_k (sin(w_k . q + phi_k) - sin(phi_k))` with `q = (t mm, entries of
    R - I times length_mm)`, `w_k ~ N(0, 1/length_mm^2)`, squashed by `tanh` so that
    `|translation| < max_mm` and `angle < max_deg` everywhere, exactly 0 at home (the
    calibration's home is where the robot really is) and growing over some hundreds of
    mm of reach. Repeatability: each motion's end point gets per-axis Gaussian noise
    `repeatability_mm` at the tool origin (a robot's angular repeatability, thousandths
    of a degree, is left out). DONE still says "reached": the robot does not know.
    """

    seed: int = 0
    max_mm: float = 2.0
    max_deg: float = 0.5
    repeatability_mm: float = 0.03
    #: the reach over which the error decorrelates (mm; rotations count length_mm per rad)
    length_mm: float = 400.0
    terms: int = 8
    _w: FloatArray = field(init=False, repr=False, compare=False)
    _phi: FloatArray = field(init=False, repr=False, compare=False)
    _a: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if min(self.max_mm, self.max_deg, self.length_mm) <= 0 or self.repeatability_mm < 0:
            raise ValueError("max_mm, max_deg, length_mm must be > 0, repeatability_mm >= 0")
        rng = np.random.default_rng([self.seed, 12])
        object.__setattr__(self, "_w", rng.normal(0.0, 1.0 / self.length_mm, (self.terms, 12)))
        object.__setattr__(self, "_phi", rng.uniform(-math.pi, math.pi, self.terms))
        object.__setattr__(self, "_a", rng.normal(0.0, 1.0 / math.sqrt(self.terms),
                                                  (2, self.terms, 3)))  # fmt: skip

    def _field(self, commanded: Transform) -> tuple[FloatArray, FloatArray]:
        # rotation as the matrix entries: smooth over all of SO(3) (a rotation vector
        # flips at 180 degrees, and castings come at any yaw)
        q = np.concatenate([commanded.translation,
                            (commanded.rotation - np.eye(3)).ravel() * self.length_mm])  # fmt: skip
        s = np.sin(self._w @ q + self._phi) - np.sin(self._phi)
        v = np.einsum("k,ckj->cj", s, self._a)
        norm = np.linalg.norm(v, axis=1, keepdims=True)
        squash = np.where(norm > 1e-12, np.tanh(norm) / np.maximum(norm, 1e-12), 1.0)
        return v[0] * squash[0] * self.max_mm, v[1] * squash[1] * math.radians(self.max_deg)

    def systematic(self, commanded: Transform) -> Transform:
        """E(T): the tool's error in the commanded tool frame (identity at home)."""
        t, rotvec = self._field(commanded)
        return Transform(rotations_from_vectors(rotvec), t)

    def reached(self, commanded: Transform, rng: np.random.Generator) -> Transform:
        """Where the tool really goes: `T E(T)`, then the repeatability noise."""
        noise = Transform(np.eye(3), rng.normal(0.0, self.repeatability_mm, 3))
        return commanded @ self.systematic(commanded) @ noise


@dataclass
class _Motion:
    seq: int
    session: _Session
    start: Transform
    target: Transform
    t0: float
    duration: float  #: math.inf when hung
    task: asyncio.Task[None] | None
    #: what the robot believes (the commanded path); start/target are where it really is
    believed_start: Transform
    believed_target: Transform

    def _fraction(self, now: float) -> float:
        return 1.0 if self.duration <= 0 else min(1.0, (now - self.t0) / self.duration)

    def pose_at(self, now: float) -> Transform:
        return interpolate(self.start, self.target, self._fraction(now))

    def believed_at(self, now: float) -> Transform:
        return interpolate(self.believed_start, self.believed_target, self._fraction(now))


def _rotation_power(r: FloatArray, f: float) -> FloatArray:
    """`r ** f` for a rotation matrix (same axis, f times the angle)."""
    return rotations_from_vectors(f * rotation_vectors(r))


def interpolate(a: Transform, b: Transform, f: float) -> Transform:
    """Pose a fraction f of the way from a to b: linear in position, shortest rotation."""
    rotation = a.rotation @ _rotation_power(a.rotation.T @ b.rotation, f)
    return Transform(rotation, a.translation + f * (b.translation - a.translation))


class _Session:
    """One client connection (TCP) or the serial line."""

    def __init__(self, sim: RobotSim) -> None:
        self.sim = sim
        self.link: LineLink | None = None

    def line_received(self, raw: bytes) -> None:
        self.sim._command(self, raw)

    def link_lost(self, reason: str) -> None:
        self.sim._session_lost(self, reason)

    def send(self, line: str) -> None:
        if self.link is not None and self.link.is_open:
            self.link.write_line(line)
            self.sim.sent.append((time.monotonic(), line))


class RobotSim:
    """Line-protocol robot on TCP (and optionally a serial device or pty)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        speed_scale: float = 1.0,
        home_speed: float = 100.0,
        error: RobotErrorModel | None = None,
    ) -> None:
        """`error`: an honest robot (RobotErrorModel); None: a perfect one, as before."""
        if speed_scale <= 0 or home_speed <= 0:
            raise ValueError("speed_scale and home_speed must be > 0")
        self.host = host
        self.port = port
        self.speed_scale = speed_scale
        self.home_speed = home_speed
        self.received: list[tuple[float, str]] = []
        self.sent: list[tuple[float, str]] = []
        self.error = error
        self._error_rng = np.random.default_rng([error.seed, 13] if error else 0)
        self._pose = Transform.identity()
        self._believed = Transform.identity()
        self._motion: _Motion | None = None
        self._sessions: set[_Session] = set()
        self._server: asyncio.Server | None = None
        self._pty_slave: int | None = None
        self._err: tuple[int, str, bool] | None = None
        self._hang = False
        self._mute_ping = False

    # -------------------------------------------------------------- control

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(self._tcp_session, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("robot_sim_listening", host=self.host, port=self.port)

    async def start_serial(self, path: str | None = None, baudrate: int = 9600) -> str:
        """Serve on serial device `path`, or on a new pty when None; returns the path."""
        session = _Session(self)
        if path is None:
            master, slave = os.openpty()
            tty.setraw(slave)
            self._pty_slave = slave
            path = os.ttyname(slave)
            session.link = open_fd(master, session, f"pty {path}")
        else:
            session.link = open_serial(path, baudrate, session)
        self._sessions.add(session)
        log.info("robot_sim_serial", path=path)
        return path

    async def stop(self) -> None:
        self._halt()
        for session in list(self._sessions):
            if session.link is not None:
                session.link.close()
        self._sessions.clear()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        if self._pty_slave is not None:
            with contextlib.suppress(OSError):
                os.close(self._pty_slave)
            self._pty_slave = None

    @property
    def pose(self) -> Transform:
        """Where the tool really is now, relative to home (interpolated while moving)."""
        if self._motion is not None:
            return self._motion.pose_at(time.monotonic())
        return self._pose

    @property
    def believed_pose(self) -> Transform:
        """Where the robot believes the tool is (what WHERE answers): the commanded path.
        Equal to `pose` without an error model."""
        if self._motion is not None:
            return self._motion.believed_at(time.monotonic())
        return self._believed

    @property
    def moving(self) -> bool:
        return self._motion is not None

    def inject(
        self,
        fault: SimFault | str,
        *,
        code: int = 1,
        text: str = "injected fault",
        count: int = 3,
        ack: bool = True,
    ) -> None:
        """Misbehave: see SimFault. `code`/`text`/`ack` for ERR, `count` for GARBAGE."""
        fault = SimFault(fault)
        log.info("robot_sim_fault_injected", fault=fault.value)
        if fault is SimFault.ERR:
            self._err = (code, text, ack)
        elif fault is SimFault.HANG:
            self._hang = True
        elif fault is SimFault.MUTE_PING:
            self._mute_ping = True
        elif fault is SimFault.DROP:
            for session in list(self._sessions):
                if session.link is not None:
                    session.link.close()
                self._session_lost(session, "dropped by inject")
        else:
            self.send_raw(b"".join(GARBAGE[i % len(GARBAGE)] + b"\r\n" for i in range(count)))

    def clear(self) -> None:
        """Forget every injected fault that has not fired yet (and unmute PING)."""
        self._err = None
        self._hang = False
        self._mute_ping = False

    def send_raw(self, data: bytes) -> None:
        """Write bytes as they are to every client, in one write each."""
        for session in self._sessions:
            if session.link is not None and session.link.is_open:
                session.link.write_raw(data)

    # ------------------------------------------------------------ protocol

    def _tcp_session(self) -> TcpLineLink:
        session = _Session(self)
        link = TcpLineLink(session, "robot sim client")
        session.link = link
        self._sessions.add(session)
        return link

    def _session_lost(self, session: _Session, reason: str) -> None:
        self._sessions.discard(session)
        if self._motion is not None and self._motion.session is session:
            log.warning("robot_sim_client_lost_holding", reason=reason)
            self._halt()

    def _command(self, session: _Session, raw: bytes) -> None:
        text = raw.decode("ascii", errors="backslashreplace")
        self.received.append((time.monotonic(), text))
        fields = text.split()
        if len(fields) < 2 or not fields[1].isdigit():
            log.warning("robot_sim_bad_line", raw=repr(raw))
            return
        verb, seq = fields[0], fields[1]
        if verb == "PING":
            if not self._mute_ping:
                session.send(f"PONG {seq}")
        elif verb == "WHERE":
            pose = self.believed_pose.to_oat()
            session.send(f"POSE {seq} " + " ".join(format_number(v) for v in pose))
        elif verb == "STOP":
            self._halt()
            session.send(f"ACK {seq}")
        elif verb == "MOVE":
            try:
                x, y, z, o, a, t, speed = (float(f) for f in fields[2:])
            except ValueError:
                session.send(f"ERR {seq} {ERR_BAD_COMMAND} MOVE needs 7 numbers")
                return
            if speed <= 0:
                session.send(f"ERR {seq} {ERR_BAD_COMMAND} speed must be > 0")
                return
            self._start(session, int(seq), Transform.from_oat(x, y, z, o, a, t), speed)
        elif verb == "HOME" and len(fields) == 2:
            self._start(session, int(seq), Transform.identity(), self.home_speed)
        else:
            session.send(f"ERR {seq} {ERR_BAD_COMMAND} unknown command {verb}")

    def _start(self, session: _Session, seq: int, target: Transform, speed: float) -> None:
        if self._err is not None:
            code, text, ack = self._err
            self._err = None
            if ack:
                session.send(f"ACK {seq}")
            session.send(f"ERR {seq} {code} {text}")
            return
        if self._motion is not None:
            session.send(f"ERR {seq} {ERR_BUSY} busy with motion {self._motion.seq}")
            return
        session.send(f"ACK {seq}")
        start, believed = self.pose, self.believed_pose
        reached = target if self.error is None else self.error.reached(target, self._error_rng)
        now = time.monotonic()
        if self._hang:
            self._hang = False
            self._motion = _Motion(seq, session, start, reached, now, math.inf, None, believed,
                                   target)  # fmt: skip
            return
        duration = believed.distance_to(target)[0] / speed / self.speed_scale
        motion = _Motion(seq, session, start, reached, now, duration, None, believed, target)
        motion.task = asyncio.get_running_loop().create_task(self._run(motion))
        self._motion = motion

    async def _run(self, motion: _Motion) -> None:
        await asyncio.sleep(motion.duration)
        self._pose = motion.target
        self._believed = motion.believed_target
        self._motion = None
        motion.session.send(f"DONE {motion.seq}")

    def _halt(self) -> None:
        motion, self._motion = self._motion, None
        if motion is None:
            return
        now = time.monotonic()
        self._pose = motion.pose_at(now)
        self._believed = motion.believed_at(now)
        if motion.task is not None:
            motion.task.cancel()


# ----------------------------------------------------------------- CLI


def add_cli(parser: argparse.ArgumentParser) -> None:
    """Options of `cellctl sim robot`."""
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=argtypes.port, default=49152,
                        help="TCP port, 0 = any free one (default 49152, cellctl's robot.port)")
    parser.add_argument("--speed-scale", type=argtypes.positive, default=1.0,
                        help="run motions this many times faster than real (default 1)")
    parser.add_argument("--home-speed", type=argtypes.positive, default=100.0,
                        help="speed of HOME in mm/s (default 100)")
    serial_group = parser.add_mutually_exclusive_group()
    serial_group.add_argument("--pty", action="store_true",
                              help="also serve on a new pseudo-terminal (its path is printed)")
    serial_group.add_argument("--serial", metavar="PATH",
                              help="also serve on this serial device")
    parser.add_argument("--baudrate", type=argtypes.positive_int, default=9600,
                        help="serial line speed, 8N1 (default 9600)")


def run_cli(args: argparse.Namespace) -> int:
    """Run the simulator until interrupted; returns the exit code."""
    try:
        asyncio.run(_serve(args))
    except OSError as err:
        print(f"cellctl sim robot: cannot serve: {err}", file=sys.stderr)
        return 1
    return 0


async def _serve(args: argparse.Namespace) -> None:
    sim = RobotSim(args.host, args.port, args.speed_scale, args.home_speed)
    await sim.start()
    print(f"robot sim listening on {sim.host}:{sim.port}", flush=True)
    if args.pty or args.serial:
        path = await sim.start_serial(args.serial, args.baudrate)
        print(f"robot sim serial on {path}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        await sim.stop()
