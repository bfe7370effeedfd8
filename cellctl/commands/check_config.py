"""`cellctl check-config FILE`: validate a cell config and print what it describes.

Meant for the integrator before a config goes near a robot: exit 0 when valid (warnings,
such as a cell without recipes, are printed and do not fail it), 2 with every problem
when not, a marker layout the up prior cannot label included.
"""

from __future__ import annotations

import argparse
import sys

from cellctl.commands import load_config_or_explain
from cellctl.config import CellConfig, layout_errors, layout_warnings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="the cell TOML file")


def _fmt(v: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{x:g}" for x in v) + ")"


def summary(cfg: CellConfig) -> list[str]:
    """The lines check-config prints for a valid config."""
    src = cfg.source
    lines = [f"{src.path if src else '<config>'}: OK, sha256 {cfg.config_sha256[:16]}"]
    lines.append(f"cell: {cfg.cell.name}, state {cfg.state_path}, logs {cfg.log_path}")
    plc = cfg.plc
    link = (
        f"tcp {plc.host}:{plc.port}"
        if plc.transport == "tcp"
        else (f"rtu {plc.serial_port} {plc.baudrate} {plc.bytesize}{plc.parity}{plc.stopbits}")
    )
    lines.append(
        f"plc: modbus {link} unit {plc.unit_id}, poll {plc.poll_period:g} s, "
        f"watchdog {plc.watchdog:g} s, registers {plc.command_base}/{plc.status_base}"
    )
    rob = cfg.robot
    link = (
        f"tcp {rob.host}:{rob.port}"
        if rob.transport == "tcp"
        else (f"serial {rob.serial_port} {rob.baudrate}")
    )
    lines.append(f"robot: {link}, speed {rob.speed:g} mm/s, home {rob.home_speed:g} mm/s")
    moc = cfg.mocap
    lines.append(f"mocap: {moc.source} {moc.host}:{moc.effective_port}")
    sol = cfg.solver
    lines.append(
        f"solver: {sol.method}, sigma {sol.marker_sigma:g} mm, up {_fmt(sol.up_axis)}, "
        f"{sol.measure_frames} frames a cycle, {sol.calibration_frames} to calibrate"
    )
    rod = cfg.calibration.rod
    lines.append(
        f"calibration rod: {' '.join(rod.labels)}, max rms {cfg.calibration.max_rms_mm:g} mm"
    )
    lim = cfg.limits
    lines.append(
        f"tool: hf {cfg.tool.flange_thickness:g} mm; limits x {_fmt(lim.x)} y {_fmt(lim.y)} "
        f"z {_fmt(lim.z)}, |t| <= {lim.max_translation:g} mm, rotation <= "
        f"{lim.max_rotation_deg:g} deg"
    )
    origin = f"from {src.recipes_path}" if src and src.recipes_path else "in the TOML"
    lines.append(f"recipes: {len(cfg.recipes)} {origin}, sha256 {cfg.recipes_sha256[:16]}")
    lines.append(f"  {'code':>5}  {'name':<12} {'H':>7} {'hp':>6} {'tol':>5}  markers")
    for r in cfg.recipes.values():
        lines.append(
            f"  {r.code:>5}  {r.name:<12} {r.height:>7g} {r.plate_thickness:>6g} "
            f"{r.tolerance:>5g}  {' '.join(r.markers.labels)}"
        )
    return lines


def run(args: argparse.Namespace) -> int:
    cfg = load_config_or_explain(args.file)
    if cfg is None:
        return 2
    errors = layout_errors(cfg)
    if errors:
        print(f"{args.file}: INVALID", file=sys.stderr)
        for error in errors:
            print(f"  {error}", file=sys.stderr)
        return 2
    print("\n".join(summary(cfg)))
    warnings = layout_warnings(cfg)
    if not cfg.recipes:
        warnings.insert(0, "recipes: none configured, so no cycle can run (every START is "
                        "refused as UNKNOWN_RECIPE): add [[recipes]] or recipes_csv")
    print(f"warnings: {len(warnings)}")
    for w in warnings:
        print(f"  - {w}")
    return 0
