"""The simulated cell on loopback, driven the way an operator drives a real one.

`Sims` brings up the PLC, robot and motion-capture simulators on free ports; `Operator`
plays the PLC program through the contract's registers only (safety bits, valve code,
the four-phase commands) and checks every cycle against the simulated truth. Used by
`cellctl demo`, the end-to-end tests and bench/cycle.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from cellctl.config import CellConfig, Recipe, load_config
from cellctl.contract import Command, StatusBit
from cellctl.faults import FaultCode
from cellctl.io.plc_modbus import StatusBlock
from cellctl.runtime import CellRuntime
from cellctl.sim.mocap import MocapSim
from cellctl.sim.plc import PlcSim
from cellctl.sim.robot import RobotErrorModel, RobotSim
from cellctl.sim.scene import Scene
from cellctl.solver import tool_target
from cellctl.states import State
from cellctl.transform import Oat, Transform

FaultKind = Literal["estop", "robot-error", "lost-markers", "drift"]
FAULTS: dict[str, tuple[int, str]] = {  # kind -> (fault code expected, what the demo does)
    "estop": (1, "E-stop pressed while the robot moves"),
    "robot-error": (5, "robot answers the MOVE with ERR"),
    "lost-markers": (8, "casting markers hidden from the cameras"),
    "drift": (15, "the camera is bumped between cycles (closed loop)"),
}
#: the demo's tool layout: four balls on the flange, scalene, about 250 mm across, in the
#: tool frame {R} (mm); bench/closed_loop.py measures the same layout
DEMO_TOOL: dict[str, tuple[float, float, float]] = {
    "T1": (-120.0, -40.0, 50.0), "T2": (130.0, -25.0, 50.0), "T3": (15.0, 110.0, 50.0),
    "T4": (-40.0, 45.0, 110.0)}  # fmt: skip
#: the camera bump of `--fault drift`: 3 mm and 0.3 degree (T_C_C' in the camera frame)
DEMO_BUMP = Transform.from_rpy(3.0, -2.0, 0.0, 0.0, 0.0, 0.3)
#: motions this much faster than configured, so that a demo cycle takes about a second
DEMO_SPEED_SCALE = 20.0
#: how long one operator step may take before the demo calls the cycle failed (s)
STEP_TIMEOUT = 20.0


def reference_config_path() -> Path:
    """The reference cell the demo runs on (examples/cell.toml), shipped in the package so
    that `cellctl demo` works wherever cellctl is installed."""
    return Path(__file__).resolve().parent / "data" / "cell.toml"


def tolerance_text(cfg: CellConfig) -> str:
    """The recipes' positioning tolerance, as the accuracy's target: "1 mm" or "0.5-1 mm"."""
    tolerances = sorted({r.tolerance for r in cfg.recipes.values()})
    if not tolerances:
        return "no recipes"
    low, high = tolerances[0], tolerances[-1]
    return f"{low:g} mm" if low == high else f"{low:g}-{high:g} mm"


def fault_text(code: int) -> str:
    """A fault code as a person reads it: "ROBOT_ERROR (5)"."""
    try:
        return f"{FaultCode(code).name} ({code})"
    except ValueError:
        return f"unknown fault code {code}"


def state_text(state: int) -> str:
    """A state register value as a person reads it: "Fault (9)"."""
    try:
        return f"{State(state).name} ({state})"
    except ValueError:
        return f"unknown state {state}"


def tool_markers_toml(layout: dict[str, tuple[float, float, float]] | None = None) -> str:
    """A `[tool.markers]` table (default `DEMO_TOOL`) to append to a cell's TOML text."""
    rows = [f"{k} = [{x!r}, {y!r}, {z!r}]" for k, (x, y, z) in (layout or DEMO_TOOL).items()]
    return "\n".join(["", "[tool.markers]                 # the demo's tool layout (closed loop)",
                      *rows, ""])


def closed_loop_reference(work_dir: Path, extra_toml: str = "") -> CellConfig:
    """The reference cell with the demo's tool markers, loaded from a TOML file written in
    `work_dir`: the recording's metadata then holds the config really in use, so that
    `cellctl replay` re-solves with the tool layout the calibration was taken with.
    `extra_toml`: tables the reference file does not have (a `[verify]`), appended."""
    path = work_dir / "cell.toml"
    text = reference_config_path().read_text(encoding="utf-8")
    path.write_text(text.rstrip("\n") + "\n" + tool_markers_toml() + extra_toml,
                    encoding="utf-8")
    return load_config(path)


