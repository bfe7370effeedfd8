"""The cell configuration: one TOML file describes a cell, its links and its recipes.

Pure: parses and validates, knows no I/O beyond reading the files it is given
(the TOML file and the recipe CSV it names). Every default is the contract's
(docs/contracts.md). Units: mm and degrees, seconds for times. Unknown keys
are errors (a typo must not silently fall back to a default next to a robot).
Below it: cellctl.recipes_csv reads CSV cells, cellctl.layout the marker geometry.
The reference for integrators is docs/config.md.
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
import re
import tomllib
from collections.abc import Callable, Collection, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, get_args, get_origin

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    Strict,
    ValidationError,
    field_validator,
    model_validator,
)

from cellctl.layout import (
    layout_symmetries,
    min_distance,
    relabelling_text,
    spread_ratio,
    symmetry_warning,
)
from cellctl.recipes_csv import CSV_COLUMNS as CSV_COLUMNS
from cellctl.recipes_csv import csv_column, read_recipes_csv
from cellctl.registration import register


def _list_as_tuple(value: Any) -> Any:
    """TOML and JSON have arrays, not tuples: take a list where a tuple is expected."""
    return tuple(value) if isinstance(value, list) else value


Vec3 = Annotated[tuple[float, float, float], BeforeValidator(_list_as_tuple)]
Range = Annotated[tuple[float, float], BeforeValidator(_list_as_tuple)]
PositiveSeconds = Annotated[float, Field(gt=0)]

#: Two markers of a model closer than this (mm) are the same point typed twice.
MIN_MARKER_SEPARATION_MM = 1.0
#: Below this spread ratio a marker model is degenerate whatever the solver allows.
DEGENERATE_SPREAD_RATIO = 1e-3
_LABEL = re.compile(r"^[A-Za-z][A-Za-z0-9]{0,15}$")


class ConfigError(Exception):
    """A config that does not validate: names the file, the key and what was expected."""

    def __init__(self, path: str | Path, problems: list[str]) -> None:
        self.path = str(path)
        self.problems = problems
        super().__init__(f"{path}: " + "; ".join(problems))


class _Model(BaseModel):
    # strict: a value of the wrong type is refused, never coerced ("5020" is not a port,
    # true is not unit 1); an integer is still taken where a number is expected
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


def _check_reconnect(lo: float, hi: float) -> None:
    if lo > hi:
        raise ValueError(f"reconnect_min ({lo} s) must be <= reconnect_max ({hi} s)")


class MarkerModel(_Model):
    """Marker balls of a rigid body in its own frame (mm), by label, in model order.

    Accepts the shorthand `{A = [x, y, z], ...}` as well as `{markers = {A = ...}}`.
    """

    markers: dict[str, Vec3]

    @model_validator(mode="before")
    @classmethod
    def _shorthand(cls, data: Any) -> Any:
        if isinstance(data, dict) and "markers" not in data:
            return {"markers": data}
        return data

    @field_validator("markers")
    @classmethod
    def _well_formed(cls, v: dict[str, Vec3]) -> dict[str, Vec3]:
        if len(v) < 3:
            raise ValueError(f"a marker model needs at least 3 markers, got {len(v)}")
        bad = [k for k in v if not _LABEL.match(k)]
        if bad:
            raise ValueError(f"marker labels must be a letter then letters/digits, got {bad}")
        for (a, pa), (b, pb) in itertools.combinations(v.items(), 2):
            if math.dist(pa, pb) < MIN_MARKER_SEPARATION_MM:
                raise ValueError(f"markers {a} and {b} are the same point ({pa})")
        ratio = spread_ratio(np.array(list(v.values())))
        if ratio < DEGENERATE_SPREAD_RATIO:
            raise ValueError(f"markers are collinear (spread ratio {ratio:.2g})")
        return v

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(self.markers)

    def points(self) -> np.ndarray:
        """The marker coordinates (N, 3) in model order."""
        return np.array(list(self.markers.values()), dtype=float)


class PlcConfig(_Model):
    transport: Literal["tcp", "rtu"] = "tcp"
    host: str = "127.0.0.1"
    port: int = Field(502, ge=1, le=65535)
    unit_id: int = Field(1, ge=0, le=247)
    serial_port: str = "/dev/ttyUSB0"
    baudrate: int = Field(19200, gt=0)
    bytesize: Literal[7, 8] = 8
    parity: Literal["N", "E", "O"] = "E"
    stopbits: Literal[1, 2] = 1
    poll_period: PositiveSeconds = 0.02
    watchdog: PositiveSeconds = 0.5
    request_timeout: PositiveSeconds = 0.2
    reconnect_min: PositiveSeconds = 0.1
    reconnect_max: PositiveSeconds = 5.0
    command_base: int = Field(0, ge=0, le=65535 - 3)
    status_base: int = Field(100, ge=0, le=65535 - 11)

    @model_validator(mode="after")
    def _consistent(self) -> PlcConfig:
        _check_reconnect(self.reconnect_min, self.reconnect_max)
        if self.transport == "rtu" and self.unit_id == 0:
            raise ValueError("unit_id 0 is the RTU broadcast address, which no PLC answers: "
                             "use 1..247")
        if self.watchdog <= self.poll_period:
            raise ValueError(
                f"watchdog ({self.watchdog} s) must be longer than poll_period "
                f"({self.poll_period} s)"
            )
        # command block: 4 registers, status block: 12 registers (docs/contracts.md section 1)
        if self.command_base < self.status_base + 12 and self.status_base < self.command_base + 4:
            raise ValueError(
                f"command block {self.command_base}-{self.command_base + 3} overlaps status "
                f"block {self.status_base}-{self.status_base + 11}"
            )
        return self


class RobotConfig(_Model):
    transport: Literal["tcp", "serial"] = "tcp"
    host: str = "127.0.0.1"
    port: int = Field(49152, ge=1, le=65535)
    serial_port: str = "/dev/ttyS0"
    baudrate: int = Field(9600, gt=0)
    ack_timeout: PositiveSeconds = 0.5
    ping_interval: Annotated[float, Field(gt=0, le=1.0)] = 0.5
    #: motion time limit = distance / speed * motion_factor + motion_margin
    motion_factor: Annotated[float, Field(ge=1.0)] = 1.5
    motion_margin: PositiveSeconds = 5.0
    #: cap on every motion time limit, so that ROBOT_TIMEOUT always has a finite deadline
    max_motion_time: PositiveSeconds = 120.0
    speed: Annotated[float, Field(gt=0, le=2000)] = 100.0
    home_speed: Annotated[float, Field(gt=0, le=2000)] = 100.0
    #: this many bad lines within protocol_error_window: the link counts as lost
    max_protocol_errors: Annotated[int, Field(ge=1)] = 3
    protocol_error_window: PositiveSeconds = 10.0
    #: a POSE (or MOVE target) farther than this from home (mm) is absurd
    max_reach_mm: Annotated[float, Field(gt=0)] = 5000.0
    reconnect_min: PositiveSeconds = 0.1
    reconnect_max: PositiveSeconds = 5.0
    #: the robot counts as "at home" within these (WHERE at start-up)
    home_tolerance_mm: Annotated[float, Field(gt=0)] = 1.0
    home_tolerance_deg: Annotated[float, Field(gt=0)] = 0.2

    @model_validator(mode="after")
    def _consistent(self) -> RobotConfig:
        _check_reconnect(self.reconnect_min, self.reconnect_max)
        if self.max_motion_time <= self.motion_margin:
            raise ValueError(
                f"max_motion_time ({self.max_motion_time} s) must be longer than "
                f"motion_margin ({self.motion_margin} s)"
            )
        return self


#: the port each mocap source uses when `mocap.port` is not set
MOCAP_DEFAULT_PORTS = {"jsonl": 7010, "qtm": 22223, "natnet": 1510}


class MocapConfig(_Model):
    source: Literal["jsonl", "qtm", "natnet"] = "jsonl"
    host: str = "127.0.0.1"
    #: jsonl: 7010; qtm: 22223 (QTM RT); natnet: 1510 (command port; frames come back unicast)
    port: int | None = Field(None, ge=1, le=65535)
    frame_timeout: PositiveSeconds = 0.5
    reconnect_min: PositiveSeconds = 0.1
    reconnect_max: PositiveSeconds = 5.0
    #: coordinates beyond this (mm, any axis) are treated as garbage and dropped
    max_abs_coordinate: Annotated[float, Field(gt=0)] = 20000.0

    @model_validator(mode="after")
    def _consistent(self) -> MocapConfig:
        _check_reconnect(self.reconnect_min, self.reconnect_max)
        return self

    @property
    def effective_port(self) -> int:
        """`port`, or the source's default port when it is not set."""
        return self.port if self.port is not None else MOCAP_DEFAULT_PORTS[self.source]


