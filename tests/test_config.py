"""The cell config: TOML and CSV recipe tables, error messages, cross-field checks, warnings."""

from __future__ import annotations

from pathlib import Path

import pytest

from cellctl.cli import main
from cellctl.config import (
    CellConfig,
    ConfigError,
    MarkerModel,
    PlcConfig,
    example_config_path,
    layout_warnings,
    load_config,
    parse_config,
    parse_recipes_csv,
)
from cellctl.layout import layout_symmetries

EXAMPLE = example_config_path()
RECIPES_CSV = EXAMPLE.parent / "recipes.csv"


def _example_text() -> str:
    return EXAMPLE.read_text(encoding="utf-8")


def _without_recipes(text: str) -> str:
    """The example's settings without its [[recipes]] tables (they come last)."""
    return text[: text.index("\n[[recipes]]\n") + 1]


def _write(tmp_path: Path, text: str, name: str = "cell.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _problems(path: Path, culprit: Path | None = None) -> str:
    """The ConfigError text of loading `path`; it must name `culprit` (default: `path`)."""
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.path == str(culprit or path)
    return str(info.value)


def test_example_loads_with_its_recipes_and_resolves_paths() -> None:
    cfg = load_config(EXAMPLE)
    assert sorted(cfg.recipes) == [101, 102, 103, 104, 105, 106]
    dn100 = cfg.recipes[103]
    assert (dn100.name, dn100.height, dn100.plate_thickness) == ("DN100", 150.0, 15.0)
    assert dn100.markers.markers["B"] == (100.0, 0.0, 0.0)
    assert cfg.recipes[104].offset_x == 10.0
    assert cfg.plc.port == 5020 and cfg.robot.port == 49152 and cfg.mocap.effective_port == 7010
    assert cfg.state_path == EXAMPLE.parent / "state"
    assert cfg.config_text == _example_text()
    meta = cfg.provenance()
    assert meta["config_path"] == str(EXAMPLE) and meta["config_text"] == cfg.config_text
    assert len(meta["config_sha256"]) == 64 and meta["recipes_sha256"] == cfg.recipes_sha256


def test_defaults_are_the_contracts() -> None:
    cfg = parse_config({})
    assert (cfg.plc.port, cfg.plc.unit_id, cfg.plc.baudrate, cfg.plc.parity) == (502, 1, 19200, "E")
    assert cfg.plc.watchdog == 0.5 and cfg.plc.status_base == 100
    assert cfg.robot.port == 49152 and cfg.robot.baudrate == 9600
    assert cfg.mocap.effective_port == 7010
    assert cfg.recipes == {}


def test_absolute_state_dir_is_kept(tmp_path: Path) -> None:
    text = _example_text().replace('state_dir = "state"', f'state_dir = "{tmp_path / "st"}"')
    cfg = load_config(_write(tmp_path, text))
    assert cfg.state_path == tmp_path / "st"


def test_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    text = _example_text().replace("port = 5020", "port = = 5020")
    msg = _problems(_write(tmp_path, text))
    line = next(i for i, ln in enumerate(text.splitlines(), 1) if ln.startswith("port = = "))
    assert "not valid TOML" in msg and f"(at line {line}," in msg


def test_unknown_key_is_an_error_with_a_hint(tmp_path: Path) -> None:
    text = _example_text().replace("unit_id = 1", "unit_id = 1\nwatchdgo = 0.5")
    msg = _problems(_write(tmp_path, text))
    assert "plc.watchdgo: unknown key (did you mean 'watchdog'?)" in msg


def test_recipes_csv_inside_a_section_is_explained(tmp_path: Path) -> None:
    text = _without_recipes(_example_text()) + 'recipes_csv = "recipes.csv"\n'
    msg = _problems(_write(tmp_path, text))
    assert "recording.recipes_csv: unknown key" in msg
    assert "put it before the first [section]" in msg


def test_unknown_recipe_key_names_the_entry(tmp_path: Path) -> None:
    text = _example_text().replace('name = "DN80"', 'name = "DN80"\nhieght = 1.0')
    msg = _problems(_write(tmp_path, text))
    assert "recipes[1] (code 102).hieght: unknown key (did you mean 'height'?)" in msg


def test_wrong_type_names_key_and_expectation(tmp_path: Path) -> None:
    text = _example_text().replace("port = 49152", 'port = "fast"')
    msg = _problems(_write(tmp_path, text))
    assert "robot.port: Input should be a valid integer" in msg and "'fast'" in msg


def test_bad_marker_coordinate_names_the_recipe_and_marker(tmp_path: Path) -> None:
    text = _example_text().replace("B = [80.0, 0.0, 0.0]", 'B = ["x", 0.0, 0.0]')
    msg = _problems(_write(tmp_path, text))
    assert "recipes[1] (code 102).markers.B[0]: Input should be a valid number" in msg


def test_nan_is_refused(tmp_path: Path) -> None:
    text = _example_text().replace("marker_sigma = 0.4", "marker_sigma = nan")
    assert "solver.marker_sigma: Input should be a finite number" in _problems(
        _write(tmp_path, text)
    )


def test_duplicate_codes_name_both_entries(tmp_path: Path) -> None:
    text = _example_text().replace("code = 105", "code = 102")
    msg = _problems(_write(tmp_path, text))
    assert "recipes[1] ('DN80') and recipes[4] ('DN200') both have code 102" in msg


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        (
            "x = [-600.0, 600.0]",
            "x = [600.0, -600.0]",
            "limits.x: expected [min, max] with min < max",
        ),
        ("reconnect_max = 5.0", "reconnect_max = 0.05", "plc: reconnect_min (0.1 s) must be <= "),
        ("watchdog = 0.5", "watchdog = 0.01", "plc: watchdog (0.01 s) must be longer than poll"),
        ("status_base = 100", "status_base = 2", "plc: command block 0-3 overlaps status block"),
        ("C = [0.0, 60.0, 0.0]", "C = [120.0, 0.0, 0.0]", "markers are collinear"),
        ("C = [0.0, 60.0, 0.0]", "C = [60.0, 0.5, 0.0]", "markers B and C are the same point"),
        ("C = [0.0, 60.0, 0.0]", "C = [0.0, 10.0, 0.0]", "recipe 101 (DN50): markers are nearly"),
        ("G = [0.0, 250.0, 0.0]", "G = [400.0, 0.0, 0.0]", "calibration.rod: markers are nearly"),
        ('method = "kabsch"', 'method = "simplex"', "solver.method: Input should be 'kabsch'"),
    ],
)
def test_cross_field_checks(tmp_path: Path, old: str, new: str, expected: str) -> None:
    text = _example_text()
    assert old in text
    assert expected in _problems(_write(tmp_path, text.replace(old, new, 1)))


