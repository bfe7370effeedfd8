"""Closed-loop figures (issue 12): in-process Monte Carlo, no sockets.

    python bench/closed_loop.py              # about 10 minutes on a loaded 2-core machine
    python bench/closed_loop.py --frames 50  # the tables only (about 5 minutes)
    python bench/closed_loop.py --quick      # fewer trials, about a minute

The reference cell (examples/cell.toml, every recipe) with the tool layout of
tests/test_closed_loop.py (four balls, about 250 mm across, scalene). The robot is
`cellctl.sim.robot.RobotErrorModel` with 2 mm / 0.5 deg systematic error and 0.03 mm
repeatability, a new robot (seed) per trial; the casting anywhere in the area, any
yaw, tilt <= 5 deg (bench/solver.py's `valve_poses`); every trial has a fresh
calibration (100 rod frames; the tool at home over 100 frames is the drift
reference). Per trial: the Measuring window (solver.measure_frames) solves the move
through `cellctl.solver`'s batched registration and chain; each verification window
of K frames measures the tool, and the casting pooled over the Measuring window and
this window; `cellctl.closed_loop` gives the plate error and the corrective TRANS.

Labels are known here (the markers are generated in model order): the two-body
labeller does not exist yet, and the labelling does not change a correct fit. The
noise of a window is drawn as the average of K frames (sigma / sqrt(K) per marker).

Figures: per recipe the p95 of the true final plate error (mm at the plate centre;
deg) after the first move (open loop) and after 1 and 2 corrections, beside the
floor (a perfect correction, limited only by measuring both bodies in one window);
the cell's rule at the default tolerances (fault-14 rate); the smallest window K
that meets the DN200 targets with fault 14 <= 1 % on every recipe; the drift check's
smallest bump confirmed in 99 % of cycles and its false-alarm rate over many simulated
home checks (vectorised).
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass

import numpy as np
from solver import valve_poses  # bench/solver.py (this script's directory is on sys.path)

from cellctl.closed_loop import (
    DriftModel,
    corrected_motions_batch,
    plate_errors_batch,
    plate_in_tool,
    tool_errors_batch,
)
from cellctl.config import CellConfig, Recipe, VerifyConfig, example_config_path, load_config
from cellctl.demo import DEMO_TOOL, with_tool_markers
from cellctl.registration import FloatArray, register_batch
from cellctl.sim.robot import RobotErrorModel
from cellctl.sim.scene import DEFAULT_HOME
from cellctl.solver import motions_batch, tool_target
from cellctl.transform import Transform, rotations_from_vectors

TOOL = DEMO_TOOL  # the demo's layout, about 250 mm
ROBOT = {"max_mm": 2.0, "max_deg": 0.5, "repeatability_mm": 0.03}
SIGMAS = (0.4, 0.2)
CAL_FRAMES = 100
#: DN200 targets at sigma 0.4 (issue 12)
TARGET_MM, TARGET_DEG = 0.5, 0.12


def reference_cell(frames: int) -> CellConfig:
    base = with_tool_markers(load_config(example_config_path()), TOOL)
    verify = base.verify.model_copy(update={"frames": frames})
    return base.model_copy(update={"verify": verify})


def seen(rng: np.random.Generator, model: FloatArray, rot: FloatArray, trans: FloatArray,
         sigma: float, frames: int | FloatArray) -> FloatArray:  # fmt: skip
    """Markers (B, M, 3) of bodies at (rot, trans), averaged over `frames` noisy frames."""
    truth = np.einsum("bij,mj->bmi", rot, model) + trans[:, None, :]
    k = np.asarray(frames, dtype=float).reshape(-1, 1, 1)
    return np.asarray(truth + rng.normal(0.0, 1.0, truth.shape) * sigma / np.sqrt(k))


def compose(ra: FloatArray, ta: FloatArray, rb: FloatArray, tb: FloatArray
            ) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    return ra @ rb, np.einsum("...ij,...j->...i", ra, tb) + ta


def robots_reach(robots: list[RobotErrorModel], rot: FloatArray, trans: FloatArray,
                 rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    """Where each trial's robot really takes the tool when commanded (rot, trans)."""
    out = [robot.reached(Transform(r, t), rng) for robot, r, t in zip(robots, rot, trans,
                                                                    strict=True)]  # fmt: skip
    return np.array([p.rotation for p in out]), np.array([p.translation for p in out])


