"""Motion-capture simulators: a Scene streamed at a fixed rate, with faults on demand.

`StreamSim` runs the camera clock and the faults, `TcpStreamSim` adds a TCP listener
whose connections are the clients; `MocapSim` speaks the JSON-lines contract
(docs/contracts.md section 3); `QtmSim` and `NatNetSim` (qtm_server.py, natnet_server.py)
serve the same frames on the vendor protocols. Frame k's points
come from a generator seeded with (seed, k), so `points_for(k)` says exactly what
frame k carried, whenever a client joined. `cellctl sim mocap` runs one from the
command line (`add_cli` / `run_cli`).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import json
import signal
import sys
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar, Generic, TypeVar

import numpy as np
import structlog

from cellctl import argtypes
from cellctl.config import CalibrationConfig, ConfigError, load_config
from cellctl.sim.scene import DEFAULT_VALVE, Scene
from cellctl.transform import FloatArray

log = structlog.get_logger()

#: coordinate of the absurd point `send_nan` appends (mm)
ABSURD_MM = 1e9
#: a client whose unsent backlog exceeds this (bytes) misses frames until it catches up
MAX_BACKLOG = 1 << 20


class StreamSim(ABC):
    """A mocap server streaming `scene` at `rate_hz` to every client; port 0 picks a free one."""

    #: the `--protocol` name and the port cellctl expects it on
    protocol: ClassVar[str]
    default_port: ClassVar[int]

    def __init__(
        self,
        scene: Scene,
        host: str = "127.0.0.1",
        port: int = 0,
        rate_hz: float = 100.0,
        seed: int = 0,
    ) -> None:
        if not 0 < rate_hz <= 2000:
            raise ValueError(f"rate_hz must be in (0, 2000], got {rate_hz}")
        self.scene = scene
        self.host = host
        self.rate_hz = rate_hz
        self.seed = seed
        #: the camera's frame number (it runs on while paused)
        self.frame = 0
        self.frames_sent = 0
        self._port = port
        self._paused = False
        self._garbage = 0
        self._nan = 0
        self._task: asyncio.Task[None] | None = None

    @property
    def port(self) -> int:
        return self._port

    async def start(self) -> None:
        self._port = await self._open()
        self._task = asyncio.create_task(self._run(), name=f"{type(self).__name__}-clock")
        log.info("mocap_sim_listening", sim=type(self).__name__, host=self.host, port=self.port)

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await self._close()

    def points_for(self, frame: int) -> FloatArray:
        """The points frame `frame` carries (or carried) while the scene is unchanged."""
        return self.scene.frame_points(np.random.default_rng([self.seed, frame]))

    # --- faults -------------------------------------------------------------------

    def pause(self) -> None:
        """Send no frames (markers lost); the frame clock runs on, so resuming shows a gap."""
        self._paused = True

    def resume(self) -> None:
        self._paused = False

    def skip(self, frames: int) -> None:
        """Jump the frame number ahead: the next frame sent shows a gap of `frames`."""
        self.frame += frames

    def send_garbage(self, count: int = 1) -> None:
        """Replace the next `count` frames by undecodable messages."""
        self._garbage += count

    def send_nan(self, count: int = 1) -> None:
        """In the next `count` frames the first point becomes NaN and an absurd one is added."""
        self._nan += count

    @abstractmethod
    def drop_clients(self) -> None:
        """Cut every client off (a crash of the mocap server as clients see it)."""

    @property
    @abstractmethod
    def clients(self) -> int:
        """Clients connected now."""

    # --- protocol -----------------------------------------------------------------

    @abstractmethod
    async def _open(self) -> int:
        """Bind and listen; return the port."""

    @abstractmethod
    async def _close(self) -> None: ...

    @abstractmethod
    def _send_frame(self, frame: int, t: float, points: FloatArray) -> None: ...

    @abstractmethod
    def _send_garbage(self, frame: int, t: float) -> None: ...

    async def _run(self) -> None:
        period = 1.0 / self.rate_hz
        due = time.monotonic()
        while True:
            due += period
            delay = due - time.monotonic()
            if delay < -0.1:  # fell far behind (busy machine): no burst of stale frames
                due = time.monotonic()
            await asyncio.sleep(max(delay, 0.0))
            self.frame += 1
            if self._paused or not self.clients:
                continue
            t = self.frame / self.rate_hz
            if self._garbage:
                self._garbage -= 1
                self._send_garbage(self.frame, t)
                continue
            points = self.points_for(self.frame)
            if self._nan:
                self._nan -= 1
                points = np.concatenate([points, np.full((1, 3), ABSURD_MM)])
                points[0] = np.nan
            self._send_frame(self.frame, t, points)
            self.frames_sent += 1


@dataclass(eq=False)
class TcpClient:
    """One connection to a TcpStreamSim; a protocol subclasses it for its own state."""

    writer: asyncio.StreamWriter

    def send(self, data: bytes) -> None:
        """Write `data` unless the client is too far behind (then it misses this frame)."""
        if self.writer.transport.get_write_buffer_size() < MAX_BACKLOG:
            self.writer.write(data)


ClientT = TypeVar("ClientT", bound=TcpClient)


class TcpStreamSim(StreamSim, Generic[ClientT]):
    """A StreamSim that listens on TCP: every open connection is a client until it closes.

    A protocol says what a client is (`client_type`) and how to talk with it (`_talk`).
    """

    client_type: type[ClientT]
    _server: asyncio.Server | None = None

    @functools.cached_property
    def _clients(self) -> set[ClientT]:
        # made on first use: the constructor stays StreamSim's
        return set()

    @property
    def clients(self) -> int:
        return len(self._clients)

    async def _open(self) -> int:
        self._server = await asyncio.start_server(self._serve, self.host, self.port)
        return int(self._server.sockets[0].getsockname()[1])

    async def _close(self) -> None:
        if self._server is not None:
            self._server.close()
            self.drop_clients()
            await self._server.wait_closed()

    def drop_clients(self) -> None:
        for client in list(self._clients):
            client.writer.close()
        self._clients.clear()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        client = self.client_type(writer)
        self._clients.add(client)
        try:
            await self._talk(client, reader)
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            self._clients.discard(client)
            writer.close()

    @abstractmethod
    async def _talk(self, client: ClientT, reader: asyncio.StreamReader) -> None:
        """Serve one client until it hangs up (return, or end of stream) or misbehaves."""


class MocapSim(TcpStreamSim[TcpClient]):
    """The JSON-lines contract over TCP: the simulator listens, cellctl connects."""

    protocol = "jsonl"
    default_port = 7010
    client_type = TcpClient

    async def _talk(self, client: TcpClient, reader: asyncio.StreamReader) -> None:
        while await reader.read(4096):
            pass  # the contract has nothing to say to the server

    def _write(self, data: bytes) -> None:
        for client in list(self._clients):
            client.send(data)

    def _send_frame(self, frame: int, t: float, points: FloatArray) -> None:
        line = json.dumps({"frame": frame, "t": t, "markers": points.tolist()})
        self._write(line.encode() + b"\n")

    def _send_garbage(self, frame: int, t: float) -> None:
        self._write(b'\x00\xff{"frame": ' + str(frame).encode() + b", garbage\n")


# --- cellctl sim mocap --------------------------------------------------------------


def add_cli(parser: argparse.ArgumentParser) -> None:
    """Arguments of `cellctl sim mocap`."""
    parser.add_argument("--protocol", choices=("jsonl", "qtm", "natnet"), default="jsonl",
                        help="the wire format to stream: jsonl (the generic bridge), qtm "
                        "(Qualisys QTM RT) or natnet (OptiTrack Motive) (default jsonl)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=argtypes.port,
                        help="TCP port (default: the protocol's, 7010, 22223 or 1510)")
    parser.add_argument("--rate", type=argtypes.positive, default=100.0,
                        help="frames per second (default 100)")
    parser.add_argument("--seed", type=argtypes.non_negative_int, default=0,
                        help="seed of the noise and of the casting's pose (default 0)")
    parser.add_argument("--sigma", type=argtypes.non_negative, default=0.4,
                        help="marker noise per axis in mm (default 0.4)")
    parser.add_argument("--strays", type=argtypes.non_negative_int, default=0,
                        help="stray points (reflections) added to each frame (default 0)")
    parser.add_argument("--dropout", type=argtypes.probability, default=0.0,
                        help="probability that a marker is missing from a frame (default 0)")
    parser.add_argument("--rod", action="store_true",
                        help="the calibration T-rod is on the flange (shown in the frames)")
    parser.add_argument("--no-valve", action="store_true", help="no casting in the cell")
    parser.add_argument("--config", metavar="FILE",
                        help="cell TOML: take the T-rod and the recipes' markers from it")
    parser.add_argument("--recipe", type=int, metavar="CODE",
                        help="valve code whose markers the casting carries (needs --config)")
    parser.add_argument("--natnet-version", default="4.1",
                        help="NatNet stream version to speak, 3.0 or later (default 4.1)")
    parser.add_argument("--duration", type=argtypes.non_negative, default=0.0,
                        help="stop after this many seconds; 0 = until Ctrl-C (default 0)")


def _scene_from_args(args: argparse.Namespace) -> Scene:
    rod, valve = CalibrationConfig().rod, DEFAULT_VALVE
    tool = None
    if args.config:
        cfg = load_config(args.config)  # check-config and run warn
        rod = cfg.calibration.rod
        tool = cfg.tool.markers  # shown at home: this process cannot see a robot move
        if args.recipe is not None:
            recipe = cfg.recipe(args.recipe)
            if recipe is None:
                raise ConfigError(args.config, [f"recipes: no recipe with code {args.recipe}"])
            valve = recipe.markers
    elif args.recipe is not None:
        raise ConfigError("<command line>", ["--recipe needs --config"])
    scene = Scene(
        rod=rod,
        valve=valve,
        sigma=args.sigma,
        strays=args.strays,
        dropout=args.dropout,
        rod_visible=args.rod,
        valve_visible=not args.no_valve,
        tool=tool,
    )
    scene.place_casting(np.random.default_rng(args.seed))
    return scene


def _make_sim(args: argparse.Namespace, scene: Scene) -> StreamSim:
    if args.protocol == "qtm":
        from cellctl.sim.qtm_server import QtmSim

        port = QtmSim.default_port if args.port is None else args.port
        return QtmSim(scene, args.host, port, args.rate, args.seed)
    if args.protocol == "natnet":
        from cellctl.sim.natnet_server import NatNetSim, parse_version

        port = NatNetSim.default_port if args.port is None else args.port
        version = parse_version(args.natnet_version)
        return NatNetSim(scene, args.host, port, args.rate, args.seed, version=version)
    port = MocapSim.default_port if args.port is None else args.port
    return MocapSim(scene, args.host, port, args.rate, args.seed)


async def _serve_cli(sim: StreamSim, duration: float) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError, RuntimeError, NotImplementedError):
            loop.add_signal_handler(sig, stop.set)  # only possible in the main thread
    await sim.start()
    scene = sim.scene
    log.info(
        "mocap_sim_scene",
        protocol=sim.protocol,
        host=sim.host,
        port=sim.port,
        rate_hz=sim.rate_hz,
        seed=sim.seed,
        T_C_R0=scene.T_C_R0.to_list(),
        T_C_V=scene.T_C_V.to_list(),
        rod_visible=scene.rod_visible,
        valve_visible=scene.valve_visible,
        tool_markers=scene.tool is not None and scene.tool_visible,
    )
    try:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), duration or None)
    finally:
        await sim.stop()


def run_cli(args: argparse.Namespace) -> int:
    """Serve the scene until SIGINT/SIGTERM (or `--duration`); logs the truth first."""
    try:
        sim = _make_sim(args, _scene_from_args(args))
    except (ConfigError, ValueError) as err:
        print(f"cellctl sim mocap: {err}", file=sys.stderr)
        return 2
    try:
        asyncio.run(_serve_cli(sim, args.duration))
    except OSError as err:
        print(f"cellctl sim mocap: cannot serve on {args.host}: {err}", file=sys.stderr)
        return 1
    return 0
