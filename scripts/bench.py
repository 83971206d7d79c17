"""Scenario benchmark of graphcal on simulated drives: accuracy against truth, the rigid-ICP peer,
the seed's protocol, runtime split, throughput, peak memory and scaling, with PASS/MISS targets.

    .venv/bin/python scripts/bench.py                  # the full matrix -> bench/results.json, .md
    .venv/bin/python scripts/bench.py --quick --out DIR   # a tiny matrix (< 60 s)
    .venv/bin/python scripts/bench.py --quick --only quick --out DIR  # its 40 m street (smoke test)
    .venv/bin/python scripts/bench.py --scenario demo --method joint --json OUT   # one child

Every (scenario, method) runs in its own child process (``--scenario NAME --method M --json
OUT``), so ``ru_maxrss`` is that step's own peak and peaks never accumulate; simulations are
children too and are cached in ``<out>/sim/<scenario>`` (keyed by the SHA-256 of the config and
of graphcal/simulate/*.py).

Scenarios (simulation configs): demo (good GNSS), weak_gnss, outage (configs/bench_outage.toml,
one run with a 0.5 m sigma window over most of its length), paper_vz400 (the seed's survey) and
large (configs/bench_large.toml, about 10 M points).

Methods per scenario:

- ``joint``, ``boresight-only``: :func:`graphcal.pipeline.calibrate` in that mode;
- ``strip``: graphcal strip mode with the TRUE boresight held (the calibrated case);
- ``icp``: the peer a user would pick for strip alignment: open3d point-to-plane ICP of every run
  onto run 1 (rigid per run, coarse 1.0 m then fine 0.25 m correspondence distance), on the runs'
  as-exported points in the local frame voxel-downsampled to 0.1 m; this child also evaluates
  the as-exported clouds ("before") and the true clouds ("truth", the noise floor);
- ``micro``: extract_patches throughput on the demo's runs and each outer iteration's time, part by
  part (association, factors, solve, variance components, correlation time), at the project's
  12,000 correspondences.

Strip discrepancy, defined identically for every method: on each method's corrected clouds (all
points), plane patches per run with graphcal.patches.extract_patches and correspondences with
graphcal.matching.match_patches (the project's [patches]/[matching] thresholds: 1 m cells, 1 m
search radius, 5 deg, 1 m normal distance; thinning disabled, every pair counted); the
discrepancy is the RMS over those pairs of the seed's symmetric distance
((P2 - P1).n1 + (P2 - P1).n2) / 2, also given as a robust sigma (1.4826 x median |d|).
Point error against truth: every method's corrected points (every k-th shot, at most 100,000 per
run) against the same shots georeferenced with the TRUE trajectory (truth.npz, converted to the
pipeline's local frame through ECEF) and the TRUE mounting; RMS of the 3D distance, all shots and
inside/outside the weak-GNSS windows.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
NAME = "VZ-400"

SEED_PROTOCOL = {"observations": 471, "residual_std_m": 0.0143, "runtime_s": 8.079,
                 "boresight_rpy_deg": [-0.032, 0.209, -0.868]}

# scenario -> (config, methods)
FULL = {
    "demo": ("configs/demo.toml", ["joint", "boresight-only", "strip", "icp", "micro"]),
    "weak_gnss": ("configs/weak_gnss.toml", ["joint", "boresight-only", "strip", "icp"]),
    "outage": ("configs/bench_outage.toml", ["joint", "boresight-only", "strip", "icp"]),
    "paper_vz400": ("configs/paper_vz400.toml", ["joint", "boresight-only"]),
    "large": ("configs/bench_large.toml", ["joint"]),
}

# --quick: a short street (4 runs, one weak-GNSS window) and the same street twice as long.
QUICK_TOML = """\
# written by scripts/bench.py --quick: a short street, four runs, weak GNSS in run 2
seed = {seed}
[world]
street_length_m = {length}
[drive]
lead_m = 10.0
[scanner]
true_boresight_rpy_deg = [0.05, -0.03, 0.12]
angular_step_deg = 0.4
line_rate_hz = 80.0
[[navigation.weak_gnss]]
run = 2
start_fraction = 0.2
end_fraction = 0.8
ramp_s = 1.0
position_sigma_m = [0.2, 0.2, 0.3]
attitude_sigma_deg = [0.01, 0.01, 0.03]
[[runs]]
direction = "forward"
frame_angle_deg = 90.0
[[runs]]
direction = "reverse"
frame_angle_deg = 270.0
[[runs]]
direction = "forward"
frame_angle_deg = 60.0
[[runs]]
direction = "reverse"
frame_angle_deg = 240.0
"""

ICP_VOXEL_M = 0.1
ICP_STAGES = ((1.0, 30), (0.25, 30))  # (max correspondence distance m, max iterations)
TRUTH_SAMPLE = 100_000


# ===================================================================================== helpers

def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def clean(x):
    """JSON-safe: numpy to python, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def sha(path: Path) -> str:
    """Cache key of a simulation: the config and the simulator's sources."""
    h = hashlib.sha256(path.read_bytes())
    for src in sorted((ROOT / "graphcal" / "simulate").glob("*.py")):
        h.update(src.read_bytes())
    return h.hexdigest()