def test_rtu_refuses_the_broadcast_unit_id(tmp_path: Path) -> None:
    text = _example_text().replace('transport = "tcp"', 'transport = "rtu"', 1)
    assert "plc: unit_id 0 is the RTU broadcast address" in _problems(
        _write(tmp_path, text.replace("unit_id = 1", "unit_id = 0", 1)))
    assert PlcConfig(transport="tcp", unit_id=0).unit_id == 0  # a TCP gateway may want it


def test_recording_keys_and_their_check(tmp_path: Path) -> None:
    rec = load_config(example_config_path()).recording
    assert (rec.split_mb, rec.split_hours, rec.keep_files, rec.keep_gb) == (512, 8.0, 500, 64.0)
    assert (rec.split_bytes, rec.keep_bytes) == (512 * 2**20, 64 * 2**30)
    text = _example_text().replace("keep_gb = 64.0", "keep_gb = 0.25", 1)
    assert "recording: keep_gb (0.25) must hold at least one file of split_mb (512 MB)" in (
        _problems(_write(tmp_path, text)))
    text = _example_text().replace("keep_files = 500", "keep_files = 0", 1)
    assert "recording.keep_files" in _problems(_write(tmp_path, text))
    assert (rec.sign_links, rec.sign_seconds) == (16, 900.0)  # the signing cadence
    text = _example_text().replace("sign_links = 16", "sign_links = 0", 1)
    assert "recording.sign_links" in _problems(_write(tmp_path, text))
    text = _example_text().replace("sign_seconds = 900.0", "sign_seconds = 0", 1)
    assert "recording.sign_seconds" in _problems(_write(tmp_path, text))