class WorkArea(_Model):
    """An axis-aligned box in the home tool frame {R0} (mm): where a casting's origin
    must lie. Points too far from it to belong to such a casting are ignored."""

    x: Range
    y: Range
    z: Range

    @field_validator("x", "y", "z")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] < v[1]:
            raise ValueError(f"expected [min, max] with min < max, got {list(v)}")
        return v


#: The labelling tolerance in standard deviations of a pairwise distance (sqrt(2) sigma):
#: a true distance falls outside with probability 2e-9 (docs/solver.md, "Labelling").
LABELLING_SIGMAS = 6.0


class SolverConfig(_Model):
    method: Literal["kabsch", "paper"] = "kabsch"
    #: marker noise per axis (mm), sets the labelling tolerance and residual checks
    marker_sigma: Annotated[float, Field(gt=0)] = 0.4
    #: {C}'s up axis as the mocap system's calibration set it (orientation prior)
    up_axis: Vec3 = (0.0, 0.0, 1.0)
    #: how far a body's z may tilt from up_axis and still count as "up" (degrees)
    max_tilt_deg: Annotated[float, Field(gt=0, le=90)] = 45.0
    collinear_ratio: Annotated[float, Field(gt=0, lt=1)] = 0.15
    measure_frames: Annotated[int, Field(ge=1)] = 10
    calibration_frames: Annotated[int, Field(ge=1)] = 100
    #: time allowed to collect a window of frames before MOCAP_LOST / MARKERS_INVALID
    measure_timeout: PositiveSeconds = 3.0
    #: where a casting's origin must lie, in {R0}; None: anywhere in view
    work_area: WorkArea | None = None

    @field_validator("up_axis")
    @classmethod
    def _nonzero(cls, v: Vec3) -> Vec3:
        if math.hypot(*v) < 1e-9:
            raise ValueError("up_axis must be a non-zero direction")
        return v

    def labelling_tolerance(self, extra_mm: float = 0.0) -> float:
        """Distance tolerance of the labelling (mm): max(1.5, 6 sqrt(2) sigma) + extra."""
        return max(1.5, LABELLING_SIGMAS * math.sqrt(2.0) * self.marker_sigma) + extra_mm


