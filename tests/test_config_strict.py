"""Strict types in the cell config, and what check-config refuses or warns about."""

from __future__ import annotations

from pathlib import Path

import pytest

from cellctl.cli import main
from cellctl.config import ConfigError, load_config

RECIPE = """
[[recipes]]
code = 7
name = "V7"
height = 100.0
plate_thickness = 10.0
markers = {{ A = [0.0, 0.0, 0.0], B = [150.0, 0.0, 0.0], C = {c} }}
"""
SCALENE = "[40.0, 170.0, 0.0]"
EQUILATERAL = "[75.0, 129.9038, 0.0]"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "cell.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(("text", "key", "says"), [
    ("[plc]\nunit_id = true", "plc.unit_id", "valid integer (got true, a boolean)"),
    ('[plc]\nport = "5020"', "plc.port", "valid integer (got '5020', a string: write the "
                                         "number without quotes)"),
    ('[plc]\nwatchdog = "0.5"', "plc.watchdog", "valid number (got '0.5', a string"),
    (RECIPE.format(c=SCALENE).replace("code = 7", 'code = "7"'), "recipes[0].code",
     "valid integer (got '7', a string"),
    ("[cell]\nname = 5", "cell.name", "valid string (got 5, a number)"),
    ("plc = 3", "plc", "Input should be a table (got 3, a number)"),
    ("[limits]\nx = [1.0, 2.0, 3.0]", "limits.x", "expected an array of 2, got [1.0, 2.0, 3.0]"),
])
def test_a_value_of_the_wrong_type_is_refused_naming_key_and_type(
        tmp_path: Path, text: str, key: str, says: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(_write(tmp_path, text))
    assert says in err.value.problems[0] and err.value.problems[0].startswith(f"{key}: ")


def test_an_integer_is_still_a_number(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, "[plc]\nwatchdog = 1\n[limits]\nx = [-5, 5]"))
    assert cfg.plc.watchdog == 1.0 and cfg.limits.x == (-5, 5)


@pytest.mark.parametrize("text", ["", "[plc]\nport = 5020\n"])
def test_check_config_warns_that_a_cell_without_recipes_runs_no_cycle(
        tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(_write(tmp_path, text))]) == 0
    assert "recipes: none configured, so no cycle can run" in capsys.readouterr().out


def test_check_config_refuses_a_layout_the_up_prior_cannot_resolve(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(_write(tmp_path, RECIPE.format(c=EQUILATERAL)))]) == 2
    out = capsys.readouterr()
    assert "INVALID" in out.err and "recipe 7 (V7): marker layout cannot be labelled" in out.err
    assert "A->B->C->A" in out.err and out.out == ""
    assert main(["check-config", str(_write(tmp_path, RECIPE.format(c=SCALENE)))]) == 0