def with_tool_markers(base: CellConfig,
                      layout: dict[str, tuple[float, float, float]] | None = None) -> CellConfig:
    """`base` as a closed-loop cell: with `[tool.markers]` (default `DEMO_TOOL`), built in
    code (its `config_text` stays the file's: for benches and tests, not for a recording
    that is to be replayed; see `closed_loop_reference`)."""
    tool = CellConfig.model_validate({"tool": {"markers": layout or DEMO_TOOL}}).tool
    return base.model_copy(update={"tool": base.tool.model_copy(
        update={"markers": tool.markers})})


def point_at(base: CellConfig, plc_port: int, robot_port: int, mocap_port: int) -> CellConfig:
    """`base` with its PLC, robot and (JSON-lines) mocap links on these loopback ports."""
    local = {"host": "127.0.0.1"}
    return base.model_copy(update={
        "plc": base.plc.model_copy(update={**local, "transport": "tcp", "port": plc_port}),
        "robot": base.robot.model_copy(update={**local, "transport": "tcp", "port": robot_port}),
        "mocap": base.mocap.model_copy(update={**local, "source": "jsonl", "port": mocap_port}),
    })


@dataclass
class Sims:
    """PLC, robot and mocap simulators on 127.0.0.1, free ports."""

    plc: PlcSim
    robot: RobotSim
    scene: Scene
    mocap: MocapSim

    @classmethod
    async def start(cls, cfg: CellConfig, *, seed: int = 0,
                    speed_scale: float = DEMO_SPEED_SCALE, rate_hz: float = 100.0,
                    robot_error: RobotErrorModel | None = None) -> Sims:
        """A cell with tool markers gets a PLC mapping 16 status registers and a scene
        whose rod and tool markers follow the robot where it really is; `robot_error`:
        an honest robot (None: a perfect one)."""
        plc = PlcSim(unit_id=cfg.plc.unit_id, command_base=cfg.plc.command_base,
                     status_base=cfg.plc.status_base, closed_loop=cfg.closed_loop)
        robot = RobotSim(speed_scale=speed_scale, home_speed=cfg.robot.home_speed,
                         error=robot_error)
        scene = Scene(rod=cfg.calibration.rod, sigma=cfg.solver.marker_sigma,
                      rod_visible=False, valve_visible=False, tool=cfg.tool.markers,
                      follow=(lambda: robot.pose) if cfg.closed_loop else None)
        mocap = MocapSim(scene, rate_hz=rate_hz, seed=seed)
        await plc.start()
        await robot.start()
        await mocap.start()
        return cls(plc, robot, scene, mocap)

    async def stop(self) -> None:
        await self.mocap.stop()
        await self.robot.stop()
        await self.plc.stop()

    def config(self, base: CellConfig) -> CellConfig:
        """`base` pointed at these simulators."""
        return point_at(base, self.plc.port, self.robot.port, self.mocap.port)

    def config_text(self, text: str, state_dir: Path, log_dir: Path) -> str:
        """A cell TOML text (e.g. examples/cell.toml) pointed at these simulators."""
        values: dict[str, dict[str, object]] = {
            "plc": {"port": self.plc.port}, "robot": {"port": self.robot.port},
            "mocap": {"port": self.mocap.port},
            "cell": {"state_dir": f'"{state_dir}"', "log_dir": f'"{log_dir}"'}}
        out, section = [], ""
        for line in text.splitlines():
            header = re.match(r"^\[([a-z_.]+)\]", line)
            if header:
                section = header[1]
            key = re.match(r"^(\w+)\s*=", line)
            if key and key[1] in values.get(section, {}):
                line = f"{key[1]} = {values[section][key[1]]}"
            out.append(line)
        return "\n".join(out) + "\n"

    def motions(self, verb: str = "MOVE") -> list[str]:
        """Motion lines the robot received, oldest first."""
        return [line for _, line in self.robot.received if line.split(" ", 1)[0] == verb]


@dataclass
class CycleReport:
    """One cycle as the operator saw it, checked against the simulated truth."""

    number: int
    valve_code: int
    recipe: str
    ok: bool = False
    motion: Oat | None = None
    #: the final error against the truth (after the corrections in a closed-loop cell)
    error_mm: float | None = None
    error_deg: float | None = None
    #: closed loop: the error after the first move, the corrections, the drift at home
    first_mm: float | None = None
    first_deg: float | None = None
    corrections: int | None = None
    drift_mm: float | None = None
    seconds: float | None = None
    fault_code: int = 0
    injected: str | None = None
    note: str = ""
    phases: list[str] = field(default_factory=list)