class CalibrationConfig(_Model):
    """The T-rod on the flange at home: its marker model in the home tool frame {R0}.

    Coordinates are of the ball centres in the tool frame, so a rod whose balls sit
    a height h above the tool origin has z = h in every marker.
    """

    rod: MarkerModel = MarkerModel(
        markers={
            "D": (-100.0, 0.0, 0.0),
            "E": (100.0, 0.0, 0.0),
            "F": (0.0, 50.0, 0.0),
            "G": (0.0, 250.0, 0.0),
        }
    )
    #: residual checks beyond the solver's sigma-based ones
    max_rms_mm: Annotated[float, Field(gt=0)] = 1.0


class ToolConfig(_Model):
    #: hf: flange thickness between tool origin and plate (mm)
    flange_thickness: Annotated[float, Field(ge=0)] = 20.0
    # --- closed loop (issue 12): tool markers ------------------------------------
    #: balls on the flange or plate in the tool frame {R}, from the drawing (mm); None:
    #: an open-loop cell, exactly as without closed loop
    markers: MarkerModel | None = None
    #: calibration refuses when the drawn layout, fitted at home, disagrees with the
    #: T-rod's T_C_R0 by more than these (mm at the tool origin, degrees)
    layout_tolerance_mm: Annotated[float, Field(gt=0)] = 0.5
    layout_tolerance_deg: Annotated[float, Field(gt=0)] = 0.2


class VerifyConfig(_Model):
    """The closed loop (issue 12): the plate measured after the move, corrections, drift.

    Used only by a cell with `[tool.markers]`; docs/config.md, docs/commissioning.md.
    """

    #: wait this long after DONE (PC clock) before frames count
    settle_s: PositiveSeconds = 0.3
    #: frames of one verification (and drift) window; 50 from bench/closed_loop.py
    frames: Annotated[int, Field(ge=3, le=1000)] = 50
    #: speed of a corrective move (mm/s), slow
    speed: Annotated[float, Field(gt=0, le=2000)] = 10.0
    #: a correction larger than these (plate centre, mm; angle, deg) is fault 14
    max_correction_mm: Annotated[float, Field(gt=0)] = 5.0
    max_correction_deg: Annotated[float, Field(gt=0)] = 1.0
    max_corrections: Annotated[int, Field(ge=0, le=10)] = 2
    #: cell defaults of the position tolerance (a recipe may override them)
    position_tolerance_mm: Annotated[float, Field(gt=0)] = 0.6
    position_tolerance_deg: Annotated[float, Field(gt=0)] = 0.2
    #: the robot's repeatability, per-axis standard deviation at the tool (mm): part of
    #: the drift check's noise (an ISO 9283 RP on a datasheet is about 3.6 of these)
    repeatability_mm: Annotated[float, Field(ge=0)] = 0.03

    @model_validator(mode="after")
    def _room_to_correct(self) -> VerifyConfig:
        _check_tolerance("", self.position_tolerance_mm, self.position_tolerance_deg, self)
        return self

    def tolerance_for(self, recipe: Recipe) -> tuple[float, float]:
        """(mm, deg) position tolerance of `recipe`: its own where set, else the cell's."""
        mm = recipe.position_tolerance_mm
        deg = recipe.position_tolerance_deg
        return (self.position_tolerance_mm if mm is None else mm,
                self.position_tolerance_deg if deg is None else deg)  # fmt: skip


def _check_tolerance(where: str, mm: float | None, deg: float | None,
                     verify: VerifyConfig) -> None:  # fmt: skip
    """A tolerance must be below the largest correction, else no correction could run."""
    where = f"{where}: " if where else ""
    if mm is not None and not mm < verify.max_correction_mm:
        raise ValueError(f"{where}position_tolerance_mm ({mm}) must be below "
                         f"verify.max_correction_mm ({verify.max_correction_mm})")
    if deg is not None and not deg < verify.max_correction_deg:
        raise ValueError(f"{where}position_tolerance_deg ({deg}) must be below "
                         f"verify.max_correction_deg ({verify.max_correction_deg})")