def test_paper_method_needs_the_papers_labels(tmp_path: Path) -> None:
    text = _example_text().replace('method = "kabsch"', 'method = "paper"')
    load_config(_write(tmp_path, text))  # the example uses A, B, C and D, E, F, G
    text = text.replace("C = [40.0, 170.0, 0.0]", "X = [40.0, 170.0, 0.0]")
    assert "recipe 106: solver.method 'paper' needs markers A, B, C" in _problems(
        _write(tmp_path, text)
    )


def _csv_config(tmp_path: Path, csv_text: str, sep_name: str = "recipes.csv") -> Path:
    (tmp_path / sep_name).write_bytes(csv_text.encode("utf-8"))
    return _write(tmp_path, f'recipes_csv = "{sep_name}"\n' + _without_recipes(_example_text()))


def test_csv_and_toml_tables_load_the_same_recipes(tmp_path: Path) -> None:
    from_toml = load_config(EXAMPLE)
    from_csv = load_config(_csv_config(tmp_path, RECIPES_CSV.read_text(encoding="utf-8")))
    assert from_csv.model_dump() == from_toml.model_dump()  # recipes and every other section
    assert from_csv.recipes_sha256 == from_toml.recipes_sha256
    assert from_csv.source is not None and from_csv.source.recipes_path == tmp_path / "recipes.csv"
    assert from_csv.provenance()["recipes_text"] == RECIPES_CSV.read_text(encoding="utf-8")


def test_csv_with_bom_semicolons_and_decimal_commas(tmp_path: Path) -> None:
    text = (
        "\ufeffCode;Name;Height;Plate_Thickness;tolerance;A_x;A_y;A_z;B_x;B_y;B_z;C_x;C_y;C_z\r\n"
        "7;DN 65; 95,5;11;;-70;0;0;70;0;0;0;70;0\r\n"
        ";;;;;;;;;;;;;\r\n"
    )
    table = parse_recipes_csv(text, "plant.csv")
    assert list(table) == [7]
    r = table[7]
    assert (r.name, r.height, r.plate_thickness, r.tolerance) == ("DN 65", 95.5, 11.0, 1.0)
    assert r.markers.labels == ("A", "B", "C") and r.markers.markers["C"] == (0.0, 70.0, 0.0)


def test_csv_markers_may_differ_per_row() -> None:
    text = (
        "code,name,height,plate_thickness,A_x,A_y,A_z,B_x,B_y,B_z,C_x,C_y,C_z,D_x,D_y,D_z\n"
        "1,three,100,10,-50,0,0,50,0,0,0,50,0,,,\n"
        "2,four,100,10,-50,0,0,50,0,0,0,50,0,10,20,30\n"
    )
    table = parse_recipes_csv(text)
    assert table[1].markers.labels == ("A", "B", "C")
    assert table[2].markers.labels == ("A", "B", "C", "D")


@pytest.mark.parametrize(
    ("row", "expected"),
    [
        (
            "3,DN80,abc,12,-80,0,0,80,0,0,0,80,0",
            "line 3, column 'height': expected a finite number",
        ),
        ("3,DN80,110,12,-80,0,0,80,0,0,0,80", "line 3: 12 cells, the header has 13"),
        ("3,DN80,110,12,-80,0,0,80,0,0,0,,0", "line 3, column 'C_y': expected a finite number"),
        ("3.5,DN80,110,12,-80,0,0,80,0,0,0,80,0", "line 3, column 'code': expected an integer"),
        ("3,DN80,-5,12,-80,0,0,80,0,0,0,80,0", "line 3, column 'height': Input should be greater"),
        ("3,,110,12,-80,0,0,80,0,0,0,80,0", "line 3, column 'name': empty, a value is required"),
        (
            "1,DN80,110,12,-80,0,0,80,0,0,0,80,0",
            "line 2 ('DN50') and line 3 ('DN80') both have code 1",
        ),
    ],
)
def test_bad_csv_row_names_file_line_and_column(tmp_path: Path, row: str, expected: str) -> None:
    text = (
        "code,name,height,plate_thickness,A_x,A_y,A_z,B_x,B_y,B_z,C_x,C_y,C_z\n"
        "1,DN50,80,10,-60,0,0,60,0,0,0,60,0\n" + row + "\n"
    )
    msg = _problems(_csv_config(tmp_path, text), tmp_path / "recipes.csv")
    assert msg.startswith(f"{tmp_path / 'recipes.csv'}: ") and expected in msg


