"""`cellctl solve` on the shipped example and on broken inputs."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from cellctl.cli import main
from cellctl.config import example_config_path
from cellctl.faults import FaultCode
from cellctl.transform import Transform

EXAMPLES = example_config_path().parent
CONFIG = EXAMPLES / "cell.toml"
MARKERS = EXAMPLES / "markers_103.jsonl"
CALIBRATION = EXAMPLES / "calibration.json"
TRUTH = Transform.from_list(json.loads((EXAMPLES / "truth.json").read_text())["motion"])


def _solve(*extra: str, markers: Path = MARKERS, config: Path = CONFIG) -> list[str]:
    return ["solve", "--config", str(config), "--markers", str(markers), "--valve", "103", *extra]


def _marker_file(tmp_path: Path, lines: list[str]) -> Path:
    path = tmp_path / "frames.jsonl"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _example_lines() -> list[str]:
    return MARKERS.read_text(encoding="utf-8").splitlines()


def test_example_solves_to_its_truth(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(_solve("--calibration", str(CALIBRATION))) == 0
    out = capsys.readouterr().out
    numbers = re.search(r"^motion TRANS\(([^)]*)\)$", out, re.M)
    assert numbers is not None
    motion = Transform.from_oat(*(float(v) for v in numbers[1].split(",")))
    dist_mm, angle_deg = motion.distance_to(TRUTH)
    assert dist_mm < 1.0 and angle_deg < 0.2
    rpy = re.search(r"^motion RPY x, y, z, roll, pitch, yaw = \(([^)]*)\)$", out, re.M)
    assert rpy is not None
    assert Transform.from_rpy(*(float(v) for v in rpy[1].split(","))).distance_to(motion)[0] < 0.01
    assert "labels A B C" in out and "10 of 10 frames used" in out
    assert "markers: OK" in out and "limits: OK" in out


def test_example_as_json_in_a_subprocess() -> None:
    cmd = [
        sys.executable,
        "-m",
        "cellctl.cli",
        *_solve("--calibration", str(CALIBRATION), "--json"),
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert doc["fault"] is None and doc["solution"]["casting"]["labels"] == ["A", "B", "C"]
    dist_mm, angle_deg = Transform.from_list(doc["solution"]["motion"]).distance_to(TRUTH)
    assert dist_mm < 1.0 and angle_deg < 0.2


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("{not json", "line 3: not JSON"),
        (
            '{"frame": 1, "t": 0.1, "markers": [[1, 2, NaN], [1, 2, 3], [4, 5, 6]]}',
            "line 3: marker 0",
        ),
        (
            '{"frame": 1, "t": 0.1, "markers": [[1, 2, null], [1, 2, 3], [4, 5, 6]]}',
            "line 3: marker 0",
        ),
        ('{"frame": 1, "markers": [[1, 2, 3]]}', "line 3: 't' must be a number"),
        ('{"frame": 1, "t": 0.1, "markers": [[1, 2]]}', "line 3: marker 0 must be [x, y, z]"),
        ('{"frame": 1, "t": 0.1, "markers": [[1e9, 0, 0]]}', "line 3: marker 0 is [1000000000.0"),
        ('{"frame": 1, "t": 0.1}', "line 3: 'markers' must be a list"),
    ],
)
def test_bad_marker_file_names_file_and_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], line: str, expected: str
) -> None:
    lines = _example_lines()
    path = _marker_file(tmp_path, [lines[0], "", line, *lines[1:]])
    code = main(_solve("--calibration", str(CALIBRATION), markers=path))
    assert code == FaultCode.MARKERS_INVALID
    err = capsys.readouterr().err
    assert err.startswith("MARKERS_INVALID: ") and f"{path} {expected}" in err


def test_empty_or_missing_marker_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = _marker_file(tmp_path, [""])
    assert main(_solve("--calibration", str(CALIBRATION), markers=empty)) == 8
    assert "no marker frames" in capsys.readouterr().err
    missing = tmp_path / "nope.jsonl"
    assert main(_solve("--calibration", str(CALIBRATION), markers=missing)) == 8
    assert f"{missing}: cannot read" in capsys.readouterr().err


def test_markers_of_another_valve_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = _solve("--calibration", str(CALIBRATION))
    args[args.index("103")] = "106"  # DN300's markers are nowhere near DN100's
    assert main(args) == FaultCode.MARKERS_INVALID
    assert capsys.readouterr().err.startswith("MARKERS_INVALID: ")


def test_out_of_limits_prints_the_refused_motion(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = CONFIG.read_text(encoding="utf-8").replace("z = [-450.0, 100.0]", "z = [-200.0, 100.0]")
    config = tmp_path / "cell.toml"
    config.write_text(text, encoding="utf-8")
    assert main(_solve("--calibration", str(CALIBRATION), config=config)) == 9
    captured = capsys.readouterr()
    assert "motion TRANS(" in captured.out
    assert "limits: REFUSED OUT_OF_LIMITS: motion z = -314.8 mm is outside limits.z" in captured.out
    assert captured.err.startswith("OUT_OF_LIMITS: ")


def test_not_calibrated_unknown_recipe_invalid_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = CONFIG.read_text(encoding="utf-8").replace('state_dir = "state"', 'state_dir = "st"')
    config = tmp_path / "cell.toml"
    config.write_text(text, encoding="utf-8")
    assert main(_solve(config=config)) == FaultCode.NOT_CALIBRATED
    assert f"NOT_CALIBRATED: {tmp_path / 'st' / 'calibration.json'}: no calibration file" in (
        capsys.readouterr().err
    )
    args = _solve("--calibration", str(CALIBRATION))
    args[args.index("103")] = "999"
    assert main(args) == FaultCode.UNKNOWN_RECIPE
    assert "valve code 999 is not in the recipe table" in capsys.readouterr().err
    config.write_text(text.replace("[tool]", "[tools]"), encoding="utf-8")
    assert main(_solve("--calibration", str(CALIBRATION), config=config)) == 2
    assert "tools: unknown key (did you mean 'tool'?)" in capsys.readouterr().err
