"""`cellctl solve`: one cycle's math offline, from a file of marker frames.

For the integrator checking a recipe or a calibration without moving anything: the
same labelling, averaging, registration and limit checks as the service. Exit 0
when solved within limits, 2 for an invalid config, else the contract fault code
of the refusal (MARKERS_INVALID = 8, OUT_OF_LIMITS = 9, NOT_CALIBRATED = 10, ...).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from cellctl.calibration_store import calibration_path, load_calibration
from cellctl.commands import load_config_or_explain
from cellctl.config import CellConfig, MocapConfig
from cellctl.faults import CellFault, MarkersInvalid, NotCalibrated, UnknownRecipe
from cellctl.io.mocap import parse_jsonl_frame
from cellctl.solver import Calibration, CycleSolution, SolutionOutOfLimits, solve_cycle
from cellctl.transform import FloatArray


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="the cell TOML file")
    parser.add_argument(
        "--markers", required=True, help="marker frames, JSON lines in the contract's format"
    )
    parser.add_argument("--valve", required=True, type=int, help="valve code (recipe)")
    parser.add_argument(
        "--calibration", help="calibration file (default: <state_dir>/calibration.json)"
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def read_marker_file(path: Path, mocap: MocapConfig) -> list[FloatArray]:
    """The frames of a JSON-lines marker file; MarkersInvalid naming the file and line.

    Stricter than the live source, which drops bad points one by one: a file is
    evidence, so a NaN or a wild coordinate in it is an error.
    """
    try:
        data = path.read_bytes()
    except OSError as err:
        raise MarkersInvalid(f"{path}: cannot read ({err.strerror})") from None
    frames = []
    for number, line in enumerate(data.splitlines(), 1):
        if not line.strip():
            continue
        try:
            _, _, points = parse_jsonl_frame(line)
        except ValueError as err:
            raise MarkersInvalid(f"{path} line {number}: {err}") from None
        bad = ~np.isfinite(points).all(axis=1) | (np.abs(points) > mocap.max_abs_coordinate).any(
            axis=1
        )
        if bad.any():
            i = int(np.argmax(bad))
            raise MarkersInvalid(
                f"{path} line {number}: marker {i} is {points[i].tolist()}, expected finite "
                f"coordinates within mocap.max_abs_coordinate {mocap.max_abs_coordinate:g} mm"
            )
        frames.append(points)
    if not frames:
        raise MarkersInvalid(f"{path}: no marker frames")
    return frames


def _solve(args: argparse.Namespace, cfg: CellConfig) -> tuple[Calibration, CycleSolution]:
    recipe = cfg.recipe(args.valve)
    if recipe is None:
        codes = ", ".join(str(c) for c in cfg.recipes) or "none"
        raise UnknownRecipe(f"valve code {args.valve} is not in the recipe table ({codes})")
    path = Path(args.calibration) if args.calibration else calibration_path(cfg)
    calibration, reason = load_calibration(path, cfg)
    if calibration is None:
        raise NotCalibrated(reason)
    frames = read_marker_file(Path(args.markers), cfg.mocap)
    return calibration, solve_cycle(frames, recipe, calibration, cfg)


def _fmt(values: tuple[float, ...]) -> str:
    return ", ".join(f"{v:.3f}" for v in values)


def _report(cfg: CellConfig, valve: int, sol: CycleSolution, limits: str) -> list[str]:
    recipe, casting = cfg.recipes[valve], sol.casting
    lines = [
        f"valve {valve} {recipe.name}: {casting.frames_used} of {casting.frames_total} frames "
        "used",
        f"motion TRANS({_fmt(tuple(sol.oat))})",
        f"motion RPY x, y, z, roll, pitch, yaw = ({_fmt(tuple(sol.rpy))})",
        f"labels {' '.join(casting.labels)}",
    ]
    for label in casting.labels:
        lines.append(
            f"  {label}: ({_fmt(casting.mean_markers[label])}) mm in {{C}}, "
            f"residual {casting.residuals_mm[label]:.3f} mm"
        )
    lines.append(f"rms residual {casting.rms_mm:.3f} mm")
    lines += [f"rejected {r}" for r in casting.rejected]
    lines += ["markers: OK", f"limits: {limits}"]
    return lines


def run(args: argparse.Namespace) -> int:
    cfg = load_config_or_explain(args.config, json_errors=args.json)
    if cfg is None:
        return 2
    solution: CycleSolution | None = None
    fault: CellFault | None = None
    try:
        _, solution = _solve(args, cfg)
    except SolutionOutOfLimits as err:
        solution, fault = err.solution, err
    except CellFault as err:
        fault = err
    if args.json:
        print(
            json.dumps(
                {
                    "valve": args.valve,
                    "fault": fault.code.name if fault else None,
                    "reason": fault.reason if fault else None,
                    "solution": solution.to_dict() if solution else None,
                }
            )
        )
    elif solution is not None:
        limits = "OK" if fault is None else f"REFUSED {fault}"
        print("\n".join(_report(cfg, args.valve, solution, limits)))
    if fault is not None:
        print(str(fault), file=sys.stderr)
        return int(fault.code)
    return 0