def code_identity() -> dict:
    """The commit and a hash of graphcal/*.py as this process runs them (others edit too)."""
    h = hashlib.sha256()
    for src in sorted((ROOT / "graphcal").rglob("*.py")):
        h.update(src.read_bytes())
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip() or "?"
    return {"commit": commit, "graphcal_sha256": h.hexdigest()[:12]}


class Truth:
    """The truth of a simulated drive in the pipeline's local frame."""

    def __init__(self, sim_dir: Path, drive) -> None:
        from graphcal.evaluation import load_truth
        from graphcal.georeference import Mounting
        from graphcal.trajectory import Trajectory

        self.json, arrays = load_truth(sim_dir / "truth.json")
        traj = Trajectory(time=arrays["time"], lat=arrays["true_lat_rad"],
                          lon=arrays["true_lon_rad"], height=arrays["true_height_m"],
                          roll=arrays["true_roll_rad"], pitch=arrays["true_pitch_rad"],
                          heading=arrays["true_heading_rad"], source="truth")
        # geodetic -> ECEF -> the pipeline's local frame (its origin differs from the truth's)
        self.local = traj.in_frame(drive.frame)
        sc = self.json["scanner"]
        self.boresight_deg = np.asarray(sc["true_boresight_rpy_deg"], float)
        self.mounting = Mounting.from_degrees(sc["lever_arm_m"], sc["rotation"],
                                              sc["true_boresight_rpy_deg"])
        self.weak = [(w["start_time_s"], w["end_time_s"])
                     for w in self.json["navigation"].get("weak_gnss_windows_s", [])
                     or self.json["navigation"].get("weak_gnss", [])
                     if isinstance(w, dict)]

    def is_weak(self, t: np.ndarray) -> np.ndarray:
        w = np.zeros(len(t), bool)
        for t0, t1 in self.weak:
            w |= (t >= t0) & (t <= t1)
        return w

    def points(self, run, index=None) -> np.ndarray:
        from graphcal.georeference import georeference

        sl = slice(None) if index is None else index
        return georeference(run.x_scanner[sl], run.t[sl], self.local, self.mounting,
                            source=run.name)