@dataclass
class Trials:
    """Per trial (rows) and window (columns 0..2): true and measured plate errors."""

    true_mm: FloatArray
    true_deg: FloatArray
    meas_mm: FloatArray
    meas_deg: FloatArray
    floor_mm: FloatArray
    floor_deg: FloatArray


def run_recipe(rng: np.random.Generator, cfg: CellConfig, recipe: Recipe, sigma: float,
               trials: int, windows: int = 3) -> Trials:  # fmt: skip
    k, k_meas = cfg.verify.frames, cfg.solver.measure_frames
    home_r = np.broadcast_to(DEFAULT_HOME.rotation, (trials, 3, 3))
    home_t = np.broadcast_to(DEFAULT_HOME.translation, (trials, 3))
    rod = cfg.calibration.rod.points()
    assert cfg.tool.markers is not None
    tool = cfg.tool.markers.points()
    valve = recipe.markers.points()
    t_vr, t_rp = tool_target(recipe, cfg.tool), plate_in_tool(recipe, cfg.tool)
    # a fresh calibration per trial
    r_cal, t_cal, _ = register_batch(rod, seen(rng, rod, home_r, home_t, sigma, CAL_FRAMES))
    r_v, o_v = valve_poses(rng, trials)
    measuring = seen(rng, valve, r_v, o_v, sigma, k_meas)
    r_cv, t_cv, _ = register_batch(valve, measuring)
    cmd_r, cmd_t = motions_batch(r_cal, t_cal, r_cv, t_cv, t_vr)
    robots = [RobotErrorModel(seed=int(s), **ROBOT)  # type: ignore[arg-type]
              for s in rng.integers(0, 2**31, trials)]  # fmt: skip
    out = {key: np.zeros((trials, windows)) for key in ("tm", "td", "mm", "md")}
    for w in range(windows):
        act_r, act_t = robots_reach(robots, cmd_r, cmd_t, rng)
        tool_r, tool_t = compose(home_r, home_t, act_r, act_t)  # where the tool is, in {C}
        e_r, e_t = tool_errors_batch(tool_r, tool_t, r_v, o_v, t_vr)  # the truth
        out["tm"][:, w], out["td"][:, w] = plate_errors_batch(e_r, e_t, t_rp)
        # the verification window: the tool from K frames, the casting pooled
        r_ct, t_ct, _ = register_batch(tool, seen(rng, tool, tool_r, tool_t, sigma, k))
        pooled = (k_meas * measuring + k * seen(rng, valve, r_v, o_v, sigma, k)) / (k_meas + k)
        r_pv, t_pv, _ = register_batch(valve, pooled)
        m_r, m_t = tool_errors_batch(r_ct, t_ct, r_pv, t_pv, t_vr)
        out["mm"][:, w], out["md"][:, w] = plate_errors_batch(m_r, m_t, t_rp)
        cmd_r, cmd_t = corrected_motions_batch(cmd_r, cmd_t, m_r, m_t)
    # the floor: the same window's measurement of a tool exactly on target
    on_r, on_t = compose(r_v, o_v, np.broadcast_to(t_vr.rotation, (trials, 3, 3)),
                         np.broadcast_to(t_vr.translation, (trials, 3)))  # fmt: skip
    r_ct, t_ct, _ = register_batch(tool, seen(rng, tool, on_r, on_t, sigma, k))
    pooled = (k_meas * seen(rng, valve, r_v, o_v, sigma, k_meas)
              + k * seen(rng, valve, r_v, o_v, sigma, k)) / (k_meas + k)  # fmt: skip
    r_pv, t_pv, _ = register_batch(valve, pooled)
    f_mm, f_deg = plate_errors_batch(*tool_errors_batch(r_ct, t_ct, r_pv, t_pv, t_vr), t_rp)
    return Trials(out["tm"], out["td"], out["mm"], out["md"], f_mm, f_deg)


def cell_rule(t: Trials, cfg: CellConfig, recipe: Recipe) -> tuple[FloatArray, FloatArray,
                                                                    FloatArray]:  # fmt: skip
    """The cell's rule: in position at the first window within tolerance; fault 14 when
    still outside after max_corrections, or when a correction would exceed its bounds.
    Returns (in position, true mm, true deg) per trial."""
    tol_mm, tol_deg = cfg.verify.tolerance_for(recipe)
    v = cfg.verify
    n = t.true_mm.shape[0]
    done = np.zeros(n, dtype=bool)
    ok = np.zeros(n, dtype=bool)
    mm, deg = np.full(n, np.nan), np.full(n, np.nan)
    for w in range(v.max_corrections + 1):
        inside = ~done & (t.meas_mm[:, w] <= tol_mm) & (t.meas_deg[:, w] <= tol_deg)
        ok |= inside
        mm[inside], deg[inside] = t.true_mm[inside, w], t.true_deg[inside, w]
        done |= inside
        done |= (t.meas_mm[:, w] > v.max_correction_mm) | (t.meas_deg[:, w] > v.max_correction_deg)
    return ok, mm, deg