def parse_move(line: str) -> Oat:
    """The TRANS of a `MOVE SEQ X Y Z O A T SPEED` line."""
    return Oat(*(float(v) for v in line.split()[2:8]))


class Operator:
    """Drives the cell through the PLC simulator, as the PLC program and operator would."""

    def __init__(self, sims: Sims, cfg: CellConfig, rng: np.random.Generator,
                 say: Callable[[str], None] = print) -> None:
        self.sims = sims
        self.cfg = cfg
        self.rng = rng
        self.say = say
        self.t0 = time.monotonic()

    @property
    def status(self) -> StatusBlock:
        return self.sims.plc.status()

    def _say(self, what: str, text: str) -> None:
        self.say(f"[{time.monotonic() - self.t0:6.2f} s] {what}: {text}")

    async def until(self, test: Callable[[StatusBlock], bool], what: str,
                    timeout: float = STEP_TIMEOUT) -> StatusBlock:
        """Wait until the status block passes `test`; TimeoutError naming `what`."""
        deadline = time.monotonic() + timeout
        while True:
            block = self.status
            if test(block):
                return block
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what} not seen within {timeout:g} s (PLC sees state "
                                   f"{state_text(block.state)}, status {block.status:#04x}, "
                                   f"fault {fault_text(block.fault_code)})")
            await asyncio.sleep(0.005)

    async def in_state(self, *wanted: State, timeout: float = STEP_TIMEOUT) -> StatusBlock:
        names = "/".join(s.name for s in wanted)
        return await self.until(lambda b: b.state in wanted, f"state {names}", timeout)

    async def controller_alive(self, timeout: float = STEP_TIMEOUT) -> None:
        """Wait until cellctl has polled for a while: its pc_heartbeat advanced 10 times,
        so it has seen the PLC heartbeat move and takes commands (the contract's rule)."""
        plc = self.sims.plc
        first = plc.pc_heartbeat
        deadline = time.monotonic() + timeout
        while (plc.pc_heartbeat - first) % 65536 < 10:
            if time.monotonic() > deadline:
                raise TimeoutError(f"cellctl's pc_heartbeat did not move within {timeout:g} s")
            await asyncio.sleep(0.01)

    async def ready(self, timeout: float = STEP_TIMEOUT) -> StatusBlock:
        """Safety OK, then wait for READY (or Idle, which waits for CALIBRATE)."""
        self.sims.plc.set_safety(True, True, True)
        await self.controller_alive(timeout)
        return await self.until(
            lambda b: bool(b.status & StatusBit.READY)
            or (b.state == State.Idle and not b.status & StatusBit.BUSY), "READY", timeout)

    async def calibrate(self, timeout: float = 60.0) -> StatusBlock:
        """T-rod on the flange at home, CALIBRATE, wait for CALIBRATED and READY."""
        scene = self.sims.scene
        scene.T_R0_R = self.sims.robot.pose
        scene.rod_visible, scene.valve_visible = True, False
        await self.ready()
        self._say("calibration", "T-rod on the flange, CALIBRATE")
        await self.sims.plc.command(Command.CALIBRATE)
        block = await self.until(lambda b: b.state == State.Fault or (
            bool(b.status & StatusBit.CALIBRATED) and not b.status & StatusBit.BUSY),
            "calibration", timeout)
        scene.rod_visible = False
        if block.state == State.Fault:
            raise RuntimeError(f"calibration failed: fault {fault_text(block.fault_code)}")
        self._say("calibration", "done, CALIBRATED")
        return block

    def place_casting(self, recipe: Recipe) -> Transform:
        """A casting of `recipe` at a random pose in the casting area (the scene's rule)."""
        scene = self.sims.scene
        scene.valve = recipe.markers
        scene.valve_visible = True
        return scene.place_casting(self.rng)

    def ideal_motion(self, recipe: Recipe) -> Transform:
        """T_CR0_true^-1 T_CV_true T_VR*: the motion a perfect controller would send."""
        scene = self.sims.scene
        return scene.T_C_R0.inverse() @ scene.T_C_V @ tool_target(recipe, self.cfg.tool)

    async def cycle(self, number: int, total: int, valve_code: int,
                    fault: FaultKind | None = None) -> CycleReport:
        """One cycle: place, START, IN_POSITION, WELD_DONE, home; or the fault path."""
        recipe = self.cfg.recipe(valve_code)
        assert recipe is not None, f"no recipe {valve_code}"
        report = CycleReport(number, valve_code, recipe.name, injected=fault)
        what = f"cycle {number}/{total}"
        plc, robot = self.sims.plc, self.sims.robot
        try:
            await self.ready()
            pose = self.place_casting(recipe)
            x, y, _ = pose.translation
            self._say(what, f"{recipe.name} (valve code {valve_code}) placed at x {x:.1f} y "
                      f"{y:.1f} mm, yaw {pose.to_rpy().yaw:.1f} deg")
            moves_before = len(self.sims.motions())
            if fault == "robot-error":
                robot.inject("err", code=17, text="joint 3 soft limit")
            elif fault == "lost-markers":
                self.sims.scene.valve_visible = False
            elif fault == "drift":
                self.sims.scene.T_C_R0 = DEMO_BUMP @ self.sims.scene.T_C_R0
            plc.set_valve_code(valve_code)
            t_start = time.monotonic()
            await plc.command(Command.START)
            self._say(what, "START")
            if fault is not None:
                return await self._fault_path(report, what, fault, moves_before, t_start)
            block = await self.in_state(State.Moving, State.AwaitingWeld, State.Fault)
            if block.state == State.Fault:
                raise RuntimeError(f"fault {fault_text(block.fault_code)} after START")
            moves = self.sims.motions()[moves_before:]
            report.motion = parse_move(moves[0]) if moves else None
            self._say(what, f"measured, MOVE TRANS({_oat_text(report.motion)})")
            block = await self.in_state(State.Verifying, State.AwaitingWeld, State.Fault)
            if block.state == State.Verifying:
                report.first_mm, report.first_deg = self.ideal_motion(recipe).distance_to(
                    robot.pose)
                self._say(what, f"DONE, verifying: error after the first move "
                          f"{report.first_mm:.2f} mm / {report.first_deg:.3f} deg against the "
                          "truth")
            block = await self.in_state(State.AwaitingWeld, State.Fault)
            if block.state == State.Fault:
                raise RuntimeError(f"fault {fault_text(block.fault_code)} while moving")
            report.error_mm, report.error_deg = self.ideal_motion(recipe).distance_to(robot.pose)
            loop = ""
            if block.loop is not None:
                report.corrections, report.drift_mm = block.loop.corrections, block.loop.drift_mm
                loop = (f" after {report.corrections} correction(s) (drift at home "
                        f"{report.drift_mm:.2f} mm)")
            self._say(what, f"IN_POSITION, error {report.error_mm:.2f} mm / "
                      f"{report.error_deg:.3f} deg against the truth{loop} (tolerance "
                      f"{recipe.tolerance:g} mm); WELD_DONE")
            count = block.cycle_count
            await plc.command(Command.WELD_DONE)
            block = await self.until(
                lambda b: b.state == State.Fault
                or (b.state == State.Calibrated and b.cycle_count != count), "back home")
            if block.state == State.Fault:
                raise RuntimeError(f"fault {fault_text(block.fault_code)} on the way home")
            report.seconds = time.monotonic() - t_start
            report.ok = True
            self._say(what, f"home, cycle count {block.cycle_count} ({report.seconds:.2f} s)")
        except (TimeoutError, RuntimeError) as err:
            report.note = str(err)
            report.fault_code = self.status.fault_code
            self._say(what, f"FAILED: {err}")
        return report

    async def _fault_path(self, report: CycleReport, what: str, fault: FaultKind,
                          moves_before: int, t_start: float) -> CycleReport:
        """Provoke `fault`, check stop / state 9 / code, then RESET back to READY."""
        plc, robot = self.sims.plc, self.sims.robot
        expected, description = FAULTS[fault]
        if fault == "estop":
            await self.in_state(State.Moving)
            await asyncio.sleep(0.05)  # well under way
            self._say(what, f"moving: {description}")
            plc.set_safety(False, True, True)
        block = await self.in_state(State.Fault)
        report.fault_code = block.fault_code
        moves = self.sims.motions()[moves_before:]
        report.motion = parse_move(moves[0]) if moves else None
        stops = [t for t, line in robot.received if line.startswith("STOP ") and t > t_start]
        stopped = not robot.moving and bool(stops)
        said = robot_error_text(robot.sent, t_start)
        self._say(what, f"FAULT: state {state_text(block.state)}, fault "
                  f"{fault_text(block.fault_code)}{f', robot said {said}' if said else ''}; "
                  f"robot {'stopped (STOP sent)' if stopped else 'NOT stopped'}"
                  f"{'' if moves else ', no MOVE was sent'}")
        robot.clear()
        self.sims.scene.valve_visible = True
        plc.set_safety(True, True, True)
        await asyncio.sleep(0.05)
        await plc.command(Command.RESET)
        self._say(what, "RESET")
        block = await self.until(lambda b: b.state != State.Fault, "leaving Fault")
        block = await self.until(lambda b: b.state in (State.Idle, State.Fault) or bool(
            b.status & StatusBit.READY), "READY after RESET")
        if fault == "drift" and block.state == State.Idle:
            # a RESET clears the fault, not the drift: CALIBRATED 0 until a new CALIBRATE
            self._say(what, "Idle, not calibrated: the drift needs a new calibration")
            block = await self.calibrate()
            block = await self.until(lambda b: bool(b.status & StatusBit.READY), "READY")
        home_error, _ = Transform.identity().distance_to(robot.pose)
        report.ok = (report.fault_code == expected and block.state == State.Calibrated
                     and home_error < 1.0 and (stopped or not moves))
        report.note = f"{description}: recovered" if report.ok else f"{description}: " \
            f"expected fault {fault_text(expected)}, got {fault_text(report.fault_code)}, " \
            f"now state {state_text(block.state)}"
        self._say(what, f"recovered: state {state_text(block.state)}, robot home "
                  f"({home_error:.2f} mm off)" if report.ok else f"NOT recovered: {report.note}")
        return report