def sample_index(n: int) -> np.ndarray:
    return np.arange(0, n, max(1, n // TRUTH_SAMPLE))


def evaluate_clouds(clouds, drive, project, truth: Truth, corrected_sample=None) -> dict:
    """Strip discrepancy of corrected clouds, and their point error against truth.

    clouds : per run (N_i, 3) corrected local points, every shot.
    """
    from graphcal.matching import match_patches
    from graphcal.patches import extract_patches

    cfg = project.config
    t0 = time.perf_counter()
    patches = [extract_patches(c, r.t, cfg.patches, i) for i, (c, r) in
               enumerate(zip(clouds, drive.runs))]
    mcfg = cfg.matching.model_copy(update={"max_correspondences": 10**9})
    corr = match_patches(patches, mcfg)
    d = corr.residual
    out = {
        "discrepancy_rms_m": float(np.sqrt(np.mean(d**2))) if len(d) else None,
        "discrepancy_robust_m": float(1.4826 * np.median(np.abs(d))) if len(d) else None,
        "discrepancy_pairs": int(len(d)),
        "patches": int(sum(len(p) for p in patches)),
    }
    errs, weak = [], []
    for i, (c, r) in enumerate(zip(clouds, drive.runs)):
        idx = sample_index(len(r.t))
        e = c[idx] - truth.points(r, idx)
        errs.append(np.linalg.norm(e, axis=1))
        weak.append(truth.is_weak(r.t[idx]))
    e, w = np.concatenate(errs), np.concatenate(weak)

    def rms(x):
        return float(np.sqrt(np.mean(x**2))) if len(x) else None

    out.update({"point_rms_m": rms(e), "point_rms_weak_m": rms(e[w]) if w.any() else None,
                "point_rms_good_m": rms(e[~w]), "eval_s": time.perf_counter() - t0})
    return out


# ======================================================================== child: one method

class StageTimer:
    """Time functions graphcal calls by wrapping the names in the calling modules (no edits).

    georeference: graphcal.adjustment.georeference_run (every outer iteration); patches:
    graphcal.adjustment.extract_patches; build_problem: graphcal.pipeline.build_problem
    (trajectory interpolation at every shot); georeference_before: graphcal.recording's
    georeference_run (the "before" clouds calibrate() computes for the rerun recording).
    """

    def __init__(self) -> None:
        import graphcal.adjustment as adj
        import graphcal.pipeline as pipe
        import graphcal.recording as recording

        self.t = {"georeference": 0.0, "patches": 0.0, "build_problem": 0.0,
                  "georeference_before": 0.0}
        for module, attr, key in ((adj, "georeference_run", "georeference"),
                                  (adj, "extract_patches", "patches"),
                                  (pipe, "build_problem", "build_problem"),
                                  (recording, "georeference_run", "georeference_before")):
            setattr(module, attr, self._wrap(getattr(module, attr), key))

    def _wrap(self, fn, key):
        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.t[key] += time.perf_counter() - t0
        return timed


def run_calibration(mode: str, sim_dir: Path) -> dict:
    from graphcal.config import load_project
    from graphcal.evaluation import compare_to_truth
    from graphcal.model import georeference_run
    from graphcal.pipeline import calibrate

    timer = StageTimer()
    project = load_project(sim_dir / "project.toml", {"output": {"rerun": False}})
    truth_json = json.loads((sim_dir / "truth.json").read_text())
    bore = None
    run_mode = mode
    if mode == "strip":
        bore = {NAME: np.asarray(truth_json["scanner"]["true_boresight_rpy_deg"], float)}
    t0 = time.perf_counter()
    calib = calibrate(project, run_mode, boresight_deg=bore)
    wall = time.perf_counter() - t0
    res = calib.result
    cmp = compare_to_truth(calib, sim_dir / "truth.json")
    tm = res.timings_s
    split = {
        "read": tm.get("read_trajectory", 0.0) + tm.get("read_points", 0.0),
        "ungeoreference": tm.get("ungeoreference", 0.0),
        "georeference": timer.t["georeference"],
        "patches": timer.t["patches"],
        "matching": tm.get("matching", 0.0),
        "factors": tm.get("factors", 0.0),
        "solve": tm.get("solve", 0.0),
        "covariance": tm.get("covariance", 0.0),
        "build_problem": timer.t["build_problem"],
        "georeference_before": timer.t["georeference_before"],
    }
    split["other"] = max(res.runtime_s - sum(split.values()), 0.0)
    sc = res.scanners[NAME]
    out = {
        "mode": mode,
        "n_points": res.n_points, "n_runs": len(calib.problem.runs),
        "observations": res.observations, "iterations": res.iterations,
        "residual_std_before_m": res.residual_std_before_m,
        "residual_std_after_m": res.residual_std_after_m,
        "sigma0": res.sigma0,
        "boresight_deg": sc.boresight_rpy_deg,
        "boresight_true_deg": truth_json["scanner"]["true_boresight_rpy_deg"],
        "boresight_error_deg": cmp.boresight_error_deg[NAME] if mode != "strip" else None,
        "boresight_sigma_deg": sc.boresight_sigma_deg if mode != "strip" else None,
        "sigma_ratio": cmp.sigma_ratio[NAME] if mode != "strip" else None,
        "observability": [o.verdict for o in sc.observability],
        "trajectory_rms_before_m": cmp.trajectory_rms_before_m,
        "trajectory_rms_after_m": cmp.trajectory_rms_after_m,
        "weak_rms_before_m": cmp.weak_rms_before_m, "weak_rms_after_m": cmp.weak_rms_after_m,
        "good_rms_before_m": cmp.good_rms_before_m, "good_rms_after_m": cmp.good_rms_after_m,
        "runtime_s": res.runtime_s, "wall_s": wall,
        "timings_s": split, "timings_raw_s": tm,
        "points_per_s": res.n_points / res.runtime_s,
        "iteration_s": [h.runtime_s for h in res.history],
        "iteration_correspondences": [h.n_correspondences for h in res.history],
    }
    truth = Truth(sim_dir, calib.drive)
    est = calib.solution.estimate
    clouds = [georeference_run(r, est) for r in calib.problem.runs]
    out["evaluation"] = evaluate_clouds(clouds, calib.drive, project, truth)
    return out


def run_icp(sim_dir: Path) -> dict:
    import open3d as o3d

    from graphcal.adjustment import Adjustment
    from graphcal.config import load_project
    from graphcal.model import georeference_run
    from graphcal.drive import load_drive
    from graphcal.problem import build_problem

    reg = o3d.pipelines.registration
    project = load_project(sim_dir / "project.toml", {"output": {"rerun": False}})
    t_start = time.perf_counter()
    drive = load_drive(project)
    t_load = time.perf_counter() - t_start
    t0 = time.perf_counter()
    problem = build_problem(drive, "strip")
    initial = Adjustment(problem).initial_estimate()
    clouds = [georeference_run(r, initial) for r in problem.runs]  # as exported, local frame
    t_georef = time.perf_counter() - t0

    t0 = time.perf_counter()
    down = []
    for c in clouds:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c))
        down.append(pc.voxel_down_sample(ICP_VOXEL_M))
    t_voxel = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = 0
    down[ref].estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.5, max_nn=30))
    t_normals = time.perf_counter() - t0
    t0 = time.perf_counter()
    transforms, fitness, rmse = [], [], []
    for i, src in enumerate(down):
        T = np.eye(4)
        if i != ref:
            for dist, iters in ICP_STAGES:
                r = reg.registration_icp(src, down[ref], dist, T,
                                         reg.TransformationEstimationPointToPlane(),
                                         reg.ICPConvergenceCriteria(max_iteration=iters))
                T = np.asarray(r.transformation)
            fitness.append(float(r.fitness))
            rmse.append(float(r.inlier_rmse))
        transforms.append(T)
    t_icp = time.perf_counter() - t0
    t0 = time.perf_counter()
    corrected = [c @ T[:3, :3].T + T[:3, 3] for c, T in zip(clouds, transforms)]
    t_apply = time.perf_counter() - t0
    runtime = t_load + t_georef + t_voxel + t_normals + t_icp + t_apply

    truth = Truth(sim_dir, drive)
    n_points = int(sum(len(c) for c in clouds))
    # trajectory error of the ICP-corrected IMU positions (the rigid transform applied to them)
    errs, weak, errs0 = [], [], []
    for r, T in zip(problem.runs, transforms):
        t = np.linspace(r.t.min(), r.t.max(), 400)
        p_nav, _ = drive.local.interpolate(t)
        p_true, _ = truth.local.interpolate(t)
        errs0.append(np.linalg.norm(p_nav - p_true, axis=1))
        errs.append(np.linalg.norm(p_nav @ T[:3, :3].T + T[:3, 3] - p_true, axis=1))
        weak.append(truth.is_weak(t))
    e, e0, w = np.concatenate(errs), np.concatenate(errs0), np.concatenate(weak)

    def rms(x):
        return float(np.sqrt(np.mean(x**2))) if len(x) else None

    out = {
        "mode": "icp", "n_points": n_points, "n_runs": len(clouds),
        "reference_run": problem.runs[ref].name,
        "voxel_m": ICP_VOXEL_M, "stages": ICP_STAGES,
        "downsampled_points": [len(d.points) for d in down],
        "fitness": fitness, "inlier_rmse_m": rmse,
        "translation_m": [T[:3, 3] for T in transforms],
        "rotation_deg": [float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2,
                                                               -1, 1)))) for T in transforms],
        "runtime_s": runtime,
        "timings_s": {"load_drive": t_load, "georeference": t_georef, "voxel": t_voxel,
                      "normals": t_normals, "icp": t_icp, "apply": t_apply},
        "icp_only_s": t_voxel + t_normals + t_icp + t_apply,
        "points_per_s": n_points / runtime,
        "trajectory_rms_before_m": rms(e0), "trajectory_rms_after_m": rms(e),
        "weak_rms_before_m": rms(e0[w]) if w.any() else None,
        "weak_rms_after_m": rms(e[w]) if w.any() else None,
        "good_rms_before_m": rms(e0[~w]), "good_rms_after_m": rms(e[~w]),
        "evaluation": evaluate_clouds(corrected, drive, project, truth),
    }
    before = evaluate_clouds(clouds, drive, project, truth)
    true_clouds = [truth.points(r) for r in drive.runs]
    floor = evaluate_clouds(true_clouds, drive, project, truth)
    return {"icp": out, "before": {"mode": "before", "evaluation": before},
            "truth": {"mode": "truth", "evaluation": floor}}


