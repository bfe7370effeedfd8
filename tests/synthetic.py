"""Realistic recordings without a cell: the simulated scene through the real solver.

Records what the runtime records for a calibration and for production cycles
(ok, markers invalid, out of limits, e-stop while moving), so the tests, the
bench and anyone trying Foxglove or `cellctl replay` get a faithful file.
`SyntheticCell.restart` is the same cell after the service restarted (a second run
into the log dir: ids and calibration go on, as the runtime's do).
`python tests/synthetic.py DIR [CYCLES]` writes one. A test fixture, not part of
the package: the tests import it as `synthetic` (pytest puts tests/ on the path),
bench/record.py puts tests/ on the path itself.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

import numpy as np

from cellctl.config import CellConfig, Recipe, example_config_path, load_config
from cellctl.faults import CellFault, FaultCode
from cellctl.io.robot import format_number
from cellctl.record.metadata import RunMetadata
from cellctl.record.writer import Recorder
from cellctl.sim.scene import Scene
from cellctl.solver import Calibration, SolutionOutOfLimits, calibrate, solve_cycle
from cellctl.transform import Oat, Transform

Outcome = Literal["ok", "markers", "limits", "estop"]


@dataclass
class SyntheticCell:
    """A simulated cell that records into `recorder` as the runtime would."""

    recorder: Recorder
    config: CellConfig
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(7))
    scene: Scene = field(default_factory=Scene)
    calibration: Calibration | None = None
    #: wait for the writer every this many cycles: this cell runs far faster than a real
    #: one and must not outrun the recorder's queue
    drain_every: int = 1
    cycles: int = 0
    calibrations: int = 0
    frame: int = 0
    seq: int = 0
    #: put before every id: cells that do not go on from one another (two runs of
    #: `python tests/synthetic.py DIR`) then never repeat an id, as the runtime's ids
    #: (the start's UTC second and a number kept across restarts) never do
    run: str = ""

    def restart(self, recorder: Recorder) -> SyntheticCell:
        """This cell after a restart of the service, recording into `recorder` (a new
        Recorder on the same log dir: its chain goes on from the last file's): the ids go on
        from this run's and the calibration stays in force, as the runtime's do (its id
        sequence and calibration are kept in the state dir)."""
        return SyntheticCell(recorder, self.config, self.rng, self.scene, self.calibration,
                             self.drain_every, self.cycles, self.calibrations, self.frame,
                             self.seq, self.run)

    def _frames(self, cycle_id: str, window: Literal["calibration", "measure"],
                n: int) -> list[np.ndarray]:
        frames = []
        for _ in range(n):
            self.frame += 1
            points = self.scene.frame_points(self.rng)
            t = time.monotonic()
            self.recorder.mocap_frame(cycle_id, window, self.frame, self.frame / 100.0, t, points)
            frames.append(points)
        return frames

    def _robot(self, cycle_id: str, verb: str, args: str, reply: str = "DONE") -> int:
        self.seq += 1
        rec = self.recorder
        rec.robot_line(cycle_id, "tx", f"{verb} {self.seq}{' ' + args if args else ''}")
        rec.robot_line(cycle_id, "rx", f"ACK {self.seq}")
        rec.robot_line(cycle_id, "tx", f"PING {self.seq + 1000}")
        rec.robot_line(cycle_id, "rx", f"PONG {self.seq + 1000}")
        if reply:
            rec.robot_line(cycle_id, "rx", f"{reply} {self.seq}")
        return self.seq

    def calibrate(self, frames: int = 100) -> Calibration:
        """A calibration cycle with the T-rod visible."""
        cycle_id = f"{self.run}cal-{self.calibrations}"
        self.calibrations += 1
        self.scene.rod_visible, self.scene.valve_visible = True, False
        rec = self.recorder
        rec.transition(cycle_id, "Idle", "Idle", "calibrate")
        points = self._frames(cycle_id, "calibration", frames)
        self.calibration = calibrate(points, self.config)
        rec.calibration_result(cycle_id, self.calibration.to_dict(), None)
        rec.set_calibration(self.calibration.to_dict())
        rec.transition(cycle_id, "Idle", "Calibrated", "calibration_done")
        rec.end_cycle(cycle_id)
        rec.drain()
        self.scene.rod_visible, self.scene.valve_visible = False, True
        return self.calibration

    def place(self, recipe: Recipe, outcome: Outcome) -> None:
        """Put a casting where the outcome wants it: in the area, or far beyond the limits."""
        self.scene.valve = recipe.markers
        x, y = self.rng.uniform(-100.0, 100.0, 2)
        if outcome == "limits":
            x -= 800.0
        yaw = self.rng.uniform(-30, 30)
        tilt = self.rng.uniform(-3.0, 3.0, 2)
        self.scene.T_C_V = Transform.from_rpy(x, y, 0.0, tilt[0], tilt[1], yaw)
        self.scene.valve_visible = outcome != "markers"

    def cycle(self, valve_code: int, outcome: Outcome = "ok", frames: int = 10,
              during_weld: Callable[[], None] | None = None) -> str:
        """One production cycle; `during_weld` runs while the plate is in position."""
        assert self.calibration is not None, "calibrate first"
        recipe = self.config.recipes[valve_code]
        self.cycles += 1
        cycle_id = f"{self.run}c{self.cycles:06d}"
        rec = self.recorder
        started = time.time()
        self.place(recipe, outcome)
        self.scene.strays = 1 if outcome == "markers" else 0
        rec.plc("in", {"command": 1, "valve_code": valve_code})
        rec.transition(cycle_id, "Calibrated", "Measuring", "start")
        points = self._frames(cycle_id, "measure", frames)
        fault: CellFault | None = None
        motion: Oat | None = None
        try:
            solution = solve_cycle(points, recipe, self.calibration, self.config)
            rec.solution(cycle_id, valve_code, recipe.model_dump(mode="json"),
                         solution.to_dict(), self.calibration.to_dict())
            motion = solution.oat
        except SolutionOutOfLimits as err:
            rec.solution(cycle_id, valve_code, recipe.model_dump(mode="json"),
                         err.solution.to_dict(), self.calibration.to_dict())
            fault = err
        except CellFault as err:
            fault = err
        phases = {"measure": 0.12}
        if motion is not None:
            rec.transition(cycle_id, "Measuring", "Moving", "measured")
            args = " ".join(format_number(v) for v in (*motion, self.config.robot.speed))
            if outcome == "estop":
                seq = self._robot(cycle_id, "MOVE", args, reply="")
                rec.motion(cycle_id, "move", motion, seq)
                fault = CellFault("ESTOP_OK went to 0", FaultCode.ESTOP)
                rec.robot_line(cycle_id, "tx", f"STOP {seq + 1}")
                rec.motion(cycle_id, "stop", None, seq + 1)
            else:
                seq = self._robot(cycle_id, "MOVE", args)
                rec.motion(cycle_id, "move", motion, seq)
                rec.transition(cycle_id, "Moving", "AwaitingWeld", "motion_done")
                rec.plc("out", {"state": 4, "status": 4})
                if during_weld is not None:
                    during_weld()
                rec.transition(cycle_id, "AwaitingWeld", "Reset", "weld_done")
                rec.motion(cycle_id, "home", None, self._robot(cycle_id, "HOME", ""))
                rec.transition(cycle_id, "Reset", "Calibrated", "home_done")
                phases |= {"move": 2.3, "weld": 31.0, "home": 2.2}
        if fault is not None:
            rec.transition(cycle_id, "Measuring" if motion is None else "Moving", "Fault", "fault")
            rec.fault(cycle_id, int(fault.code), fault.code.name, fault.reason, "Fault")
        rec.cycle_summary({
            "cycle_id": cycle_id, "valve_code": valve_code, "started": started,
            "ended": time.time(), "phases": phases, "result": "fault" if fault else "ok",
            "fault": None if fault is None else {"code": int(fault.code), "name": fault.code.name,
                                                 "reason": fault.reason},
            "motion": motion,
        })
        rec.end_cycle(cycle_id)
        if self.cycles % self.drain_every == 0:
            rec.drain()
        return cycle_id


def example_config() -> CellConfig:
    return load_config(example_config_path())


def main(argv: list[str]) -> int:
    if not argv:
        print("usage: python tests/synthetic.py DIR [CYCLES]", file=sys.stderr)
        return 2
    config = example_config()
    outcomes: tuple[Outcome, ...] = ("ok",) * 7 + ("markers", "limits", "estop")
    codes = sorted(config.recipes)
    with Recorder(Path(argv[0]), RunMetadata.for_run(config.config_text, config.recipes_json())
                  ) as recorder:
        # a second run into the same DIR is another cell's: its ids must not repeat these
        cell = SyntheticCell(recorder, config, run=f"{datetime.now(UTC):%Y%m%dT%H%M%S.%f}-")
        cell.calibrate()
        for i in range(int(argv[1]) if len(argv) > 1 else 50):
            cell.cycle(codes[i % len(codes)], outcomes[i % len(outcomes)])
    print(recorder.path)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
