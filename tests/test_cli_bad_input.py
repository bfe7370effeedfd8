"""Every subcommand against every kind of bad input a person can type: a non-zero exit,
one line on stderr that names the thing, and never a Python traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.writer import Writer

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "cell.toml"
MARKERS = ROOT / "examples" / "markers_103.jsonl"
CELLCTL = [sys.executable, "-m", "cellctl.cli"]


@pytest.fixture
def inputs(tmp_path: Path) -> dict[str, Path]:
    """One of each kind: missing, empty, directory, wrong type, foreign; a good recording."""
    (tmp_path / "empty").write_bytes(b"")
    (tmp_path / "dir").mkdir()
    (tmp_path / "wrong-type.toml").write_text(
        EXAMPLE.read_text(encoding="utf-8").replace("port = 5020", 'port = "5020"'))
    (tmp_path / "foreign").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00 not what you think \xff")
    with (tmp_path / "good.mcap").open("wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.finish()
    return {kind: tmp_path / kind for kind in ("missing", "empty", "dir", "wrong-type.toml",
                                               "foreign", "good.mcap")}


#: (command with {X} for the bad input, kinds of input it gets, what stderr must name)
CASES = [
    ("check-config {X}", ("missing", "dir", "wrong-type.toml", "foreign"), "{X}"),
    ("solve --config {X} --markers " + str(MARKERS) + " --valve 103",
     ("missing", "dir", "wrong-type.toml", "foreign"), "{X}"),
    ("solve --config " + str(EXAMPLE) + " --calibration " + str(ROOT / "examples"
     / "calibration.json") + " --markers {X} --valve 103",
     ("missing", "empty", "dir", "foreign"), "{X}"),
    ("run --config {X}", ("missing", "empty-not-toml", "dir", "wrong-type.toml", "foreign"),
     "{X}"),
    ("sim plc --config {X}", ("missing", "dir", "wrong-type.toml", "foreign"), "{X}"),
    ("sim mocap --config {X}", ("missing", "dir", "wrong-type.toml", "foreign"), "{X}"),
    ("demo --logs {X}", ("foreign", "unwritable-dir"), "{X}"),
    ("info {X}", ("missing", "empty", "dir", "foreign"), "{X}"),
    ("replay {X}", ("missing", "empty", "dir", "foreign"), "{X}"),
    ("replay {good} --json {X}", ("dir", "unwritable-file"), "{X}"),
    ("replay {good} --csv {X}", ("dir", "unwritable-file"), "{X}"),
    ("recover {X} {tmp}/copy.mcap", ("missing", "empty", "dir", "foreign"), "{X}"),
    ("recover {good} {X}", ("dir", "unwritable-file"), "{X}"),
    ("report {X} --out {tmp}/report.html", ("missing", "empty", "dir", "foreign"), "{X}"),
    ("report {good} --out {X}", ("unwritable-html",), "{X}"),
    ("export {X} --out {tmp}/cycles.csv", ("missing", "empty", "dir", "foreign"), "{X}"),
    ("export {good} --out {X}", ("unwritable-csv",), "{X}"),
]
UNWRITABLE = {"unwritable-dir": "/proc/nope", "unwritable-file": "/proc/nope/out",
              "unwritable-html": "/proc/nope/report.html", "unwritable-csv": "/proc/nope/x.csv"}


def _params() -> list[tuple[str, str, str]]:
    return [(command, kind, names) for command, kinds, names in CASES for kind in kinds]


@pytest.mark.parametrize(("command", "kind", "names"), _params(),
                         ids=[f"{c.split()[0]}-{k}" for c, k, _ in _params()])
def test_bad_input_gets_one_line_on_stderr_and_no_traceback(
        inputs: dict[str, Path], tmp_path: Path, command: str, kind: str, names: str) -> None:
    if kind == "empty-not-toml":  # an empty TOML is a valid config: give run a bad one
        bad = str(inputs["foreign"])
    else:
        bad = UNWRITABLE.get(kind) or str(inputs[kind])
    fill = {"X": bad, "good": str(inputs["good.mcap"]), "tmp": str(tmp_path)}
    args = command.format(**fill).split()
    done = subprocess.run([*CELLCTL, *args], capture_output=True, text=True, timeout=60,
                          cwd=tmp_path, env={**os.environ, "NO_COLOR": "1"})
    assert done.returncode != 0, done.stdout
    assert "Traceback" not in done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert names.format(**fill).split("/")[-1] in lines[0]


@pytest.mark.parametrize("args", [
    ["--help"], ["check-config", str(EXAMPLE)], ["solve", "--config", str(EXAMPLE), "--markers",
     str(MARKERS), "--valve", "103", "--calibration", str(ROOT / "examples/calibration.json")],
    ["sim", "robot", "--help"],
])
def test_a_broken_pipe_is_silent(args: list[str], tmp_path: Path) -> None:
    """`cellctl ... | head`: the reader went away; no traceback, nothing on stderr (a
    command's exit is 1: its output was not delivered; --help's stays argparse's 0)."""
    read, write = os.pipe()
    os.close(read)
    try:
        done = subprocess.run([*CELLCTL, *args], stdout=write, stderr=subprocess.PIPE,
                              text=True, timeout=60, cwd=tmp_path)
    finally:
        os.close(write)
    assert done.stderr == ""
    assert done.returncode == (0 if "--help" in args else 1)


def test_a_command_that_cannot_be_imported_is_an_error_not_a_missing_command(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from cellctl import cli

    monkeypatch.setitem(cli.COMMANDS, "info", ("cellctl.commands.no_such_module", "x"))
    assert cli.main(["info", "x.mcap"]) == 1
    err = capsys.readouterr().err
    assert "the info command cannot be loaded" in err and "reinstall cellctl" in err


@pytest.mark.parametrize(("args", "code"), [
    (["no-such-command"], 2), ([], 2), (["info"], 2), (["demo", "--cycles", "0"], 2),
    (["check-config", "/nonexistent.toml"], 2), (["sim", "plc", "--config", "/nope.toml"], 2),
    (["info", "/nonexistent.mcap"], 1), (["replay", "/nonexistent.mcap"], 1),
    (["sim", "--log-level", "verbose", "robot"], 2),
    (["sim", "robot", "--log-level", "verbose"], 2),
    (["replay", "x.mcap", "--since", "yesterday"], 2),
    (["sim", "robot", "--port", "99999"], 2), (["sim", "plc", "--unit-id", "999"], 2),
    (["sim", "mocap", "--dropout", "2"], 2), (["demo", "--seed", "-1"], 2),
])
def test_one_exit_code_scheme(args: list[str], code: int, tmp_path: Path) -> None:
    """2: the command line or the config is wrong; 1: the work failed (README)."""
    done = subprocess.run([*CELLCTL, *args], capture_output=True, text=True, timeout=60,
                          cwd=tmp_path)
    assert done.returncode == code, done.stderr
    assert done.stdout == "" and done.stderr and "Traceback" not in done.stderr
    if args:  # without a command, the whole help goes to stderr
        assert len(done.stderr.strip().splitlines()) == 1, done.stderr


@pytest.mark.parametrize("args", [
    ["solve", "--json", "--config", "/nonexistent.toml", "--markers", "x", "--valve", "1"],
    ["info", "--json", "/nonexistent.mcap"],
    ["replay", "/nonexistent.mcap", "--json", "-"],
])
def test_json_errors_are_json_too(args: list[str], tmp_path: Path) -> None:
    done = subprocess.run([*CELLCTL, *args], capture_output=True, text=True, timeout=60,
                          cwd=tmp_path)
    assert done.returncode != 0 and "nonexistent" in done.stderr
    (line,) = done.stdout.splitlines()
    assert "nonexistent" in json.loads(line)["error"]
