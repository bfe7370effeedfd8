"""`cellctl` command line: each subcommand lives in its own module under cellctl.commands.

A command module exposes `add_arguments(parser)` and `run(args) -> int` (the exit code).
Only the module of the command being run is imported, so `cellctl --help` and
`--version` do not pay for numpy, pymodbus or pydantic; a module that fails to import
is reported as an error, never left out of the command list.

Exit codes, the same for every command (README, "Exit codes"): 0 done, 1 the work
failed (a cycle, a damaged or unreadable file, a link), 2 the command line or the cell
config is wrong, 130 / 143 stopped by Ctrl-C / SIGTERM (`run` and `sim`, which run until
stopped, end with 0); `solve` exits with the fault code of a refused cycle. Errors go
to stderr, one line each, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import NoReturn

from cellctl import __version__

#: command name -> (module, one-line help), in the order `cellctl --help` lists them
COMMANDS: dict[str, tuple[str, str]] = {
    "check-config": ("cellctl.commands.check_config",
                     "validate a cell config file and print a summary"),
    "solve": ("cellctl.commands.solve", "solve one cycle offline from a file of marker frames"),
    "run": ("cellctl.commands.run", "run the cell controller (the service)"),
    "demo": ("cellctl.commands.demo", "run a simulated cell: calibration and cycles"),
    "sim": ("cellctl.commands.sim", "run a simulator of one machine of the cell (PLC, robot, "
            "motion capture)"),
    "replay": ("cellctl.commands.replay", "audit and re-verify recorded cycles"),
    "info": ("cellctl.commands.info", "summarise recordings (span, cycles, faults)"),
    "recover": ("cellctl.commands.recover", "copy what a damaged recording holds"),
    "report": ("cellctl.commands.report", "write an audit report with charts (one HTML file)"),
    "export": ("cellctl.commands.export", "write the audit as a table (Parquet or CSV)"),
}

#: exit codes (README, "Exit codes")
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_SIGINT = 130
#: set to see the traceback of an unexpected error instead of the one-line message
DEBUG_ENV = "CELLCTL_TRACEBACK"


class _Parser(argparse.ArgumentParser):
    """argparse with a usage error on one line that says where to look (exit 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


class CommandUnavailable(Exception):
    """A command module that cannot be imported (a broken or partial install)."""


def _import(name: str) -> ModuleType:
    module_name = COMMANDS[name][0]
    try:
        return importlib.import_module(module_name)
    except ImportError as err:
        raise CommandUnavailable(
            f"the {name} command cannot be loaded ({type(err).__name__}: {err}); "
            "the installation is broken: reinstall cellctl") from err


def _chosen(argv: Sequence[str]) -> str | None:
    """The command named on the command line (the first word that is not an option)."""
    for word in argv:
        if not word.startswith("-"):
            return word if word in COMMANDS else None
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the command chosen in `argv` gets its arguments (and its import).
    `argv=None` builds every command (for the tests and the docs)."""
    parser = _Parser(
        prog="cellctl", description="Controller of the valve-positioning robot cell.",
        epilog="Exit codes: 0 done, 1 failed, 2 bad command line or config, 130 Ctrl-C; "
               "`cellctl COMMAND --help` for each command.")
    parser.add_argument("--version", action="version", version=f"cellctl {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = _chosen(argv) if argv is not None else None
    for name, (_, help_text) in COMMANDS.items():
        if argv is not None and name != chosen:
            subparsers.add_parser(name, help=help_text)  # listed, not loaded
            continue
        module = _import(name)
        sub = subparsers.add_parser(name, help=help_text, description=module.__doc__,
                                    formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(sub)
        sub.set_defaults(func=module.run)
    return parser


def _silence_stdout() -> None:
    """After EPIPE (`cellctl ... | head`): point stdout at /dev/null so the interpreter's
    final flush does not fail again (the recipe of the Python docs, "Note on SIGPIPE")."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


def main(argv: Sequence[str] | None = None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser(words)
        try:
            args = parser.parse_args(words)
        except SystemExit:  # --help, --version, a usage error: argparse's exit
            sys.stdout.flush()  # here, so that EPIPE is caught below, not at exit
            raise
        if not getattr(args, "func", None):
            parser.print_help(sys.stderr)
            return EXIT_USAGE
        result: int = args.func(args)
        sys.stdout.flush()
        return result
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print("cellctl: interrupted (Ctrl-C)", file=sys.stderr)
        return EXIT_SIGINT
    except CommandUnavailable as err:
        print(f"cellctl: {err}", file=sys.stderr)
        return EXIT_FAILURE
    except OSError as err:  # a file or socket the command could not use
        where = f"{err.filename}: " if err.filename else ""
        print(f"cellctl: {where}{err.strerror or err}", file=sys.stderr)
        return EXIT_FAILURE
    except Exception as err:
        if os.environ.get(DEBUG_ENV):
            raise
        print(f"cellctl: internal error, {type(err).__name__}: {err} (please report it; "
              f"{DEBUG_ENV}=1 shows the traceback)", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