def run_micro(sim_dir: Path) -> dict:
    """extract_patches throughput and the outer iterations' time at the project's
    correspondences (12,000 by default), part by part (IterationRecord.split_s)."""
    from graphcal.adjustment import Adjustment
    from graphcal.config import load_project
    from graphcal.model import georeference_run
    from graphcal.patches import extract_patches
    from graphcal.drive import load_drive
    from graphcal.problem import build_problem

    project = load_project(sim_dir / "project.toml", {"output": {"rerun": False}})
    drive = load_drive(project)
    problem = build_problem(drive, "joint")
    initial = Adjustment(problem).initial_estimate()
    clouds = [georeference_run(r, initial) for r in problem.runs]
    n = int(sum(len(c) for c in clouds))
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for i, (c, r) in enumerate(zip(clouds, problem.runs)):
            extract_patches(c, r.t, project.config.patches, i)
        best = min(best, time.perf_counter() - t0)
    adj = Adjustment(problem)
    t0 = time.perf_counter()
    sol = adj.solve()
    total = time.perf_counter() - t0
    its = [h.runtime_s for h in sol.history]
    return {
        "mode": "micro", "n_points": n,
        "read_ungeoreference_s": drive.timings["read_points"] + drive.timings["ungeoreference"],
        "read_ungeoreference_points_per_s":
            n / (drive.timings["read_points"] + drive.timings["ungeoreference"]),
        "read_s": drive.timings["read_points"], "ungeoreference_s": drive.timings["ungeoreference"],
        "extract_patches_s": best, "extract_patches_points_per_s": n / best,
        "iteration_correspondences": [h.n_correspondences for h in sol.history],
        "iteration_s": its, "iteration_median_s": float(np.median(its)),
        "iteration_stage": [h.stage for h in sol.history],
        "iteration_split_s": [h.split_s for h in sol.history],
        "solve_timings_s": {k: v for k, v in sol.timings.items()},
        "solve_total_s": total,
    }


