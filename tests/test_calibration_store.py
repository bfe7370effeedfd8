"""The calibration file: round trip, atomic replace, and every way a file means 'not calibrated'."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cellctl import calibration_store
from cellctl.calibration_store import (
    calibration_path,
    load_calibration,
    save_calibration,
    write_atomic,
)
from cellctl.config import CellConfig, example_config_path, load_config
from cellctl.faults import CellFault, FaultCode
from cellctl.solver import Calibration, calibrate
from cellctl.transform import Transform


@pytest.fixture(scope="module")
def cfg() -> CellConfig:
    return load_config(example_config_path())


@pytest.fixture(scope="module")
def calibration(cfg: CellConfig) -> Calibration:
    rng = np.random.default_rng(7)
    pose = Transform.from_rpy(1500.0, 800.0, 500.0, 0.5, -0.3, 30.0)
    rod = cfg.calibration.rod.points()
    frames = [pose.apply(rod) + rng.normal(0.0, 0.4, rod.shape) for _ in range(100)]
    return calibrate(frames, cfg)


def _doc(path: Path) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    return doc


def _rewrite(path: Path, doc: dict[str, Any], fix_checksum: bool) -> None:
    if fix_checksum:
        doc["sha256"] = calibration_store._checksum(doc["calibration"])
    path.write_text(json.dumps(doc), encoding="utf-8")


def test_path_is_in_the_state_dir_next_to_the_config(cfg: CellConfig) -> None:
    assert calibration_path(cfg) == example_config_path().parent / "state" / "calibration.json"


def test_round_trip(tmp_path: Path, cfg: CellConfig, calibration: Calibration) -> None:
    path = tmp_path / "state" / "calibration.json"  # the state dir is created
    save_calibration(calibration, path)
    loaded, reason = load_calibration(path, cfg)
    assert reason == "" and loaded is not None
    assert loaded.to_dict() == calibration.to_dict()
    assert np.array_equal(loaded.T_C_R0.matrix(), calibration.T_C_R0.matrix())
    assert sorted(os.listdir(path.parent)) == ["calibration.json"]  # no temp file left
    assert _doc(path)["format"] == "cellctl-calibration"


def test_missing_file(tmp_path: Path, cfg: CellConfig) -> None:
    loaded, reason = load_calibration(tmp_path / "calibration.json", cfg)
    assert loaded is None and "no calibration file" in reason and str(tmp_path) in reason


@pytest.mark.parametrize("content", [b"", b'{"format": "cellctl-calibration", "vers', b"\xff\xfe"])
def test_corrupt_file(tmp_path: Path, cfg: CellConfig, content: bytes) -> None:
    path = tmp_path / "calibration.json"
    path.write_bytes(content)
    loaded, reason = load_calibration(path, cfg)
    assert loaded is None and reason.startswith(f"{path}: corrupt, not JSON")


def test_other_json_is_not_a_calibration(tmp_path: Path, cfg: CellConfig) -> None:
    path = tmp_path / "calibration.json"
    path.write_text("[1, 2, 3]", encoding="utf-8")
    assert "not a cellctl calibration file" in load_calibration(path, cfg)[1]


def test_hand_edit_fails_the_checksum(
    tmp_path: Path, cfg: CellConfig, calibration: Calibration
) -> None:
    path = tmp_path / "calibration.json"
    save_calibration(calibration, path)
    doc = _doc(path)
    doc["calibration"]["T_C_R0"][0][3] += 5.0  # someone "corrects" x by 5 mm
    _rewrite(path, doc, fix_checksum=False)
    loaded, reason = load_calibration(path, cfg)
    assert loaded is None and "checksum mismatch" in reason


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda c: c.pop("rms_mm"), "invalid: calibration: missing keys ['rms_mm']"),
        (lambda c: c["T_C_R0"][0].__setitem__(0, 2.0), "invalid: calibration T_C_R0: rotation"),
        (lambda c: c.__setitem__("frames_used", 0), "invalid: calibration frames_used"),
    ],
)
def test_failed_validation(
    tmp_path: Path, cfg: CellConfig, calibration: Calibration, edit: Any, expected: str
) -> None:
    path = tmp_path / "calibration.json"
    save_calibration(calibration, path)
    doc = _doc(path)
    edit(doc["calibration"])
    _rewrite(path, doc, fix_checksum=True)
    loaded, reason = load_calibration(path, cfg)
    assert loaded is None and expected in reason


def test_rms_above_the_configs_limit(
    tmp_path: Path, cfg: CellConfig, calibration: Calibration
) -> None:
    path = tmp_path / "calibration.json"
    save_calibration(calibration, path)
    strict = cfg.model_copy(
        update={"calibration": cfg.calibration.model_copy(update={"max_rms_mm": 0.01})}
    )
    loaded, reason = load_calibration(path, strict)
    assert loaded is None and "exceeds calibration.max_rms_mm 0.01" in reason


def test_mismatched_rod_or_method(
    tmp_path: Path, cfg: CellConfig, calibration: Calibration
) -> None:
    path = tmp_path / "calibration.json"
    save_calibration(calibration, path)
    markers = dict(cfg.calibration.rod.markers) | {"G": (0.0, 260.0, 0.0)}
    rod = cfg.calibration.rod.model_copy(update={"markers": markers})
    other_rod = cfg.model_copy(
        update={"calibration": cfg.calibration.model_copy(update={"rod": rod})}
    )
    other_method = cfg.model_copy(
        update={"solver": cfg.solver.model_copy(update={"method": "paper"})}
    )
    for other in (other_rod, other_method):
        loaded, reason = load_calibration(path, other)
        assert loaded is None and "mismatched" in reason and "recalibrate" in reason
    assert load_calibration(path, cfg)[0] is not None


def test_failure_mid_write_keeps_the_old_file(
    tmp_path: Path, cfg: CellConfig, calibration: Calibration, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "calibration.json"
    save_calibration(calibration, path)
    before = path.read_bytes()
    real_write = os.write

    def disk_full(fd: int, data: Any) -> int:
        real_write(fd, bytes(data[: len(data) // 2]))
        raise OSError(errno.ENOSPC, "No space left on device")

    newer = Calibration.from_dict(calibration.to_dict() | {"created": "2030-01-01T00:00:00+00:00"})
    with monkeypatch.context() as m:
        m.setattr(os, "write", disk_full)
        with pytest.raises(CellFault, match=r"cannot save the calibration \(No space left") as info:
            save_calibration(newer, path)
    assert info.value.code == FaultCode.INTERNAL and str(path) in info.value.reason
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["calibration.json"]
    assert load_calibration(path, cfg)[0] is not None


def test_write_atomic_replaces_in_one_step(tmp_path: Path) -> None:
    path = tmp_path / "f.json"
    write_atomic(path, b"old")
    inode = path.stat().st_ino
    write_atomic(path, b"new" * 100_000)
    assert path.read_bytes() == b"new" * 100_000
    assert path.stat().st_ino != inode  # a new file renamed over the old, not rewritten
    assert oct(path.stat().st_mode & 0o777) == "0o644"
