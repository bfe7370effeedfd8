"""Solver figures: speed of a cycle solve, batch re-solve rate, and the accuracy table.

    python bench/solver.py            # about a minute on 2 cores
    python bench/solver.py --quick    # fewer trials, a few seconds

Accuracy is Monte Carlo at the geometry of docs/solver.md ("Accuracy"): valve
markers A, B = (-/+150, 0, 0), C = (0, 150, 0); rod D, E = (-/+100, 0, 0),
F = (0, 50, 0), G = (0, 250, 0); the valve anywhere within +/-150 mm, any yaw,
tilt <= 5 deg; home 500 mm above and 300 mm aside; H = 200, hp = hf = 40 mm; a
perfect robot. Both the rod (calibration) and the valve are measured with noise
sigma per axis, averaged over K frames. OO' is where the plate's laser cross
lands on the valve's top plane vs where it should (`cross_point_errors`); the
rotation error is the angle between the plate's actual and target orientation.
The table uses the batched registration and chain (`register_batch`,
`motions_batch`) on labelled markers; a cross-check runs the full per-cycle path
(unlabelled, shuffled frames with a stray) on a subset.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from cellctl.config import CellConfig, example_config_path, load_config
from cellctl.faults import CellFault
from cellctl.labelling import FALSE_DROP_RATE
from cellctl.registration import Method
from cellctl.solver import (
    calibrate,
    cross_point_errors,
    motions_batch,
    register_batch,
    resolve_batch,
    solve_cycle,
    solve_cycles,
    tool_target,
)
from cellctl.transform import Transform

VALVE = {"A": (-150.0, 0.0, 0.0), "B": (150.0, 0.0, 0.0), "C": (0.0, 150.0, 0.0)}
CONFIG = {
    "tool": {"flange_thickness": 40.0},
    "limits": {"max_rotation_deg": 180.0},  # any casting yaw
    # one frame at sigma 0.4 fits the rod with RMS ~1 mm: this bench is about accuracy
    "calibration": {"max_rms_mm": 5.0},
    "recipes": {
        1: {"code": 1, "name": "bench", "height": 200.0, "plate_thickness": 40.0,
            "markers": {"markers": VALVE}},
    },
}  # fmt: skip
HOME = Transform.from_rpy(300.0, 0.0, 500.0, 0.0, 0.0, 20.0)
SIGMAS = (0.1, 0.2, 0.4)
#: (label, method, rod frames, valve frames) as in the accuracy table of docs/solver.md
ROWS: tuple[tuple[str, Method, int, int], ...] = (
    ("paper construction, 1 frame", "paper", 1, 1),
    ("Kabsch, 1 frame", "kabsch", 1, 1),
    ("Kabsch, 10 frames averaged", "kabsch", 10, 10),
    ("Kabsch, 100 frames averaged", "kabsch", 100, 100),
    ("rod 100 frames, valve 1 frame", "kabsch", 100, 1),
)
#: docs/solver.md p95 figures (OO' mm, rotation deg) by row and sigma, to compare against
NOTES = (
    ((0.99, 0.15), (1.97, 0.30), (3.97, 0.60)),
    ((0.81, 0.13), (1.62, 0.27), (3.26, 0.54)),
    ((0.26, 0.04), (0.51, 0.09), (1.03, 0.17)),
    ((0.08, 0.013), (0.16, 0.027), (0.32, 0.053)),
    ((0.17, 0.10), (0.33, 0.20), (0.67, 0.40)),
)
CRB_OO, CRB_ROT = 4.62, 0.80  # RMS OO' = 4.62 sigma / sqrt(K) mm, rotation 0.80 sigma/sqrt(K) deg


def cfg_for(method: Method, sigma: float = 0.4) -> CellConfig:
    cfg = CellConfig.model_validate(CONFIG)
    solver = cfg.solver.model_copy(update={"method": method, "marker_sigma": sigma})
    return cfg.model_copy(update={"solver": solver})


def valve_poses(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n true casting poses: within +/-150 mm, any yaw, tilt <= 5 deg about a random axis."""
    yaw = rng.uniform(-math.pi, math.pi, n)
    axis = rng.uniform(-math.pi, math.pi, n)
    tilt = math.radians(5.0) * np.sqrt(rng.uniform(0, 1, n))
    k = np.stack([np.cos(axis), np.sin(axis), np.zeros(n)], axis=-1)
    skew = np.zeros((n, 3, 3))
    skew[:, 0, 2], skew[:, 1, 2] = k[:, 1], -k[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -k[:, 1], k[:, 0]
    tilt_r = (np.eye(3) + np.sin(tilt)[:, None, None] * skew
              + (1 - np.cos(tilt))[:, None, None] * skew @ skew)  # fmt: skip
    yaw_r = np.zeros((n, 3, 3))
    yaw_r[:, 0, 0] = yaw_r[:, 1, 1] = np.cos(yaw)
    yaw_r[:, 1, 0], yaw_r[:, 0, 1] = np.sin(yaw), -np.sin(yaw)
    yaw_r[:, 2, 2] = 1.0
    origin = np.c_[rng.uniform(-150, 150, (n, 2)), np.zeros(n)]
    return tilt_r @ yaw_r, origin


def observed(rng: np.random.Generator, model: np.ndarray, rot: np.ndarray, origin: np.ndarray,
             sigma: float, frames: int) -> np.ndarray:  # fmt: skip
    """Markers (B, M, 3) averaged over `frames` noisy frames."""
    truth = np.einsum("...ij,mj->...mi", rot, model) + origin[..., None, :]
    noise = rng.normal(0.0, sigma, (frames, *truth.shape)).mean(axis=0)
    return np.asarray(truth + noise)


def accuracy_cell(rng: np.random.Generator, method: Method, sigma: float, k_rod: int,
                  k_valve: int, trials: int) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(OO' mm, rotation deg) per trial through the batched registration and chain."""
    cfg = cfg_for(method, sigma)
    recipe = cfg.recipes[1]
    rod = cfg.calibration.rod.points()
    r_v, o_v = valve_poses(rng, trials)
    rod_seen = observed(rng, rod, np.broadcast_to(HOME.rotation, (trials, 3, 3)),
                        np.broadcast_to(HOME.translation, (trials, 3)), sigma, k_rod)  # fmt: skip
    valve_seen = observed(rng, recipe.markers.points(), r_v, o_v, sigma, k_valve)
    r_cr0, t_cr0, _ = register_batch(rod, rod_seen, method)
    r_cv, t_cv, _ = register_batch(recipe.markers.points(), valve_seen, method)
    r_m, t_m = motions_batch(r_cr0, t_cr0, r_cv, t_cv, tool_target(recipe, cfg.tool))
    return cross_point_errors(HOME, r_v, o_v, r_m, t_m, recipe, cfg.tool)


def frames_of(rng: np.random.Generator, pose: Transform, model: np.ndarray, k: int,
              sigma: float, strays: int = 1) -> list[np.ndarray]:  # fmt: skip
    """k shuffled frames of a body with `strays` stray points each, as the mocap sends them."""
    out = []
    for _ in range(k):
        pts = pose.apply(model) + rng.normal(0.0, sigma, model.shape)
        cloud = np.vstack([pts, pose.translation + rng.uniform(-1500, 1500, (strays, 3))])
        out.append(cloud[rng.permutation(len(cloud))])
    return out


def numpy_kabsch(frames: np.ndarray, model: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The peer: a plain numpy Kabsch of frames already labelled (K, M, 3), averaged."""
    q = frames.mean(axis=0)
    cp, cq = model.mean(axis=0), q.mean(axis=0)
    u, _, vt = np.linalg.svd((model - cp).T @ (q - cq))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cq - r @ cp


def bench_cycle(rng: np.random.Generator, runs: int, strays: int = 5) -> None:
    cfg = cfg_for("kabsch")
    recipe = cfg.recipes[1]
    model = recipe.markers.points()
    rod = cfg.calibration.rod.points()
    cal_frames = frames_of(rng, HOME, rod, 100, 0.4)
    cal = calibrate(cal_frames, cfg)
    windows, labelled = [], []
    for _ in range(20):
        r, o = valve_poses(rng, 1)
        pose = Transform(r[0], o[0])
        windows.append(frames_of(rng, pose, model, 10, 0.4, strays))
        labelled.append(pose.apply(model) + rng.normal(0.0, 0.4, (10, *model.shape)))
    for w, lab in zip(windows, labelled, strict=True):  # warm up
        solve_cycle(w, recipe, cal, cfg)
        numpy_kabsch(lab, model)
    times, peer, cpu, cpu_peer = [], [], [], []
    for i in range(runs):  # interleaved, so that both see the same load
        start, c0 = time.perf_counter(), time.thread_time()
        solve_cycle(windows[i % len(windows)], recipe, cal, cfg)
        times.append(time.perf_counter() - start)
        cpu.append(time.thread_time() - c0)
        start, c0 = time.perf_counter(), time.thread_time()
        numpy_kabsch(labelled[i % len(labelled)], model)
        peer.append(time.perf_counter() - start)
        cpu_peer.append(time.thread_time() - c0)
    many = windows * 50  # replay --full: the windows of one recipe solved together
    start, c0 = time.perf_counter(), time.thread_time()
    solved = solve_cycles(many, recipe, cal, cfg)
    together, together_cpu = time.perf_counter() - start, time.thread_time() - c0
    assert not any(isinstance(s, CellFault) for s in solved)
    cal_times = []
    for _ in range(max(5, runs // 20)):
        start = time.perf_counter()
        calibrate(cal_frames, cfg)
        cal_times.append(time.perf_counter() - start)
    q = statistics.quantiles(times, n=10)
    qp = statistics.quantiles(peer, n=10)
    med, peer_med = statistics.median(times), statistics.median(peer)
    print(f"per-cycle solve_cycle (K=10 frames, 3 markers + {strays} strays, unlabelled: "
          f"labelling + checks + registration + chain + limits), {runs} runs:")  # fmt: skip
    print(f"  median {med * 1e6:7.0f} us   p10 {q[0] * 1e6:.0f} us   p90 {q[-1] * 1e6:.0f} us")
    print(f"  plain numpy Kabsch of the same frames, labelled (mean + SVD): median "
          f"{peer_med * 1e6:.0f} us (p10 {qp[0] * 1e6:.0f} us); ratio {med / peer_med:.1f}x "
          f"of the medians, {q[0] / qp[0]:.1f}x of the p10s (target <= 8x)")  # fmt: skip
    # CPU time of this thread: what the code costs, without the time other jobs took the core
    cpu_med, cpu_peer_med = statistics.median(cpu), statistics.median(cpu_peer)
    print(f"  thread CPU time, medians: solve_cycle {cpu_med * 1e6:.0f} us, numpy Kabsch "
          f"{cpu_peer_med * 1e6:.0f} us; ratio {cpu_med / cpu_peer_med:.1f}x")  # fmt: skip
    print(f"  solve_cycles, {len(many)} such windows together (batched, as replay --full): "
          f"{together / len(many) * 1e6:.0f} us a window ({together_cpu / len(many) * 1e6:.0f} us "
          f"thread CPU)")  # fmt: skip
    print(f"calibrate (K=100 frames, 4 markers + 1 stray): median "
          f"{statistics.median(cal_times) * 1e3:.1f} ms")  # fmt: skip


def false_refusals(rng: np.random.Generator, trials: int) -> None:
    """Clean windows of every reference recipe (examples/cell.toml), with and without
    strays: how often are they refused? (target < 0.1 %)"""
    cfg = load_config(example_config_path())
    cal = calibrate(frames_of(rng, HOME, cfg.calibration.rod.points(), 100, 0.4), cfg)
    print(f"\nfalse refusals of clean windows (K={cfg.solver.measure_frames}, sigma "
          f"{cfg.solver.marker_sigma}, casting area +/-150 mm, any yaw, tilt <= 5 deg), "
          f"{trials} windows a cell:")  # fmt: skip
    print(f"  {'recipe':8}" + "".join(f"{f'{n} strays':>14}" for n in (0, 1, 5)))
    for recipe in cfg.recipes.values():
        model = recipe.markers.points()
        line = f"  {recipe.name:8}"
        for strays in (0, 1, 5):
            r, o = valve_poses(rng, trials)
            refused = 0
            for k in range(trials):
                pose = Transform(r[k], o[k])
                try:
                    solve_cycle(frames_of(rng, pose, model, cfg.solver.measure_frames, 0.4,
                                          strays), recipe, cal, cfg)  # fmt: skip
                except CellFault:
                    refused += 1
            line += f"{100 * refused / trials:13.3f}%"
        print(line)


def calibration_drops(rng: np.random.Generator, trials: int) -> None:
    """Calibrations (K=100, sigma 0.4) that drop at least one true frame, and frames dropped."""
    cfg = cfg_for("kabsch", 0.4)
    rod = cfg.calibration.rod.points()
    dropped = frames = 0
    for _ in range(trials):
        c = calibrate(frames_of(rng, HOME, rod, 100, 0.4), cfg)
        dropped += c.frames_used < 100
        frames += 100 - c.frames_used
    print(f"\ncalibration frames dropped (K=100, sigma 0.4, 1 stray, {trials} calibrations): "
          f"{dropped} calibrations with a drop, {frames} of {100 * trials} frames "
          f"({frames / (100 * trials):.1e} a frame; the chi-square bound is "
          f"{FALSE_DROP_RATE:.0e})")  # fmt: skip


def bench_batch(rng: np.random.Generator, size: int, repeats: int) -> None:
    cfg = cfg_for("kabsch")
    recipe = cfg.recipes[1]
    cal = calibrate(frames_of(rng, HOME, cfg.calibration.rod.points(), 10, 0.0), cfg)
    r_v, o_v = valve_poses(rng, size)
    means = observed(rng, recipe.markers.points(), r_v, o_v, 0.4, 1)
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = resolve_batch(means, recipe, cal, cfg)
        rates.append(size / (time.perf_counter() - start))
    assert np.isfinite(out.oat).all()
    print(f"batch re-solve of labelled cycles (resolve_batch: registration + chain + O-A-T), "
          f"{size} cycles x {repeats}:")  # fmt: skip
    print(f"  best {max(rates):,.0f} /s   median {statistics.median(rates):,.0f} /s")


def bench_accuracy(rng: np.random.Generator, trials: int) -> dict[tuple[int, float], float]:
    print(f"\naccuracy, p95 of OO' (mm) ; p95 of plate rotation error (deg), {trials} cycles a "
          f"cell  [docs/solver.md figure]")  # fmt: skip
    print(f"{'':31}" + "".join(f"{'sigma ' + str(s):>27}" for s in SIGMAS))
    rms: dict[tuple[int, float], tuple[float, float]] = {}
    p95: dict[tuple[int, float], float] = {}
    for row, (label, method, k_rod, k_valve) in enumerate(ROWS):
        line = f"{label:31}"
        for col, sigma in enumerate(SIGMAS):
            oo, rot = accuracy_cell(rng, method, sigma, k_rod, k_valve, trials)
            p95[row, sigma] = float(np.percentile(oo, 95))
            rms[row, sigma] = (float(np.sqrt(np.mean(oo**2))), float(np.sqrt(np.mean(rot**2))))
            note = NOTES[row][col]
            line += (f"   {np.percentile(oo, 95):5.2f}; {np.percentile(rot, 95):5.3f}"
                     f" [{note[0]:.2f}; {note[1]:.3f}]")  # fmt: skip
        print(line)
    print("\nRMS against the Cramer-Rao floor (RMS OO' = 4.62 sigma/sqrt(K) mm, rotation "
          "0.80 sigma/sqrt(K) deg; same K for rod and valve)")  # fmt: skip
    print(f"{'':31}{'sigma':>6}{'RMS OO':>9}{'CRB':>7}{'ratio':>7}{'RMS rot':>10}{'CRB':>8}"
          f"{'ratio':>7}")  # fmt: skip
    for row, (label, _, k_rod, k_valve) in enumerate(ROWS):
        if k_rod != k_valve:
            continue  # the floor is quoted for equal K only
        for sigma in SIGMAS:
            crb_oo = CRB_OO * sigma / math.sqrt(k_rod)
            crb_rot = CRB_ROT * sigma / math.sqrt(k_rod)
            rms_oo, rms_rot = rms[row, sigma]
            print(f"{label:31}{sigma:6.1f}{rms_oo:9.3f}{crb_oo:7.3f}{rms_oo / crb_oo:7.2f}"
                  f"{rms_rot:10.4f}{crb_rot:8.4f}{rms_rot / crb_rot:7.2f}")  # fmt: skip
    return p95


def cross_check(rng: np.random.Generator, trials: int, batch_p95: float) -> None:
    """The full per-cycle path (labelling, averaging, registration) at sigma 0.4, K = 10."""
    cfg = cfg_for("kabsch", 0.4)
    recipe = cfg.recipes[1]
    rod = cfg.calibration.rod.points()
    oo = []
    for _ in range(trials):
        cal = calibrate(frames_of(rng, HOME, rod, 10, 0.4), cfg)
        r, o = valve_poses(rng, 1)
        sol = solve_cycle(frames_of(rng, Transform(r[0], o[0]), recipe.markers.points(), 10, 0.4),
                          recipe, cal, cfg)  # fmt: skip
        e, _ = cross_point_errors(HOME, r, o, sol.motion.rotation[None],
                                  sol.motion.translation[None], recipe, cfg.tool)  # fmt: skip
        oo.append(float(e[0]))
    print(f"\ncross-check, full per-cycle path (calibrate + solve_cycle on unlabelled frames), "
          f"Kabsch K=10 sigma 0.4, {trials} cycles: p95 OO' {np.percentile(oo, 95):.2f} mm "
          f"(batched table: {batch_p95:.2f} mm)")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer trials (a few seconds)")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    bench_cycle(rng, 200 if args.quick else 2000)
    bench_batch(rng, 50_000 if args.quick else 200_000, 3 if args.quick else 7)
    p95 = bench_accuracy(rng, 2000 if args.quick else 20000)
    cross_check(rng, 50 if args.quick else 400, p95[2, 0.4])
    false_refusals(rng, 100 if args.quick else 2000)
    calibration_drops(rng, 20 if args.quick else 2000)
    print(f"\n(bench took {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