def child(args) -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "2")
    sim_dir = Path(args.sim_dir)
    if args.method == "simulate":
        from graphcal.simulate import load_simulation_config, simulate

        t0 = time.perf_counter()
        out = simulate(load_simulation_config(args.config), sim_dir)
        (sim_dir / "config.sha256").write_text(sha(Path(args.config)))
        data = {"simulate": {"n_points": out.n_points, "points_per_run": out.points_per_run,
                             "runtime_s": time.perf_counter() - t0, "timings_s": out.timings_s}}
    elif args.method == "icp":
        data = run_icp(sim_dir)
    elif args.method == "micro":
        data = {"micro": run_micro(sim_dir)}
    else:
        data = {args.method: run_calibration(args.method, sim_dir)}
    code = code_identity()
    for v in data.values():
        v["peak_rss_mb"] = peak_rss_mb()
        v["code"] = code
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(clean(data), indent=1))


# ====================================================================== parent: the matrix

def spawn(scenario: str, method: str, config: Path, sim_dir: Path, json_out: Path) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--scenario", scenario, "--method",
           method, "--config", str(config), "--sim-dir", str(sim_dir), "--json", str(json_out)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-15:]
        print(f"  {scenario}/{method}: FAILED ({dt:.0f} s)\n    " + "\n    ".join(tail),
              flush=True)
        return {method: {"mode": method, "error": "\n".join(tail)}}
    print(f"  {scenario}/{method}: {dt:.0f} s", flush=True)
    return json.loads(json_out.read_text())


def run_matrix(matrix: dict, out: Path) -> dict:
    results: dict = {}
    for scenario, (config, methods) in matrix.items():
        config = Path(config) if Path(config).is_absolute() else ROOT / config
        sim_dir = out / "sim" / scenario
        json_dir = out / "json"
        entry: dict = {"config": str(config.relative_to(ROOT)) if config.is_relative_to(ROOT)
                       else str(config), "methods": {}}
        stamp = sim_dir / "config.sha256"
        cached = stamp.is_file() and stamp.read_text() == sha(config) \
            and (sim_dir / "truth.json").is_file()
        if cached:
            truth = json.loads((sim_dir / "truth.json").read_text())
            entry["simulate"] = {"cached": True,
                                 "n_points": sum(r["points"] for r in truth["runs"])}
            print(f"  {scenario}/simulate: cached", flush=True)
        else:
            sim_dir.mkdir(parents=True, exist_ok=True)
            entry.update(spawn(scenario, "simulate", config, sim_dir,
                               json_dir / f"{scenario}__simulate.json"))
        for method in methods:
            entry["methods"].update(spawn(scenario, method, config, sim_dir,
                                          json_dir / f"{scenario}__{method}.json"))
        micro = entry["methods"].pop("micro", None)
        if micro is not None:
            entry["micro"] = micro
        results[scenario] = entry
    return results


# ============================================================================ summary, table

def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or d.get(k) is None:
            return None
        d = d[k]
    return d