def p95(x: FloatArray) -> float:
    return float(np.nanpercentile(x, 95))


def accuracy_table(rng: np.random.Generator, k: int, trials: int) -> None:
    cfg = reference_cell(k)
    print(f"\nplate error against the truth, p95 mm ; deg, K = {k} verification frames, "
          f"{trials} trials a cell (forced corrections)")  # fmt: skip
    print(f"{'recipe':8}{'sigma':>6}{'open loop':>17}{'1 correction':>17}{'2 corrections':>17}"
          f"{'floor':>17}{'2c/floor':>11}   rule: fault 14, p95 in position")  # fmt: skip
    for sigma in SIGMAS:
        for recipe in cfg.recipes.values():
            t = run_recipe(rng, cfg, recipe, sigma, trials)
            cols = [(p95(t.true_mm[:, w]), p95(t.true_deg[:, w])) for w in range(3)]
            floor = (p95(t.floor_mm), p95(t.floor_deg))
            ratio = (cols[2][0] / floor[0], cols[2][1] / floor[1])
            ok, mm, deg = cell_rule(t, cfg, recipe)
            figures = "".join(f"{a:9.2f} ;{b:6.3f}" for a, b in cols)
            print(f"{recipe.name:8}{sigma:6.1f}{figures}"
                  f"{floor[0]:9.2f} ;{floor[1]:6.3f}{ratio[0]:6.2f};{ratio[1]:4.2f}"
                  f"   {100 * (1 - ok.mean()):5.2f} %  {p95(mm):5.2f} ;{p95(deg):6.3f}")


def choose_window(rng: np.random.Generator, trials: int) -> None:
    """The smallest K for which, at sigma 0.4 and the default tolerances, DN200 meets its
    targets over the cycles in position and no recipe faults 14 in more than 1 %."""
    print(f"\nsigma 0.4: the window K against the targets (DN200 p95 <= {TARGET_MM} mm and "
          f"<= {TARGET_DEG} deg in position; fault 14 <= 1 % on every recipe), {trials} "
          "trials a recipe")  # fmt: skip
    chosen = 0
    for k in (10, 20, 30, 40, 50, 60):
        cfg = reference_cell(k)
        worst, dn200 = 0.0, (math.nan, math.nan)
        for recipe in cfg.recipes.values():
            ok, mm, deg = cell_rule(run_recipe(rng, cfg, recipe, 0.4, trials), cfg, recipe)
            worst = max(worst, 1.0 - float(ok.mean()))
            if recipe.name == "DN200":
                dn200 = (p95(mm), p95(deg))
        meets = dn200[0] <= TARGET_MM and dn200[1] <= TARGET_DEG and worst <= 0.01
        print(f"  K = {k:3}: DN200 in position {dn200[0]:.2f} mm ; {dn200[1]:.3f} deg, worst "
              f"fault-14 rate {100 * worst:.1f} %   {'meets' if meets else '-'}")  # fmt: skip
        if meets and not chosen:
            chosen = k
    print(f"  smallest K that meets them: {chosen or 'none'}; the tables below use "
          f"verify.frames (default {VerifyConfig().frames}) unless --frames says otherwise")


