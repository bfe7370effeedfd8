"""Ground truth of the simulated cell: the robot's home, the T-rod, the casting.

Pure (no sockets, no clock): the motion-capture simulators stream `frame_points`,
and the demo compares what the solver found with the truth held here (`T_C_R0`,
`T_C_V`). Geometry and noise follow docs/solver.md ("Accuracy and speed"): valve A, B =
(-/+150, 0, 0), C = (0, 150, 0); casting within +/-150 mm, any yaw, tilt <= 5 deg;
home 500 mm above the casting area and 300 mm aside, tool z up; 0.4 mm noise.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cellctl.config import CalibrationConfig, MarkerModel
from cellctl.transform import FloatArray, Transform, rot_x, rot_z

#: the valve layout of docs/solver.md ("Accuracy and speed"), in the valve frame {V} (mm)
DEFAULT_VALVE = MarkerModel(
    markers={"A": (-150.0, 0.0, 0.0), "B": (150.0, 0.0, 0.0), "C": (0.0, 150.0, 0.0)}
)
#: home tool frame in {C}: 300 mm aside, 500 mm above the casting area, z up, turned 20 deg
DEFAULT_HOME = Transform.from_rpy(300.0, 0.0, 500.0, 0.0, 0.0, 20.0)


@dataclass
class Scene:
    """What the cameras see, in {C} (mm); mutate the fields between frames as the cell runs."""

    #: home tool frame {R0} in {C}
    T_C_R0: Transform = DEFAULT_HOME
    #: the T-rod in the tool frame (rides on the flange)
    rod: MarkerModel = field(default_factory=lambda: CalibrationConfig().rod)
    #: the casting's markers in {V} (a recipe's `markers`)
    valve: MarkerModel = DEFAULT_VALVE
    #: casting pose; `place_casting` draws one
    T_C_V: Transform = field(default_factory=Transform.identity)
    #: tool pose relative to home (the rod follows the flange when the robot moves)
    T_R0_R: Transform = field(default_factory=Transform.identity)
    #: marker noise per axis (mm)
    sigma: float = 0.4
    #: stray points (reflections) added to every frame
    strays: int = 0
    #: probability that a marker is missing from a frame
    dropout: float = 0.0
    rod_visible: bool = False
    valve_visible: bool = True
    #: the casting's origin stays within +/- this of {C}'s origin in x and y (mm)
    area_half_width: float = 150.0
    max_tilt_deg: float = 5.0
    #: the tool markers as they really are on the flange, in {R} (a cell with
    #: `[tool.markers]`: the drawn layout, or one off it to test the calibration check)
    tool: MarkerModel | None = None
    tool_visible: bool = True
    #: where the tool really is, read at every frame (e.g. `lambda: robot_sim.pose`):
    #: the rod and tool markers follow the simulated robot; None: `T_R0_R` as set
    follow: Callable[[], Transform] | None = None

    def tool_pose(self) -> Transform:
        """T_C_R now: the flange where the robot really is."""
        return self.T_C_R0 @ (self.T_R0_R if self.follow is None else self.follow())

    def rod_points(self) -> FloatArray:
        """Noise-free rod markers in {C}, model order."""
        return self.tool_pose().apply(self.rod.points())

    def tool_points(self) -> FloatArray:
        """Noise-free tool markers in {C}, model order (none without a tool layout)."""
        if self.tool is None:
            return np.empty((0, 3))
        return self.tool_pose().apply(self.tool.points())

    def valve_points(self) -> FloatArray:
        """Noise-free valve markers in {C}, model order."""
        return self.T_C_V.apply(self.valve.points())

    def true_points(self) -> FloatArray:
        """Noise-free visible markers (rod first, then tool, then valve), shape (N, 3)."""
        parts = [np.empty((0, 3))]
        if self.rod_visible:
            parts.append(self.rod_points())
        if self.tool_visible:
            parts.append(self.tool_points())
        if self.valve_visible:
            parts.append(self.valve_points())
        return np.concatenate(parts)

    def frame_points(self, rng: np.random.Generator) -> FloatArray:
        """One camera frame: visible markers with noise and dropouts, plus strays, shuffled."""
        pts = self.true_points()
        pts = pts[rng.random(len(pts)) >= self.dropout]
        pts = pts + rng.normal(0.0, self.sigma, pts.shape)
        reach = self.area_half_width + 250.0
        strays = rng.uniform((-reach, -reach, 0.0), (reach, reach, 600.0), (self.strays, 3))
        pts = np.concatenate([pts, strays])
        return pts[rng.permutation(len(pts))]

    def place_casting(self, rng: np.random.Generator) -> Transform:
        """Put the casting somewhere in the area: any yaw, tilted up to `max_tilt_deg`."""
        x, y = rng.uniform(-self.area_half_width, self.area_half_width, 2)
        yaw, tilt_axis = rng.uniform(-math.pi, math.pi, 2)
        tilt = math.radians(rng.uniform(0.0, self.max_tilt_deg))
        tilt_rotation = rot_z(tilt_axis) @ rot_x(tilt) @ rot_z(-tilt_axis)
        self.T_C_V = Transform(tilt_rotation @ rot_z(yaw), np.array([x, y, 0.0]))
        return self.T_C_V