class Limits(_Model):
    """Soft limits on the solved motion T_R0R* (relative to home, mm and degrees)."""

    x: Range = (-1000.0, 1000.0)
    y: Range = (-1000.0, 1000.0)
    z: Range = (-1000.0, 200.0)
    max_translation: Annotated[float, Field(gt=0)] = 1200.0
    #: total rotation angle of the motion; 180 lets the plate follow any casting yaw
    max_rotation_deg: Annotated[float, Field(gt=0, le=180)] = 180.0
    #: angle between the target tool z axis and the home tool z axis: the tilt the
    #: wrist is asked for, bounded even when yaw is free
    max_tilt_deg: Annotated[float, Field(gt=0, le=180)] = 15.0

    @field_validator("x", "y", "z")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] < v[1]:
            raise ValueError(f"expected [min, max] with min < max, got {list(v)}")
        return v


class Recipe(_Model):
    """One valve code: where the plate goes relative to the valve frame {V}."""

    code: Annotated[int, Field(ge=0, le=65535)]
    name: Annotated[str, Field(min_length=1)]
    #: H: plate height above the valve origin (mm)
    height: Annotated[float, Field(gt=0)]
    #: hp: plate thickness (mm)
    plate_thickness: Annotated[float, Field(ge=0)]
    markers: MarkerModel
    #: casting tolerance added to the labelling tolerance (mm)
    tolerance: Annotated[float, Field(ge=0)] = 1.0
    offset_x: float = 0.0
    offset_y: float = 0.0
    yaw_deg: Annotated[float, Field(ge=-180, le=180)] = 0.0
    #: closed loop: this recipe's position tolerance (mm, deg); None: verify's defaults
    position_tolerance_mm: Annotated[float, Field(gt=0)] | None = None
    position_tolerance_deg: Annotated[float, Field(gt=0)] | None = None


class RecordingConfig(_Model):
    """The cycle recordings (MCAP) in `cell.log_dir`: when a file is closed and the next
    begun, and which old files are deleted (never the one being written)."""

    split_mb: Annotated[int, Field(ge=1)] = 512
    split_hours: Annotated[float, Field(gt=0)] = 8.0
    keep_files: Annotated[int, Field(ge=1)] = 500
    keep_gb: Annotated[float, Field(gt=0)] = 64.0
    #: an audited cell records every cycle: while the recorder cannot write (or the free
    #: space is below `reserve_mb`) READY is 0, START and MOVE are refused (RECORDING_FAILED)
    required: bool = True
    #: free space the log dir keeps: below it RECORDING_OK is 0, before the disk is full
    reserve_mb: Annotated[int, Field(ge=0)] = 256
    #: a file also splits after this many chunks: the writer keeps the open file's chunk
    #: index in memory until it closes the file, so this bounds the recorder's memory
    split_chunks: Annotated[int, Field(ge=100)] = 2000
    #: record every robot line; false: PING/PONG as a /robot/link summary (debugging)
    every_robot_line: bool = False
    #: the chain head is signed once this many links wait for a signature, or once the
    #: oldest has waited `sign_seconds` (and at every file close): docs/config.md
    sign_links: Annotated[int, Field(ge=1, le=10_000)] = 16
    sign_seconds: Annotated[float, Field(gt=0, le=86_400)] = 900.0

    @property
    def reserve_bytes(self) -> int:
        return self.reserve_mb * 2**20

    @property
    def split_bytes(self) -> int:
        return self.split_mb * 2**20  # MB and GB here are 2^20 and 2^30 bytes

    @property
    def keep_bytes(self) -> int:
        return int(self.keep_gb * 2**30)

    @model_validator(mode="after")
    def _room_for_a_file(self) -> RecordingConfig:
        if self.keep_bytes < self.split_bytes:
            raise ValueError(f"keep_gb ({self.keep_gb}) must hold at least one file of "
                             f"split_mb ({self.split_mb} MB)")
        return self


#: a TCP port a listener binds (0: let the system pick one, for tests)
ListenPort = Annotated[int, Field(ge=0, le=65535)]


class LiveConfig(_Model):
    """The live Foxglove WebSocket view (cellctl.live): off unless enabled; loopback by
    default, another address is an explicit choice that is logged at start-up."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: ListenPort = 8765
    #: connections beyond this are refused (HTTP 503) before the WebSocket handshake
    max_clients: Annotated[int, Field(ge=1, le=64)] = 4
    #: messages waiting for the sender thread; beyond it the oldest are dropped and counted
    queue_size: Annotated[int, Field(ge=16)] = 2048
    #: messages buffered per client by the server; a slow client loses the oldest
    client_backlog: Annotated[int, Field(ge=16)] = 256
    #: marker frames passed on per second at most, and only while a client subscribes
    markers_hz: Annotated[float, Field(gt=0, le=100)] = 10.0


class MetricsConfig(_Model):
    """The Prometheus endpoint (cellctl.metrics): off unless enabled; loopback by default."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: ListenPort = 9108
    #: scrapes served at once; further connections wait in a backlog of the same size,
    #: beyond it they are refused, so a flood costs bounded threads
    max_connections: Annotated[int, Field(ge=1, le=16)] = 2
    #: connections taken per second at most; a flood beyond it waits in (then is refused
    #: by) the kernel's backlog instead of taking the interpreter from the PLC poll
    max_requests_per_second: Annotated[float, Field(gt=0, le=1000)] = 20.0