def drift_looks(rng: np.random.Generator, cfg: CellConfig, sigma: float, n: int,
                bump: tuple[FloatArray, FloatArray] | None = None) -> FloatArray:  # fmt: skip
    """Statistics (n, 2) of two looks at home against a fresh calibration's reference,
    after a camera bump `(R (n,3,3), t (n,3))` of {C} about the tool at home, or none."""
    assert cfg.tool.markers is not None
    tool = cfg.tool.markers.points()
    k, rep = cfg.verify.frames, cfg.verify.repeatability_mm
    model = DriftModel.for_layout(tool, sigma, k, CAL_FRAMES, rep)
    home_r = np.broadcast_to(DEFAULT_HOME.rotation, (n, 3, 3))
    home_t = np.broadcast_to(DEFAULT_HOME.translation, (n, 3))
    # the robot at home at calibration and now: repeatability at the tool origin
    ref_t = home_t + np.einsum("nij,nj->ni", home_r, rng.normal(0.0, rep, (n, 3)))
    now_t = home_t + np.einsum("nij,nj->ni", home_r, rng.normal(0.0, rep, (n, 3)))
    now_r = home_r
    if bump is not None:  # {C} moved: a rotation about the tool at home, then a shift
        b_r, b_t = bump
        now_r = b_r @ home_r
        now_t = np.einsum("nij,nj->ni", b_r, now_t - home_t) + home_t + b_t
    r_ref, t_ref, _ = register_batch(tool, seen(rng, tool, home_r, ref_t, sigma, CAL_FRAMES))
    stats = np.empty((n, 2))
    for look in range(2):  # the robot holds still between the looks
        r_now, t_now, _ = register_batch(tool, seen(rng, tool, now_r, now_t, sigma, k))
        r_d = np.swapaxes(r_ref, -1, -2) @ r_now
        t_d = np.einsum("nji,nj->ni", r_ref, t_now - t_ref)
        stats[:, look] = model.statistics_batch(r_d, t_d)
    return stats


def random_units(rng: np.random.Generator, n: int) -> FloatArray:
    v = rng.normal(size=(n, 3))
    return np.asarray(v / np.linalg.norm(v, axis=1, keepdims=True))


def drift_figures(rng: np.random.Generator, k: int, checks: int, per_size: int) -> None:
    cfg = reference_cell(k)
    assert cfg.tool.markers is not None
    model = DriftModel.for_layout(cfg.tool.markers.points(), 0.4, k, CAL_FRAMES,
                                  cfg.verify.repeatability_mm)  # fmt: skip
    print(f"\ndrift check at home, K = {k}, sigma 0.4, reference {CAL_FRAMES} frames, "
          f"repeatability {cfg.verify.repeatability_mm} mm: alarm chi2 > {model.alarm:.1f} "
          f"(6 dof, 1e-5), warning > {model.warning:.1f} (1e-3); a pure shift reaches the "
          f"alarm at {model.alarm_translation_mm():.2f} mm along the least-seen axis")  # fmt: skip
    alarms = confirmed = warnings = 0
    done = 0
    while done < checks:
        n = min(200_000, checks - done)
        s = drift_looks(rng, cfg, 0.4, n)
        alarms += int((s[:, 0] > model.alarm).sum())
        confirmed += int(((s[:, 0] > model.alarm) & (s[:, 1] > model.alarm)).sum())
        warnings += int(((s[:, 0] > model.warning) & (s[:, 0] <= model.alarm)).sum())
        done += n
    print(f"  no bump, {checks:,} home checks: first look above the alarm {alarms} "
          f"({alarms / checks:.1e}), confirmed by the second look {confirmed} "
          f"({confirmed / checks:.1e}); warnings {warnings / checks:.1e}")  # fmt: skip
    for kind in ("shift", "turn"):
        found = None
        step = 0.05 if kind == "shift" else 0.005
        for size in np.arange(step, 60 * step, step):
            u = random_units(rng, per_size)
            if kind == "shift":
                bump = (np.broadcast_to(np.eye(3), (per_size, 3, 3)), u * size)
            else:
                bump = (rotations_from_vectors(u * math.radians(size)), np.zeros((per_size, 3)))
            s = drift_looks(rng, cfg, 0.4, per_size, bump)
            rate = float(((s[:, 0] > model.alarm) & (s[:, 1] > model.alarm)).mean())
            if rate >= 0.99:
                found = (size, rate)
                break
        unit = "mm" if kind == "shift" else "deg"
        what = "camera shift" if kind == "shift" else "camera turn about the tool at home"
        if found is None:
            print(f"  {what}: not confirmed in 99 % within the scanned sizes")
        else:
            print(f"  smallest {what} confirmed in >= 99 % of cycles (random direction, "
                  f"{per_size} cycles a size): {found[0]:.3g} {unit} ({100 * found[1]:.1f} %)")


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer trials")
    parser.add_argument("--seed", type=int, default=12)
    parser.add_argument("--frames", type=int,
                        help="the window of the tables (default verify.frames); skips the choice")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    trials = 1000 if args.quick else 4000
    if args.frames is None:
        choose_window(rng, trials)
    k = args.frames or VerifyConfig().frames
    accuracy_table(rng, k, trials)
    drift_figures(rng, k, 200_000 if args.quick else 1_000_000, 2000 if args.quick else 5000)
    print(f"\n(bench took {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