def summarise(results: dict, small: str, large: str, weak: str, micro_from: str) -> dict:
    targets = []

    def target(name, measured, threshold, unit, ok, detail=""):
        targets.append({"name": name, "measured": measured, "threshold": threshold, "unit": unit,
                        "pass": bool(ok) if measured is not None else False, "detail": detail})

    micro = _get(results, micro_from, "micro") or {}
    v = micro.get("read_ungeoreference_points_per_s")
    target("reading + un-georeferencing", v and v / 1e6, 1.0, "M points/s", v and v >= 1e6,
           f"{micro_from}: read_points {micro.get('read_s', float('nan')):.2f} s + "
           f"ungeoreference {micro.get('ungeoreference_s', float('nan')):.2f} s")
    v = micro.get("extract_patches_points_per_s")
    target("patch extraction", v and v / 1e6, 1.0, "M points/s", v and v >= 1e6,
           f"{micro_from}: extract_patches on the as-exported runs, best of 3")
    # Issue 11: an outer iteration at 12,000 correspondences within 1 s (solver, factors and
    # re-association); the variance components and the correlation time's choice on top.
    splits = [sp for sp, stage in zip(micro.get("iteration_split_s") or [],
                                      micro.get("iteration_stage") or []) if stage != "boresight"]
    n_corr = max(micro.get("iteration_correspondences") or [0])
    core = [sp["association"] + sp["factors"] + sp["solve"] for sp in splits]
    whole = [sum(sp.values()) for sp in splits]
    v = max(core) if core else None
    parts = "; ".join(
        f"{i + 1}: " + " + ".join(f"{sp[k]:.2f}" for k in ("association", "factors", "solve"))
        + f" (+ {sp['variance_components']:.2f} + {sp['correlation_time']:.2f})"
        for i, sp in enumerate(splits))
    target(f"outer iteration (association, factors, solve) at {n_corr:,} correspondences", v,
           1.0, "s (slowest joint)", v is not None and v <= 1.0,
           f"per joint iteration association + factors + solve (+ variance components + "
           f"correlation time) s: {parts}")
    v = max(whole) if whole else None
    target(f"outer iteration with the noise model at {n_corr:,} correspondences", v, 1.0,
           "s (slowest joint)", v is not None and v <= 1.0,
           "the same iterations with the variance components and the correlation time's choice")
    a, b = _get(results, small, "methods", "joint"), _get(results, large, "methods", "joint")
    scaling = None
    if a and b and "runtime_s" in a and "runtime_s" in b:
        per_a = a["runtime_s"] / (a["n_points"] / 1e6)
        per_b = b["runtime_s"] / (b["n_points"] / 1e6)
        it_a = a["runtime_s"] / a["iterations"] / (a["n_points"] / 1e6)
        it_b = b["runtime_s"] / b["iterations"] / (b["n_points"] / 1e6)
        exponent = math.log(b["runtime_s"] / a["runtime_s"]) / math.log(b["n_points"] / a["n_points"])
        scaling = {"small": small, "large": large, "points": [a["n_points"], b["n_points"]],
                   "runtime_s": [a["runtime_s"], b["runtime_s"]],
                   "iterations": [a["iterations"], b["iterations"]],
                   "s_per_mpoint": [per_a, per_b], "ratio_per_mpoint": per_b / per_a,
                   "s_per_mpoint_per_iteration": [it_a, it_b],
                   "ratio_per_mpoint_per_iteration": it_b / it_a, "exponent": exponent}
        target(f"runtime growth {small} -> {large} (joint)", per_b / per_a, 1.0,
               "x runtime per M points", per_b / per_a <= 1.0,
               f"{per_a:.2f} -> {per_b:.2f} s/M points; runtime ~ N^{exponent:.2f}; per "
               f"iteration {it_b / it_a:.2f}x ({a['iterations']} vs {b['iterations']} iterations)")
    else:
        target(f"runtime growth {small} -> {large} (joint)", None, 1.0, "x runtime per M points",
               False, "not measured")
    g = _get(results, weak, "methods", "joint", "evaluation", "discrepancy_rms_m")
    s = _get(results, weak, "methods", "strip", "evaluation", "discrepancy_rms_m")
    p = _get(results, weak, "methods", "icp", "evaluation", "discrepancy_rms_m")
    ratio = g / p if g is not None and p else None
    target(f"strip discrepancy under weak GNSS ({weak}): graphcal joint / rigid ICP", ratio, 0.5,
           "ratio", ratio is not None and ratio <= 0.5,
           f"joint {g and g * 1000:.1f} mm, strip (true boresight) {s and s * 1000:.1f} mm, "
           f"ICP {p and p * 1000:.1f} mm" if None not in (g, s, p) else "not measured")
    return {"targets": targets, "scaling": scaling}


def f(x, scale=1.0, fmt=".1f"):
    return "-" if x is None else format(x * scale, fmt)


