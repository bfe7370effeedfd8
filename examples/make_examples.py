"""Write the reference cell's example files from a known truth (outputs are committed).

    python examples/make_examples.py

- recipes.csv: the recipe table of cell.toml, as a plant's spreadsheet would export it;
- calibration.json: a calibration computed by the solver from 100 noisy T-rod frames;
- markers_103.jsonl: 10 noisy frames of valve 103 (DN100), contract mocap format,
  markers shuffled, one stray reflection;
- truth.json: the true poses and the true motion, which `cellctl solve` must match.

Deterministic (fixed seed): running it again gives the same files, except that a
change of the solver or the config changes calibration.json accordingly.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np

from cellctl.calibration_store import save_calibration
from cellctl.config import CSV_COLUMNS, CellConfig, load_config
from cellctl.solver import calibrate, tool_target
from cellctl.transform import Transform

HERE = Path(__file__).resolve().parent
SEED = 2026
VALVE = 103
#: the casting area's centre in the camera frame {C} (mm)
AREA = np.array([1200.0, 800.0, 0.0])
#: home: 300 mm aside and 500 mm above the casting area, tool z up, yawed 30 degrees
T_C_R0 = Transform.from_rpy(*(AREA + np.array([300.0, 0.0, 500.0])), roll=1.0, pitch=-0.5, yaw=30.0)
#: the casting: 60 mm / -40 mm off the area centre, yaw 25 degrees, tilted ~2 degrees
T_C_V = Transform.from_rpy(*(AREA + np.array([60.0, -40.0, 0.0])), roll=2.0, pitch=-1.5, yaw=25.0)


def write_recipes_csv(cfg: CellConfig, path: Path) -> None:
    labels = sorted({label for r in cfg.recipes.values() for label in r.markers.labels})
    rows = [r.model_dump() for r in cfg.recipes.values()]
    # an optional column no recipe sets (None: the default) is left out, as a plant's would be
    columns = [c for c in CSV_COLUMNS if any(fields[c] is not None for fields in rows)]
    with path.open("w", newline="", encoding="utf-8") as f:
        out = csv.writer(f, lineterminator="\n")
        out.writerow([*columns, *(f"{label}_{a}" for label in labels for a in "xyz")])
        for r, fields in zip(cfg.recipes.values(), rows, strict=True):
            row = ["" if v is None else v if isinstance(v, str) else f"{v:g}"
                   for v in (fields[c] for c in columns)]  # fmt: skip
            for label in labels:
                point = r.markers.markers.get(label)
                row += [f"{v:g}" for v in point] if point else ["", "", ""]
            out.writerow(row)


def noisy_frames(
    model: np.ndarray, pose: Transform, n: int, sigma: float, rng: np.random.Generator
) -> list[np.ndarray]:
    """`n` frames of the model's markers seen at `pose`, noise `sigma` per axis, shuffled."""
    frames = []
    for _ in range(n):
        points = pose.apply(model) + rng.normal(0.0, sigma, model.shape)
        frames.append(points[rng.permutation(len(points))])
    return frames


def main() -> None:
    cfg = load_config(HERE / "cell.toml")
    rng = np.random.default_rng(SEED)
    sigma = cfg.solver.marker_sigma
    write_recipes_csv(cfg, HERE / "recipes.csv")

    rod = cfg.calibration.rod.points()
    rod_frames = noisy_frames(rod, T_C_R0, cfg.solver.calibration_frames, sigma, rng)
    calibration = dataclasses.replace(
        calibrate(rod_frames, cfg), created="2026-01-05T08:00:00+00:00"
    )
    save_calibration(calibration, HERE / "calibration.json")

    recipe = cfg.recipes[VALVE]
    frames = noisy_frames(recipe.markers.points(), T_C_V, cfg.solver.measure_frames, sigma, rng)
    frames[4] = np.vstack([frames[4], AREA + np.array([400.0, 350.0, 80.0])])  # a stray reflection
    with (HERE / f"markers_{VALVE}.jsonl").open("w", encoding="utf-8") as f:
        for i, points in enumerate(frames):
            markers = [[round(float(v), 3) for v in p] for p in points]
            f.write(
                json.dumps({"frame": 5000 + i, "t": round(50.0 + i / 100, 3), "markers": markers})
            )
            f.write("\n")

    motion = T_C_R0.inverse() @ T_C_V @ tool_target(recipe, cfg.tool)
    truth = {
        "valve": VALVE,
        "seed": SEED,
        "marker_sigma_mm": sigma,
        "T_C_R0": T_C_R0.to_list(),
        "T_C_V": T_C_V.to_list(),
        "motion": motion.to_list(),
        "oat": motion.to_oat()._asdict(),
        "rpy": motion.to_rpy()._asdict(),
    }
    (HERE / "truth.json").write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
    print(f"motion {motion!r}")


if __name__ == "__main__":
    main()