class CellInfo(_Model):
    name: str = "cell"
    #: relative paths are relative to the config file's directory
    state_dir: str = "state"
    log_dir: str = "logs"


@dataclass(frozen=True)
class ConfigSource:
    """Where a config came from, for the record: the files and their exact text."""

    path: Path
    text: str
    recipes_path: Path | None = None
    recipes_text: str | None = None


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _canonical(obj: object) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


class CellConfig(_Model):
    cell: CellInfo = CellInfo()
    plc: PlcConfig = PlcConfig()
    robot: RobotConfig = RobotConfig()
    mocap: MocapConfig = MocapConfig()
    solver: SolverConfig = SolverConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    tool: ToolConfig = ToolConfig()
    limits: Limits = Limits()
    recording: RecordingConfig = RecordingConfig()
    live: LiveConfig = LiveConfig()
    metrics: MetricsConfig = MetricsConfig()
    verify: VerifyConfig = VerifyConfig()
    #: keyed by code; the keys of a TOML or JSON table are strings, so "101" is taken here
    recipes: dict[Annotated[int, Strict(False)], Recipe] = Field(default_factory=dict)
    _source: ConfigSource | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _cross_checks(self) -> CellConfig:
        problems = [
            f"recipes: key {key} holds recipe code {r.code}"
            for key, r in self.recipes.items()
            if key != r.code
        ]
        for where, model in self.marker_models():
            ratio = spread_ratio(model.points())
            extra = next((r.tolerance for r in self.recipes.values() if r.markers is model), 0.0)
            ghost = 2.0 * self.solver.labelling_tolerance(extra)
            closest = min_distance(model.points())
            if closest <= ghost:
                problems.append(
                    f"{where}: two markers are {closest:.1f} mm apart, within twice the labelling "
                    f"tolerance ({ghost:.1f} mm): every frame would be refused as a ghost"
                )
            if ratio < self.solver.collinear_ratio:
                problems.append(
                    f"{where}: markers are nearly collinear (spread ratio {ratio:.3f} < "
                    f"solver.collinear_ratio {self.solver.collinear_ratio})"
                )
        if self.solver.method == "paper":
            # the paper's constructions name their markers (docs/solver.md, "The chain")
            if set(self.calibration.rod.labels) != {"D", "E", "F", "G"}:
                problems.append("calibration.rod: solver.method 'paper' needs markers D, E, F, G")
            problems += [
                f"recipe {r.code}: solver.method 'paper' needs markers A, B, C"
                for r in self.recipes.values()
                if set(r.markers.labels) != {"A", "B", "C"}
            ]
        problems += self._closed_loop_problems()
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def _closed_loop_problems(self) -> list[str]:
        """The tool layout must be scalene and spread; recipe tolerances below the
        largest correction (issue 12)."""
        problems = []
        for r in self.recipes.values():
            try:
                _check_tolerance(f"recipe {r.code}", r.position_tolerance_mm,
                                 r.position_tolerance_deg, self.verify)  # fmt: skip
            except ValueError as err:
                problems.append(str(err))
        tool = self.tool.markers
        if tool is None:
            return problems
        ratio = spread_ratio(tool.points())
        if ratio < self.solver.collinear_ratio:
            problems.append(f"tool.markers: markers are nearly collinear (spread ratio "
                            f"{ratio:.3f} < solver.collinear_ratio {self.solver.collinear_ratio})")
        tol = self.solver.labelling_tolerance()
        symmetries = layout_symmetries(tool, tol)
        if symmetries:
            swaps = "; ".join(relabelling_text(s) for s in symmetries)
            problems.append(
                f"tool.markers: the tool layout must be scalene ({swaps} keeps every distance "
                f"within {tol:.1f} mm): the tool is labelled by distances alone, in any "
                "orientation; make every pairwise distance differ by more than that"
            )
        return problems

    @property
    def closed_loop(self) -> bool:
        """True when the cell has tool markers: it verifies, corrects and checks drift."""
        return self.tool.markers is not None

    def recipe(self, code: int) -> Recipe | None:
        return self.recipes.get(code)

    def marker_models(self, recipes: Collection[int] | None = None
                      ) -> Iterator[tuple[str, MarkerModel]]:
        """Every marker model with where it is configured, rod first; `recipes`: only
        those of the recipes of these codes (that the table holds), no rod."""
        if recipes is None:
            yield "calibration.rod", self.calibration.rod
        for r in self.recipes.values():
            if recipes is None or r.code in recipes:
                yield f"recipe {r.code} ({r.name})", r.markers

    @property
    def source(self) -> ConfigSource | None:
        """The file(s) this config was loaded from; None when built in code."""
        return self._source

    @property
    def config_text(self) -> str:
        """The TOML file's exact text (the canonical model JSON when built in code)."""
        if self._source is not None:
            return self._source.text
        return _canonical(self.model_dump(mode="json"))

    @property
    def config_sha256(self) -> str:
        """sha256 of `config_text` (UTF-8)."""
        return _sha256(self.config_text)

    def recipes_json(self) -> str:
        """The recipe table as loaded, canonical JSON: equal tables from TOML or CSV agree."""
        # exclude_none: an unset optional key (position_tolerance_*) leaves the hash of a
        # table as it was before the key existed
        return _canonical({str(c): r.model_dump(mode="json", exclude_none=True)
                           for c, r in self.recipes.items()})

    @property
    def recipes_sha256(self) -> str:
        """sha256 of `recipes_json()` (UTF-8)."""
        return _sha256(self.recipes_json())

    @property
    def base_dir(self) -> Path:
        """The directory relative paths resolve against: the config file's, else the cwd."""
        return self._source.path.parent if self._source is not None else Path.cwd()

    def resolve(self, path: str | Path) -> Path:
        """A path from the config, made absolute against `base_dir`."""
        return (self.base_dir / Path(path).expanduser()).absolute()

    @property
    def state_path(self) -> Path:
        return self.resolve(self.cell.state_dir)

    @property
    def log_path(self) -> Path:
        return self.resolve(self.cell.log_dir)

    def provenance(self) -> dict[str, str]:
        """String metadata for the cycle record: paths, hashes and the exact file text."""
        src = self._source
        meta = {"config_sha256": self.config_sha256, "recipes_sha256": self.recipes_sha256}
        if src is not None:
            meta |= {"config_path": str(src.path), "config_text": src.text}
            if src.recipes_path is not None and src.recipes_text is not None:
                meta |= {"recipes_path": str(src.recipes_path), "recipes_text": src.recipes_text}
        return meta


