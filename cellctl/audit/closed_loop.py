"""Re-verification of a closed-loop cycle: the drift looks, the verifications and the
corrections derived again from the recorded frames, and compared with what was recorded.

A closed-loop cell labels the tool first in every window (cellctl.closed_loop): the
Measuring window's tool is the drift check's first look (a second look, when the first was
above the alarm, is the "drift" window); each verification window (`verify.frames` frames,
one after the other in the "verify" window) gives the plate's error, and a correction its
corrected TRANS. Each recorded figure must come out again within the audit's tolerance.
A problem found is a sentence; none means everything recorded was derived again.
"""

from __future__ import annotations

import contextlib

from cellctl.audit.cycles import CycleRecord, Frame
from cellctl.closed_loop import (
    CastingSeen,
    corrective_motion,
    home_drift,
    measure_tool,
    tool_at_home,
    verify_window,
)
from cellctl.config import CellConfig, Recipe
from cellctl.faults import CellFault
from cellctl.solver import Calibration, Measurement
from cellctl.transform import Transform


def _pose(oat: dict[str, float]) -> Transform:
    return Transform.from_oat(*(float(oat[k]) for k in "xyzoat"))


def drift_problems(cycle: CycleRecord, cfg: CellConfig, calibration: Calibration,
                   first_look: Measurement, tolerance: float) -> list[str]:  # fmt: skip
    """The recorded drift looks against those derived again (the first from the Measuring
    window's tool, a second from the drift window)."""
    home = tool_at_home(calibration)
    looks: list[Measurement | CellFault] = [first_look]
    if len(cycle.drifts) > 1:
        try:
            looks.append(measure_tool(cycle.drift_frames[: cfg.verify.frames], cfg, home.home)[0])
        except CellFault as fault:
            looks.append(fault)
    problems = []
    for n, (tool, recorded) in enumerate(zip(looks, cycle.drifts, strict=False), 1):
        rec = recorded["check"]
        if isinstance(tool, CellFault):
            problems.append(f"drift look {n}: re-derived {tool}, the record has {rec.get('level')}")
            continue
        check = home_drift(tool, home, cfg)
        statistic = float(rec.get("statistic", float("nan")))
        if check.level.value != rec.get("level") or not abs(
                check.statistic - statistic) <= tolerance * max(1.0, statistic):  # fmt: skip
            problems.append(f"drift look {n}: re-derived {check.level.value} (statistic "
                            f"{check.statistic:.4f}), the record has {rec.get('level')} "
                            f"({statistic:.4f})")
    if len(cycle.drifts) < len(looks):
        problems.append("drift: fewer looks recorded than windows")
    return problems


def verification_problems(cycle: CycleRecord, cfg: CellConfig, recipe: Recipe,
                          calibration: Calibration, casting: CastingSeen,
                          tolerance_mm: float, tolerance_deg: float) -> list[str]:  # fmt: skip
    """Each recorded verification and correction against those derived again."""
    n, problems = cfg.verify.frames, []
    corrections: dict[int, Transform] = {}
    for i, recorded in enumerate(cycle.verifications):
        rec = recorded["check"]
        window: list[Frame] = cycle.verify_frames[i * n: (i + 1) * n]
        what = f"verification {i + 1}"
        try:
            commanded = _pose(rec["commanded"])
            seen = verify_window(window, recipe, casting, calibration.T_C_R0 @ commanded, cfg)
        except (CellFault, KeyError, TypeError, ValueError) as err:
            problems.append(f"{what}: cannot be derived again ({err})")
            continue
        error = seen.error
        if not (abs(error.position_mm - float(rec["position_mm"])) <= tolerance_mm
                and abs(error.angle_deg - float(rec["angle_deg"])) <= tolerance_deg):
            problems.append(f"{what}: re-derived {error.position_mm:.6f} mm / "
                            f"{error.angle_deg:.6f} deg, the record has {rec['position_mm']:.6f}"
                            f" / {rec['angle_deg']:.6f}")
            continue
        if not rec.get("within") and i < cfg.verify.max_corrections:
            with contextlib.suppress(CellFault):  # too large: fault 14, no correction sent
                corrections[i + 1] = corrective_motion(commanded, error, cfg.verify)
    for number, sent in enumerate(corrective_moves(cycle), 1):
        again = corrections.get(number)
        if again is None:
            problems.append(f"correction {number}: sent but not derived again")
            continue
        mm, deg = sent.distance_to(again)
        if mm > tolerance_mm or deg > tolerance_deg:
            problems.append(f"correction {number}: re-derived TRANS is {mm:.6f} mm / "
                            f"{deg:.6f} deg from the one recorded")
    return problems


def corrective_moves(cycle: CycleRecord) -> list[Transform]:
    """The corrective MOVEs sent: every MOVE of the cycle after the first."""
    moves = [m["oat"] for m in cycle.motions if m["kind"] == "move"][1:]
    return [_pose(oat) for oat in moves if oat is not None]
