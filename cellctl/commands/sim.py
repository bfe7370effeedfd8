"""`cellctl sim plc|robot|mocap`: stand in for one machine of the cell, until Ctrl-C / SIGTERM.

Use it to try cellctl without the cell, or to test your own side of a link against
the contract (docs/contracts.md): `sim plc` is the PLC (a Modbus server with an
operator script), `sim robot` answers the robot line protocol, `sim mocap` streams
marker frames of a simulated casting and T-rod.
"""

from __future__ import annotations

import argparse
import importlib

from cellctl.logs import LOG_LEVELS, configure_logging

#: machine -> (simulator module, help line, description of `cellctl sim MACHINE --help`)
SIMULATORS: dict[str, tuple[str, str, str]] = {
    "plc": ("cellctl.sim.plc", "be the PLC: a Modbus server with the contract's registers",
            "A Modbus TCP (or RTU) server holding the PLC's registers (docs/contracts.md, "
            "section 1). Unless --no-operator, it plays the PLC program and the operator: "
            "safety bits on, CALIBRATE, then START / WELD_DONE for each weld, with the "
            "four-phase handshake. Point cellctl's [plc] section at it."),
    "robot": ("cellctl.sim.robot", "be the robot controller: the line protocol on TCP",
              "Answers cellctl's robot line protocol (docs/contracts.md, section 2) on TCP "
              "and, if asked, on a serial line: MOVE, HOME, STOP, WHERE, PING. Motions "
              "take distance / speed, so timeouts behave as on the robot. Point cellctl's "
              "[robot] section at it."),
    "mocap": ("cellctl.sim.mocap", "be the motion-capture system: marker frames of a "
              "simulated cell",
              "Streams marker frames (docs/contracts.md, section 3) of a casting at a random "
              "pose and, with --rod, of the calibration T-rod on the flange, with marker "
              "noise, stray points and dropouts on demand. The true poses are logged first "
              "(event mocap_sim_scene) so you can compare cellctl's result with them."),
}


def _log_level(parser: argparse.ArgumentParser, default: str) -> None:
    parser.add_argument("--log-level", default=default, choices=LOG_LEVELS,
                        help="how much the simulator logs (default info)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    _log_level(parser, "info")
    machines = parser.add_subparsers(dest="machine", metavar="MACHINE", required=True)
    for name, (module_name, help_text, description) in SIMULATORS.items():
        module = importlib.import_module(module_name)  # a failed import is an error (cli.py)
        sub = machines.add_parser(name, help=help_text, description=description)
        _log_level(sub, argparse.SUPPRESS)  # after the machine name too; SUPPRESS: no default
        module.add_cli(sub)
        sub.set_defaults(simulator=module)


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    result: int = args.simulator.run_cli(args)
    return result