# --- error messages ---------------------------------------------------------------


def _fmt_loc(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out.replace("markers.markers", "markers")


def _model_at(cls: type[BaseModel], loc: tuple[int | str, ...]) -> type[BaseModel] | None:
    """The model class a location inside `cls` points at, for listing its keys."""
    current: Any = cls
    for part in loc:
        if isinstance(current, type) and issubclass(current, BaseModel):
            field = current.model_fields.get(str(part))
            if field is None:
                return None
            current = field.annotation
        elif get_origin(current) is dict:
            current = get_args(current)[1]
        else:
            return None
    if get_origin(current) is dict:
        return None
    return current if isinstance(current, type) and issubclass(current, BaseModel) else None


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


#: pydantic's error types of a value of the wrong type
_TYPE_ERRORS = {"int_type", "int_from_float", "float_type", "string_type", "bool_type",
                "tuple_type", "list_type", "dict_type", "model_type"}


def _toml_value(value: object) -> str:
    """A value as TOML writes it, with its type: `'5020', a string`, `true, a boolean`."""
    if isinstance(value, bool):
        return f"{str(value).lower()}, a boolean"
    if isinstance(value, str):
        hint = ": write the number without quotes" if _is_number(value) else ""
        return f"{value!r}, a string{hint}"
    if isinstance(value, int | float):
        return f"{value!r}, a number"
    if isinstance(value, list | tuple):
        return f"{_short(list(value))}, an array"
    return _short(value)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _format_errors(
    err: ValidationError, root: type[BaseModel] = CellConfig, prefix: str = ""
) -> list[str]:
    problems = []
    for e in err.errors():
        loc = e["loc"]
        where = prefix + (("." if prefix and loc else "") + _fmt_loc(loc) if loc else "")
        where = where or "(top level)"
        if e["type"] == "extra_forbidden":
            parent = _model_at(root, loc[:-1])
            allowed = list(parent.model_fields) if parent else []
            if parent is CellConfig:
                allowed.append("recipes_csv")  # read by load_config, not a model field
            hint = difflib.get_close_matches(str(loc[-1]), allowed, n=1)
            text = "unknown key" + (f" (did you mean {hint[0]!r}?)" if hint else "")
            if loc[-1] == "recipes_csv" and len(loc) > 1:
                text += " (recipes_csv is a top-level key: put it before the first [section])"
            if allowed:
                text += f"; expected one of: {', '.join(allowed)}"
            problems.append(f"{where}: {text}")
            continue
        value = e.get("input")
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "model_type":  # "a valid dictionary or instance of PlcConfig"
            msg = "Input should be a table"
        if e["type"] in _TYPE_ERRORS:
            problems.append(f"{where}: {msg} (got {_toml_value(value)})")
            continue
        if e["type"] in ("too_long", "too_short") and isinstance(value, tuple | list):
            size = e.get("ctx", {}).get("max_length" if e["type"] == "too_long" else "min_length")
            problems.append(f"{where}: expected an array of {size}, got {_toml_value(value)}")
            continue
        said = isinstance(value, dict) or e["type"] == "missing" or "got " in msg
        got = "" if said else f" (got {_short(value)})"
        problems.append(f"{where}: {msg}{got}")
    return problems


# --- recipe tables ------------------------------------------------------------------


def _recipe_table(
    entries: Iterable[tuple[str, str, Any]],
    errors: Callable[[ValidationError, str], list[str]],
    problems: list[str],
) -> dict[int, Recipe]:
    """Recipes keyed by code from (name, where, data): `where` heads validation problems
    (formatted by `errors`), `name` the message of a code given twice."""
    table: dict[int, Recipe] = {}
    name_of: dict[int, str] = {}
    for name, where, data in entries:
        try:
            recipe = Recipe.model_validate(data)
        except ValidationError as err:
            problems += errors(err, where)
            continue
        if recipe.code in table:
            problems.append(
                f"{name_of[recipe.code]} ({table[recipe.code].name!r}) and {name} "
                f"({recipe.name!r}) both have code {recipe.code}"
            )
            continue
        table[recipe.code] = recipe
        name_of[recipe.code] = name
    return table


def _recipes_from_list(entries: list[Any], problems: list[str]) -> dict[int, Recipe]:
    """`[[recipes]]` entries keyed by code; problems name the entry's index and code."""

    def named() -> Iterator[tuple[str, str, Any]]:
        for i, entry in enumerate(entries):
            where = f"recipes[{i}]"
            if isinstance(entry, dict) and isinstance(entry.get("code"), int):
                yield where, f"{where} (code {entry['code']})", entry
            else:
                yield where, where, entry

    return _recipe_table(named(), lambda err, where: _format_errors(err, Recipe, where), problems)


def _csv_errors(err: ValidationError, where: str) -> list[str]:
    return [
        f"{where}, column {csv_column(e['loc'])!r}: {e['msg'].removeprefix('Value error, ')}"
        for e in err.errors()
    ]


def parse_recipes_csv(text: str, source: str | Path = "<recipes.csv>") -> dict[int, Recipe]:
    """A recipe table as a spreadsheet exports it (cellctl.recipes_csv reads the cells).

    Raises ConfigError naming the line and the column of every problem.
    """
    rows, problems = read_recipes_csv(text)

    def readable() -> Iterator[tuple[str, str, Any]]:
        for row in rows:
            problems.extend(row.problems)
            if not row.problems:
                yield row.where, row.where, row.data

    table = _recipe_table(readable(), _csv_errors, problems)
    if problems:
        raise ConfigError(source, problems)
    return table


# --- loading ------------------------------------------------------------------------


def parse_config(data: dict[str, Any], source: str | Path = "<config>") -> CellConfig:
    """Validate a parsed TOML document; raises ConfigError naming source and keys.

    `recipes` may be the TOML list of `[[recipes]]` tables or a dict keyed by code.
    """
    data = dict(data)
    problems: list[str] = []
    if isinstance(data.get("recipes"), list):
        data["recipes"] = _recipes_from_list(data["recipes"], problems)
    try:
        config = CellConfig.model_validate(data)
    except ValidationError as err:
        problems += _format_errors(err)
    if problems:
        raise ConfigError(source, problems)
    return config


def _read_text(path: Path) -> str:
    try:
        return path.read_bytes().decode("utf-8")  # bytes as they are: the hash is of the file
    except OSError as err:
        raise ConfigError(path, [f"cannot read: {err.strerror}"]) from None
    except UnicodeDecodeError as err:
        raise ConfigError(path, [f"not UTF-8 text (byte {err.start})"]) from None


def load_config(path: str | Path) -> CellConfig:
    """Read and validate a cell TOML file; raises ConfigError (never half a config).

    The result's `source` holds the file text (see `CellConfig.provenance`). Layout
    warnings (`layout_warnings`) are the caller's to show: config does no logging.
    """
    p = Path(path).absolute()
    text = _read_text(p)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(p, [f"not valid TOML: {err}"]) from None
    csv_path: Path | None = None
    csv_text: str | None = None
    if "recipes_csv" in raw:
        name = raw.pop("recipes_csv")
        if not isinstance(name, str) or not name:
            raise ConfigError(p, [f"recipes_csv: expected a file name, got {_short(name)}"])
        if "recipes" in raw:
            raise ConfigError(p, ["recipes_csv: give either [[recipes]] or recipes_csv, not both"])
        csv_path = (p.parent / Path(name).expanduser()).absolute()
        csv_text = _read_text(csv_path)
        raw["recipes"] = parse_recipes_csv(csv_text, csv_path)
    config = parse_config(raw, p)
    config._source = ConfigSource(p, text, csv_path, csv_text)
    return config


# --- reloading the recipe table (SIGHUP) ------------------------------------------------


@dataclass(frozen=True)
class RecipeReload:
    """A recipe table re-read from the file the running config came from, validated whole.

    `config` is the running config with the new table and every other key as it runs;
    `restart_keys` are the keys the file changed that only a restart applies; `warnings`
    the layout warnings (`layout_warnings`) that the new table adds.
    """

    config: CellConfig
    restart_keys: list[str]
    warnings: list[str]


def reload_recipes(running: CellConfig) -> RecipeReload:
    """Read the running config's file again, as `load_config` reads it at start-up (the
    TOML `[[recipes]]` or the CSV named by `recipes_csv`), and keep only its recipe table.

    Raises ConfigError, naming file, key and line as `check-config` does, when the file
    would not start the cell, when the table does not pass the running config's cross
    checks, or when it holds no recipe (no cycle could run: most likely a bad export).
    """
    src = running.source
    if src is None:
        raise ConfigError("<config>", ["the running config was built in code: no file to reload"])
    new = load_config(src.path)
    new_src = new.source
    assert new_src is not None
    if not new.recipes:
        raise ConfigError(new_src.recipes_path or new_src.path, [
            "recipes: the new table has no recipe, so no cycle could run"])
    try:
        merged = CellConfig.model_validate(
            {**running.model_dump(exclude={"recipes"}), "recipes": new.recipes})
    except ValidationError as err:
        problems = [f"{p} (checked against the running config)" for p in _format_errors(err)]
        raise ConfigError(new_src.recipes_path or new_src.path, problems) from None
    merged._source = ConfigSource(src.path, src.text, new_src.recipes_path, new_src.recipes_text)
    # The warnings the new table adds can only be those of recipes it adds or changes (the
    # rod and every other recipe are as they run). Checking those alone halves the reload's
    # CPU time (the whole table's layouts, twice, were half of it): it runs in a thread
    # beside the PLC poll, maybe during a cycle, and holds the GIL while it computes.
    changed = [code for code, r in merged.recipes.items() if running.recipes.get(code) != r]
    known = set(layout_warnings(running, changed))
    return RecipeReload(merged, restart_keys(running, new),
                        [w for w in layout_warnings(merged, changed) if w not in known])


def restart_keys(running: CellConfig, new: CellConfig) -> list[str]:
    """The keys outside the recipe table whose values differ, as `section.key` (the T-rod
    as `calibration.rod`), in the file's order: what a reload leaves for a restart."""
    old = running.model_dump(mode="json", exclude={"recipes"})
    now = new.model_dump(mode="json", exclude={"recipes"})
    return [f"{section}.{key}" for section, values in old.items()
            for key, value in values.items() if now[section][key] != value]


def example_config_path() -> Path:
    """examples/cell.toml of the source tree (the package is installed editable)."""
    path = Path(__file__).resolve().parent.parent / "examples" / "cell.toml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no example config (needs a source checkout)")
    return path