def robot_error_text(sent: list[tuple[float, str]], since: float) -> str:
    """The robot's own reason of its last ERR since `since`: "ERR 17 joint 3 soft limit"
    (the line `ERR SEQ CODE TEXT` without its sequence number), or ""."""
    errors = [line.split(" ", 2) for t, line in sent if t >= since and line.startswith("ERR ")]
    return f"ERR {errors[-1][2]}" if errors and len(errors[-1]) == 3 else ""


def _oat_text(oat: Oat | None) -> str:
    return "-" if oat is None else ", ".join(f"{v:.1f}" for v in oat)


def summary_table(reports: list[CycleReport]) -> list[str]:
    """The demo's closing table, one line a cycle."""
    loop = any(r.corrections is not None for r in reports)
    extra = f"  {'1st mm':>6}  {'corr':>4}  {'drift':>5}" if loop else ""
    lines = [f"{'cycle':>5}  {'valve':>5}  {'recipe':<6}  {'TRANS x y z (mm) o a t (deg)':<46}"
             f"{extra}  {'err mm':>6}  {'err deg':>7}  {'time s':>6}  result"]
    for r in reports:
        err_mm = "-" if r.error_mm is None else f"{r.error_mm:.2f}"
        err_deg = "-" if r.error_deg is None else f"{r.error_deg:.3f}"
        secs = "-" if r.seconds is None else f"{r.seconds:.2f}"
        if r.injected:
            result = f"fault {fault_text(r.fault_code)} injected ({r.injected}), " + (
                "recovered" if r.ok else "NOT as expected")
        else:
            result = "ok" if r.ok else f"FAILED: {r.note}"
        if loop:
            first = "-" if r.first_mm is None else f"{r.first_mm:.2f}"
            corr = "-" if r.corrections is None else str(r.corrections)
            drift = "-" if r.drift_mm is None else f"{r.drift_mm:.2f}"
            columns = f"  {first:>6}  {corr:>4}  {drift:>5}"
        else:
            columns = ""
        lines.append(f"{r.number:>5}  {r.valve_code:>5}  {r.recipe:<6}  "
                     f"{_oat_text(r.motion):<46}{columns}  {err_mm:>6}  {err_deg:>7}  {secs:>6}"
                     f"  {result}")
    return lines


@dataclass
class SimCell:
    """Simulators, the controller running on them (in this process) and the operator."""

    sims: Sims
    cfg: CellConfig
    runtime: CellRuntime
    operator: Operator


@contextlib.asynccontextmanager
async def sim_cell(base: CellConfig, *, state_dir: Path, log_dir: Path, seed: int = 0,
                   speed_scale: float = DEMO_SPEED_SCALE, rate_hz: float = 100.0,
                   say: Callable[[str], None] = print,
                   robot_error: RobotErrorModel | None = None) -> AsyncIterator[SimCell]:
    """The whole simulated cell, up; closed (controller first) on exit."""
    sims = await Sims.start(base, seed=seed, speed_scale=speed_scale, rate_hz=rate_hz,
                            robot_error=robot_error)
    cfg = sims.config(base)
    runtime = CellRuntime(cfg, state_dir=state_dir, log_dir=log_dir)
    try:
        await runtime.start()
        yield SimCell(sims, cfg, runtime, Operator(sims, cfg, np.random.default_rng(seed), say))
    finally:
        await runtime.close()
        await sims.stop()