def markdown(doc: dict) -> str:
    res = doc["scenarios"]
    L = [f"# graphcal bench ({doc['meta']['date']}, {doc['meta']['machine']}, "
         f"commit {doc['meta']['commit']})", ""]
    codes = doc["meta"].get("code_versions", [])
    if len(codes) > 1:
        L += [f"WARNING: graphcal changed during the run: children ran {len(codes)} versions "
              f"({', '.join(codes)}); see each method's 'code' in results.json.", ""]
    L += ["## Accuracy against truth (calibration modes)", "",
          "| scenario | mode | points | obs | iter | roll / pitch / yaw error [deg] | sigma [deg] "
          "| traj RMS before -> after [cm] | good before -> after [cm] | weak before -> after [cm] "
          "| residual std before -> after [mm] |",
          "|---|---|---:|---:|---:|---|---|---|---|---|---|"]
    for name, sc in res.items():
        for mode, m in sc["methods"].items():
            if mode not in ("joint", "boresight-only", "strip") or "error" in m:
                continue
            err = m.get("boresight_error_deg")
            sig = m.get("boresight_sigma_deg")
            L.append(
                f"| {name} | {mode} | {m['n_points'] / 1e6:.2f} M | {m['observations']} | "
                f"{m['iterations']} | "
                + (" / ".join(f"{e:+.4f}" for e in err) if err else "(true, held)") + " | "
                + (" / ".join(f"{e:.4f}" for e in sig) if sig else "-") + " | "
                f"{f(m['trajectory_rms_before_m'], 100, '.2f')} -> "
                f"{f(m['trajectory_rms_after_m'], 100, '.2f')} | "
                f"{f(m['good_rms_before_m'], 100, '.2f')} -> {f(m['good_rms_after_m'], 100, '.2f')} | "
                f"{f(m['weak_rms_before_m'], 100, '.2f')} -> {f(m['weak_rms_after_m'], 100, '.2f')} | "
                f"{f(m['residual_std_before_m'], 1000)} -> {f(m['residual_std_after_m'], 1000)} |")
    L += ["", "## Strip alignment: graphcal vs rigid point-to-plane ICP (open3d)", "",
          "Strip discrepancy = RMS of the seed's symmetric patch distance over every pair of "
          "corresponding patches of different runs (extract_patches + match_patches on the "
          "corrected clouds, project thresholds, no thinning); robust = 1.4826 median |d|. Point "
          "error = RMS 3D distance to the same shots georeferenced with the true trajectory and "
          "mounting. 'truth' = the true clouds (noise floor); 'before' = as exported.", "",
          "| scenario | method | discrepancy RMS [mm] | robust [mm] | pairs | point RMS [cm] "
          "| point RMS good / weak [cm] | traj RMS after [cm] | runtime [s] |",
          "|---|---|---:|---:|---:|---:|---|---:|---:|"]
    for name, sc in res.items():
        for mode in ("truth", "before", "icp", "strip", "joint", "boresight-only"):
            m = sc["methods"].get(mode)
            if not m or "evaluation" not in m:
                continue
            e = m["evaluation"]
            rt = m.get("runtime_s")
            if mode == "icp":
                rt_s = f"{rt:.1f} (ICP alone {m['icp_only_s']:.1f})"
            else:
                rt_s = f(rt)
            L.append(f"| {name} | {mode} | {f(e['discrepancy_rms_m'], 1000)} | "
                     f"{f(e['discrepancy_robust_m'], 1000)} | {e['discrepancy_pairs']} | "
                     f"{f(e['point_rms_m'], 100, '.2f')} | {f(e['point_rms_good_m'], 100, '.2f')} / "
                     f"{f(e['point_rms_weak_m'], 100, '.2f')} | "
                     f"{f(m.get('trajectory_rms_after_m'), 100, '.2f')} | {rt_s} |")
    paper = res.get("paper_vz400")
    if paper:
        s = SEED_PROTOCOL
        L += ["", "## The seed's protocol (Table 3, RiPROCESS) beside graphcal on paper_vz400", "",
              "| | observations | residual std [mm] | runtime [s] | roll / pitch / yaw [deg] |",
              "|---|---:|---:|---:|---|",
              f"| seed (RiPROCESS, real drive) | {s['observations']} | {s['residual_std_m'] * 1000:.1f} "
              f"| {s['runtime_s']:.1f} | " + " / ".join(f"{x:+.3f}" for x in
                                                       s["boresight_rpy_deg"]) + " |"]
        for mode in ("boresight-only", "joint"):
            m = paper["methods"].get(mode)
            if m and "error" not in m:
                L.append(f"| graphcal {mode} (simulated, truth = seed's values) | "
                         f"{m['observations']} | {m['residual_std_after_m'] * 1000:.1f} | "
                         f"{m['runtime_s']:.1f} | "
                         + " / ".join(f"{x:+.3f}" for x in m["boresight_deg"]) + " |")
    L += ["", "## Runtime split, throughput, peak memory", "",
          "Seconds per stage. georef = georeference_run in the outer loop; problem = "
          "build_problem (trajectory interpolated at every shot); before = the 'before' clouds "
          "calibrate() georeferences for the rerun recording.", "",
          "| scenario | mode | points | runtime [s] | read | ungeoref | problem | before | georef "
          "| patches | matching | factors | solve | covariance | other | M points/s "
          "| peak RSS [MB] |",
          "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, sc in res.items():
        for mode, m in sc["methods"].items():
            if "timings_s" not in m or mode == "icp":
                continue
            t = m["timings_s"]
            L.append(f"| {name} | {mode} | {m['n_points'] / 1e6:.2f} M | {m['runtime_s']:.1f} | "
                     + " | ".join(f"{t[k]:.1f}" for k in ("read", "ungeoreference", "build_problem",
                                                          "georeference_before", "georeference",
                                                          "patches", "matching", "factors", "solve",
                                                          "covariance", "other"))
                     + f" | {m['points_per_s'] / 1e6:.2f} | {m['peak_rss_mb']:.0f} |")
        m = sc["methods"].get("icp")
        if m and "timings_s" in m:
            t = m["timings_s"]
            L.append(f"| {name} | icp | {m['n_points'] / 1e6:.2f} M | {m['runtime_s']:.1f} | "
                     f"{t['load_drive']:.1f} (load_drive) | | | | {t['georeference']:.1f} | "
                     f"voxel {t['voxel']:.1f}, normals {t['normals']:.1f} | | | ICP {t['icp']:.1f} "
                     f"| | {t['apply']:.1f} | {m['points_per_s'] / 1e6:.2f} | {m['peak_rss_mb']:.0f} |")
    sc = doc.get("scaling")
    if sc:
        L += ["", "## Scaling (joint mode)", "",
              f"{sc['small']} {sc['points'][0] / 1e6:.2f} M points: {sc['runtime_s'][0]:.1f} s "
              f"({sc['s_per_mpoint'][0]:.2f} s per M points, {sc['iterations'][0]} iterations); "
              f"{sc['large']} {sc['points'][1] / 1e6:.2f} M points: {sc['runtime_s'][1]:.1f} s "
              f"({sc['s_per_mpoint'][1]:.2f} s per M points, {sc['iterations'][1]} iterations). "
              f"Ratio per M points {sc['ratio_per_mpoint']:.2f}, per M points and iteration "
              f"{sc['ratio_per_mpoint_per_iteration']:.2f}; runtime ~ N^{sc['exponent']:.2f}."]
    L += ["", "## Targets", "", "| target | measured | threshold | verdict | detail |",
          "|---|---:|---:|---|---|"]
    for t in doc["targets"]:
        meas = "-" if t["measured"] is None else f"{t['measured']:.3g}"
        L.append(f"| {t['name']} | {meas} {t['unit']} | {t['threshold']:g} | "
                 f"{'PASS' if t['pass'] else 'MISS'} | {t['detail']} |")
    L += ["", "City-scale runs, measured by hand (`/usr/bin/time -v graphcal calibrate`): "
          "bench/city.md. Spinning lidars (the demo and a GNSS outage on three seeds): "
          "bench/spinning.md (scripts/bench_spinning.py)."]
    return "\n".join(L) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a tiny matrix (< 60 s), for the smoke test")
    ap.add_argument("--out", default=str(ROOT / "bench"), help="folder for results.json/.md")
    ap.add_argument("--only", nargs="*", help="run only these scenarios of the matrix (with "
                    "--quick: quick, quick_long)")
    ap.add_argument("--scenario", help="(child) scenario name")
    ap.add_argument("--method", help="(child) simulate, joint, boresight-only, strip, icp, micro")
    ap.add_argument("--config", help="(child) simulation config")
    ap.add_argument("--sim-dir", help="(child) simulation folder")
    ap.add_argument("--json", help="(child) where to write the child's JSON")
    args = ap.parse_args()

    if args.scenario:
        if not args.method:  # one whole scenario in this process
            config, methods = FULL[args.scenario]
            out = Path(args.json).parent if args.json else ROOT / "bench"
            res = run_matrix({args.scenario: (config, methods)}, out / "out")
            Path(args.json or out / f"{args.scenario}.json").write_text(
                json.dumps(clean(res), indent=1))
            return
        child(args)
        return

    out = Path(args.out)
    work = out / "out"
    t0 = time.perf_counter()
    if args.quick:
        work.mkdir(parents=True, exist_ok=True)
        small, large = work / "quick.toml", work / "quick_long.toml"
        small.write_text(QUICK_TOML.format(seed=2, length=40.0))
        large.write_text(QUICK_TOML.format(seed=2, length=80.0))
        matrix = {"quick": (small, ["joint", "boresight-only", "strip", "icp", "micro"]),
                  "quick_long": (large, ["joint"])}
        matrix = {k: v for k, v in matrix.items() if not args.only or k in args.only}
        names = ("quick", "quick_long", "quick", "quick")
    else:
        matrix = {k: v for k, v in FULL.items() if not args.only or k in args.only}
        names = ("demo", "large", "weak_gnss", "demo")
    print(f"graphcal bench: {', '.join(matrix)} -> {out}", flush=True)
    results = run_matrix(matrix, work)
    summary = summarise(results, *names)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip() or "?"
    doc = {
        "meta": {"date": time.strftime("%Y-%m-%d %H:%M"), "quick": args.quick,
                 "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
                            f"python {platform.python_version()}",
                 "commit": commit, "total_s": time.perf_counter() - t0,
                 "icp": {"voxel_m": ICP_VOXEL_M, "stages": ICP_STAGES, "reference_run": 0},
                 "seed_protocol": SEED_PROTOCOL},
        "scenarios": results,
        "scaling": summary["scaling"],
        "targets": summary["targets"],
    }
    doc["meta"]["code_versions"] = sorted({
        f"{m['code']['commit']}/{m['code']['graphcal_sha256']}"
        for sc in results.values() for m in list(sc["methods"].values()) + [sc.get("micro") or {}]
        if isinstance(m, dict) and "code" in m})
    doc = clean(doc)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    md = markdown(doc)
    (out / "results.md").write_text(md)
    print(md)
    print(f"total {time.perf_counter() - t0:.0f} s; wrote {out / 'results.json'}, "
          f"{out / 'results.md'}")


if __name__ == "__main__":
    main()