# --- layout ambiguity ---------------------------------------------------------------


def _labelling_tolerance(config: CellConfig, where: str, model: MarkerModel) -> float:
    extra = 0.0
    if where != "calibration.rod":
        extra = next(r.tolerance for r in config.recipes.values() if r.markers is model)
    return config.solver.labelling_tolerance(extra)


def layout_errors(config: CellConfig) -> list[str]:
    """Marker layouts the up prior cannot label (check-config refuses them).

    A relabelling that keeps every distance and turns the body's z axis by less than
    `solver.max_tilt_deg` (an equilateral triangle turned 120 deg about its normal)
    leaves two poses that both pass the prior: every cycle would be refused as ambiguous.
    A mirror swap of a flat layout turns z upside down, so the prior resolves it.
    """
    errors = []
    for where, model in config.marker_models():
        points = model.points()
        index = {label: i for i, label in enumerate(model.labels)}
        unresolved = []
        for mapping in layout_symmetries(model, _labelling_tolerance(config, where, model)):
            order = [index[mapping.get(label, label)] for label in model.labels]
            pose, _ = register(points, points[order])
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(pose.rotation[2, 2])))))
            if tilt < config.solver.max_tilt_deg:
                unresolved.append(f"{relabelling_text(mapping)} tilts z by {tilt:.0f} deg")
        if unresolved:
            errors.append(
                f"{where}: marker layout cannot be labelled: relabellings keep every distance "
                f"without turning the body over ({'; '.join(unresolved)}), so the up prior "
                "solver.up_axis cannot tell them apart and every cycle would be refused as "
                "ambiguous; move one marker to make the layout scalene")
    return errors


def layout_warnings(config: CellConfig, recipes: Collection[int] | None = None) -> list[str]:
    """Marker layouts whose labels distances alone cannot tell apart (docs/solver.md),
    each saying what the cell will do with such a body (`layout.symmetry_warning`).
    `recipes`: only the recipes of these codes (no rod); None: the rod and every recipe."""
    warnings = []
    for where, model in config.marker_models(recipes):
        noun = "rod" if where == "calibration.rod" else "casting"
        tol = _labelling_tolerance(config, where, model)
        warning = symmetry_warning(where, noun, model, tol)
        if warning is not None:
            warnings.append(warning)
    return warnings