def test_bad_csv_header(tmp_path: Path) -> None:
    text = "code,name,hieght,plate_thickness,A_x,A_y,A_z,B_x,B_y,B_z,C_x,C_y\n"
    msg = _problems(_csv_config(tmp_path, text), tmp_path / "recipes.csv")
    assert "line 1, column 'hieght': unknown column (did you mean 'height'?)" in msg
    assert "line 1: missing column 'height'" in msg
    assert "line 1: marker C lacks column(s) C_z" in msg


def test_csv_and_toml_recipes_together_or_missing_csv(tmp_path: Path) -> None:
    both = _write(tmp_path, 'recipes_csv = "r.csv"\n' + _example_text())
    assert "give either [[recipes]] or recipes_csv, not both" in _problems(both)
    missing = _write(tmp_path, 'recipes_csv = "nope.csv"\n' + _without_recipes(_example_text()))
    with pytest.raises(ConfigError) as info:
        load_config(missing)
    assert info.value.path == str(tmp_path / "nope.csv") and "cannot read" in str(info.value)


def test_ambiguity_warning_fires_for_symmetric_layouts_only() -> None:
    cfg = load_config(EXAMPLE)
    warnings = layout_warnings(cfg)
    flagged = {w.split(":")[0] for w in warnings}
    assert flagged == {"calibration.rod"} | {
        f"recipe {r.code} ({r.name})" for r in cfg.recipes.values() if r.code != 106
    }
    assert "A<->B" in next(w for w in warnings if w.startswith("recipe 101"))
    assert "D<->E" in next(w for w in warnings if w.startswith("calibration.rod"))


def test_symmetries_respect_tolerance_and_handedness() -> None:
    equilateral = MarkerModel.model_validate({"A": (0, 0, 0), "B": (100, 0, 0), "C": (50, 86.6, 0)})
    assert len(layout_symmetries(equilateral, 1.0)) == 5  # all relabellings of a triangle
    near = MarkerModel.model_validate({"A": (-100, 0, 0), "B": (100, 0, 0), "C": (2, 100, 0)})
    assert layout_symmetries(near, 1.0) == []  # AC and BC differ by 2.8 mm
    assert layout_symmetries(near, 3.0) == [{"A": "B", "B": "A"}]
    # a mirror image is no rigid motion: this chiral layout's only distance symmetry is one
    chiral = MarkerModel.model_validate(
        {"A": (-50, 0, 0), "B": (50, 0, 0), "C": (0, 80, 0), "D": (0, 30, 60)}
    )
    assert layout_symmetries(chiral, 1.0) == []
    flat = chiral.model_copy(update={"markers": {**chiral.markers, "D": (0.0, 30.0, 0.0)}})
    assert layout_symmetries(flat, 1.0) == [{"A": "B", "B": "A"}]


def test_recipes_from_code_agree_with_loaded(tmp_path: Path) -> None:
    loaded = load_config(EXAMPLE)
    built = CellConfig(recipes=loaded.recipes)
    assert built.recipes_sha256 == loaded.recipes_sha256
    assert built.source is None and len(built.config_sha256) == 64


def test_check_config_cli_ok(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(EXAMPLE)]) == 0
    out = capsys.readouterr().out
    assert f"{EXAMPLE}: OK" in out and "plc: modbus tcp 127.0.0.1:5020" in out
    assert "recipes: 6 in the TOML" in out and "  106  DN300" in out
    assert "warnings: 6" in out and "recipe 101 (DN50): marker layout is ambiguous" in out


def test_check_config_cli_invalid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path, _example_text().replace("port = 7010", "port = 70100"))
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert (
        f"{path}: INVALID" in err
        and "mocap.port: Input should be less than or equal to 65535" in err
    )
