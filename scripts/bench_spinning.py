"""Spinning lidars against the simulator's truth: the demo and a GNSS outage on three seeds.

    .venv/bin/python scripts/bench_spinning.py            # -> bench/spinning.json, bench/spinning.md
    .venv/bin/python scripts/bench_spinning.py --jobs 2   # two calibrations at a time

Drives: configs/spinning_demo.toml (good GNSS), the same with perfect navigation (demo_perfect:
no navigation error, the smrmsg unchanged, so what is left is the estimator's own bias) and
configs/spinning_outage.toml (the smrmsg and the navigation errors raised to 0.3 m over half of
each pass) on seeds 10, 11 and 12. Each drive
is simulated into bench/out/spinning/<drive>/ (reused while its config and graphcal/simulate/*.py
are unchanged) and calibrated in a child process (its peak RSS from ``os.wait4``), with kiss-icp's
odometry factors as by default (``"weak"``: on the outage's node steps) and, on the outage
drives, without them (``"off"``).

Measured against issue 10's targets: rotation within 0.01 deg per angle and 3 sigma, the yaw at
least 10x closer than kiss-icp + hand-eye alone, the horizontal lever arm within 5 mm, the clock
offset within 0.5 ms, about 400 scans in under 90 s; and the outage: its RMS position error after
the calibration against the navigation's.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from bench import clean, code_identity

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / "bench" / "out" / "spinning"

ROTATION_TOLERANCE_DEG = 0.01
LEVER_TOLERANCE_M = 0.005
CLOCK_TOLERANCE_S = 0.0005
WEAK_SIGMA_M = 0.05  # a node whose smrmsg is above this is inside the outage

# name: (config, seed, [navigation] overrides). demo_perfect is the demo without navigation
# errors (the smrmsg still says 2 cm): what is left there is the estimator's own bias.
DRIVES = {"demo": ("configs/spinning_demo.toml", 10, {}),
          "demo_perfect": ("configs/spinning_demo.toml", 10, {"zero_errors": True})}
DRIVES.update({f"outage_s{seed}": ("configs/spinning_outage.toml", seed, {})
               for seed in (10, 11, 12)})


def drive_config(name: str) -> dict:
    path, seed, navigation = DRIVES[name]
    cfg = tomllib.loads((ROOT / path).read_text())
    cfg["seed"] = seed
    cfg.setdefault("navigation", {}).update(navigation)
    return cfg


def stamp(cfg: dict) -> str:
    h = hashlib.sha256(json.dumps(cfg, sort_keys=True).encode())
    for src in sorted((ROOT / "graphcal" / "simulate").glob("*.py")):
        h.update(src.read_bytes())
    return h.hexdigest()


# =================================================================================== child

def child_simulate(name: str, out_dir: Path) -> dict:
    from graphcal.simulate import parse_simulation_config, simulate

    out = simulate(parse_simulation_config(drive_config(name)), out_dir)
    return {"points": int(sum(out.points_per_run)), "scans": len(out.runs)}


def _rpy_error_mdeg(R: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    from graphcal.rotations import matrix_to_rpy

    return 1000 * np.degrees(matrix_to_rpy(np.asarray(R) @ np.asarray(R_true).T))


def child_calibrate(out_dir: Path, mode: str) -> dict:
    from graphcal.config import load_project
    from graphcal.evaluation import load_truth
    from graphcal.pipeline import calibrate

    project = load_project(out_dir / "project.toml", {"output": {"rerun": False},
                                                      "spinning": {"odometry_factors": mode}})
    t0 = time.perf_counter()
    calib = calibrate(project)
    wall = time.perf_counter() - t0
    truth, arrays = load_truth(out_dir / "truth.json")
    lidar = truth["lidar"]
    (name, s), = calib.result.scanners.items()
    R_true = np.array(lidar["R_body_lidar"])
    nodes = calib.problem.runs[0].node_times
    inside = (nodes > min(r.t.min() for r in calib.problem.runs)) & \
        (nodes < max(r.t.max() for r in calib.problem.runs))
    error = np.stack([np.interp(nodes, arrays["time"], arrays["position_error_local_m"][:, k])
                      for k in range(3)], -1)
    after = error + calib.solution.estimate.nodes[0][:, 3:]
    weak = np.interp(nodes, arrays["time"], arrays["position_sigma_m"][:, 0]) > WEAK_SIGMA_M

    def rms(x: np.ndarray) -> float | None:
        return float(np.sqrt(np.mean(np.sum(x**2, axis=1)))) if len(x) else None

    motions = calib.problem.motions
    return {
        "rotation_error_mdeg": _rpy_error_mdeg(s.rotation, R_true),
        "rotation_sigma_mdeg": 1000 * np.asarray(s.boresight_sigma_deg),
        "hand_eye_rotation_error_mdeg": _rpy_error_mdeg(s.hand_eye["rotation"], R_true),
        "lever_arm_error_mm": 1000 * (np.asarray(s.lever_arm_m) - lidar["lever_arm_m"]),
        "lever_arm_sigma_mm": 1000 * np.asarray(s.lever_arm_sigma_m),
        "clock_error_ms": 1000 * (s.time_offset_s - lidar["time_offset_s"]),
        "clock_sigma_ms": 1000 * s.time_offset_sigma_s,
        "good_rms_m": [rms(error[inside & ~weak]), rms(after[inside & ~weak])],
        "outage_rms_m": [rms(error[inside & weak]), rms(after[inside & weak])],
        "odometry_factors": None if motions is None else len(motions),
        "residual_std_m": [calib.result.residual_std_before_m, calib.result.residual_std_after_m],
        "notes": s.spinning_notes, "calibrate_s": wall, "code": code_identity(),
    }


def child(args) -> None:
    out_dir = Path(args.dir)
    data = (child_simulate(args.drive, out_dir) if args.child == "simulate"
            else child_calibrate(out_dir, args.mode))
    (out_dir / f"{args.child}_{args.mode}.json").write_text(json.dumps(clean(data), indent=1))


# ================================================================================== parent

def spawn(step: str, name: str, mode: str) -> dict:
    """One child; its JSON with its wall time and peak RSS (the child's own rusage)."""
    out_dir = WORK / name
    log = out_dir / f"{step}_{mode}.log"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", step, "--drive", name,
           "--mode", mode, "--dir", str(out_dir)]
    t0 = time.perf_counter()
    with log.open("w") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        return {"error": "\n".join(log.read_text().strip().splitlines()[-12:]), "wall_s": wall}
    data = json.loads((out_dir / f"{step}_{mode}.json").read_text())
    data.update({"wall_s": wall, "peak_rss_mb": usage.ru_maxrss / 1024.0})
    return data


def simulated(name: str) -> dict:
    out_dir = WORK / name
    out_dir.mkdir(parents=True, exist_ok=True)
    key = stamp(drive_config(name))
    marker = out_dir / "config.sha256"
    sim = out_dir / "simulate_-.json"
    if marker.is_file() and marker.read_text() == key and sim.is_file():
        print(f"  {name}: simulation reused", flush=True)
        return json.loads(sim.read_text())
    result = spawn("simulate", name, "-")
    if "error" not in result:
        marker.write_text(key)
    print(f"  {name}: simulated in {result['wall_s']:.0f} s", flush=True)
    return result


def verdicts(r: dict) -> list[str]:
    """What the drive misses of issue 10's targets."""
    if "error" in r:
        return ["error"]
    miss = []
    rot, sig = np.abs(r["rotation_error_mdeg"]), np.asarray(r["rotation_sigma_mdeg"])
    if np.any(rot > 1000 * ROTATION_TOLERANCE_DEG) or np.any(rot > 3 * sig):
        miss.append("rotation")
    if abs(r["rotation_error_mdeg"][2]) * 10 > abs(r["hand_eye_rotation_error_mdeg"][2]):
        miss.append("yaw vs hand-eye")
    if np.any(np.abs(r["lever_arm_error_mm"][:2]) > 1000 * LEVER_TOLERANCE_M):
        miss.append("lever arm")
    if abs(r["clock_error_ms"]) > 1000 * CLOCK_TOLERANCE_S:
        miss.append("clock")
    return miss


def _v(values, fmt="{:+.1f}") -> str:
    return " / ".join(fmt.format(v) for v in values)


def _cm(pair) -> str:
    if pair is None or pair[0] is None:
        return "-"
    return f"{100 * pair[0]:.1f} -> {100 * pair[1]:.1f}"


def markdown(doc: dict) -> str:
    meta = doc["meta"]
    L = [f"# Spinning lidars against the simulator's truth ({meta['date']}, {meta['machine']}, "
         f"commit {meta['commit']})", "",
         "Drives: configs/spinning_demo.toml (demo_perfect: the same without navigation errors, "
         "the smrmsg unchanged) and configs/spinning_outage.toml (seeds 10-12). "
         "Mode: `[spinning] odometry_factors` (weak: kiss-icp's motion over the outage's node "
         "steps, the default; off: none). Targets (issue 10): rotation within 10 mdeg per angle "
         "and 3 sigma, yaw 10x closer than the hand-eye alone, horizontal lever arm within 5 mm, "
         "clock within 0.5 ms. Script: scripts/bench_spinning.py.", "",
         "| drive | mode | scans / points | rotation error [mdeg] (sigma) | hand-eye [mdeg] | "
         "lever arm error [mm] (sigma) | clock error [ms] (sigma) | good GNSS [cm] | outage [cm] "
         "| factors | wall [s] | RSS [MB] | verdict |",
         "|---|---|---|---|---|---|---|---|---|---:|---:|---:|---|"]
    for name, entry in doc["drives"].items():
        sim = entry["simulate"]
        for mode, r in entry["calibrate"].items():
            if "error" in r:
                L.append(f"| {name} | {mode} | | error: {r['error'].splitlines()[-1]} |"
                         " | | | | | | | | FAIL |")
                continue
            miss = verdicts(r)
            L.append(
                f"| {name} | {mode} | {sim.get('scans')} / {sim.get('points', 0) / 1e6:.2f} M | "
                f"{_v(r['rotation_error_mdeg'])} ({_v(r['rotation_sigma_mdeg'], '{:.1f}')}) | "
                f"{_v(r['hand_eye_rotation_error_mdeg'], '{:+.0f}')} | "
                f"{_v(r['lever_arm_error_mm'])} ({_v(r['lever_arm_sigma_mm'], '{:.1f}')}) | "
                f"{r['clock_error_ms']:+.2f} ({r['clock_sigma_ms']:.2f}) | "
                f"{_cm(r['good_rms_m'])} | {_cm(r['outage_rms_m'])} | "
                f"{'-' if r['odometry_factors'] is None else r['odometry_factors']} | "
                f"{r['wall_s']:.0f} | {r['peak_rss_mb']:.0f} | "
                f"{'PASS' if not miss else 'MISS: ' + ', '.join(miss)} |")
    L += ["", "Good GNSS / outage: RMS 3D position error of the navigation and of the corrected "
          "trajectory at the nodes outside / inside the raised smrmsg. The lever arm's height is "
          "not determined on these flat drives (reported so, its sigma about 47 mm) and is not a "
          "target. Wall and RSS: the calibrate child alone (reading, kiss-icp, the graph)."]
    return "\n".join(L) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=1, help="calibrations at a time")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--drive", help=argparse.SUPPRESS)
    parser.add_argument("--mode", default="-", help=argparse.SUPPRESS)
    parser.add_argument("--dir", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    t0 = time.perf_counter()
    # The children share the cores (as scripts/bench_matrix.py): BLAS threads = cores / jobs.
    threads = str(max(1, (os.cpu_count() or 1) // max(1, args.jobs)))
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, threads)
    sims = {name: simulated(name) for name in DRIVES}
    tasks = [(name, mode) for name in DRIVES
             for mode in (("weak", "off") if name.startswith("outage") else ("weak",))]

    def run(task):
        name, mode = task
        r = spawn("calibrate", name, mode)
        print(f"  {name} ({mode}): {r['wall_s']:.0f} s -> "
              f"{'PASS' if not verdicts(r) else 'MISS ' + ', '.join(verdicts(r))}", flush=True)
        return task, r

    with ThreadPoolExecutor(max_workers=max(args.jobs, 1)) as pool:
        results = dict(pool.map(run, tasks))
    ident = code_identity()
    doc = {"meta": {"date": time.strftime("%Y-%m-%d %H:%M"), "machine":
                    f"{os.uname().machine}, {os.cpu_count()} cores",
                    "commit": ident.get("commit", "?"), "seconds": time.perf_counter() - t0},
           "drives": {name: {"simulate": sims[name],
                             "calibrate": {mode: results[(name, mode)]
                                           for (n, mode) in tasks if n == name}}
                      for name in DRIVES}}
    out = ROOT / "bench"
    (out / "spinning.json").write_text(json.dumps(clean(doc), indent=1))
    (out / "spinning.md").write_text(markdown(doc))
    print(f"wrote {out / 'spinning.json'}, {out / 'spinning.md'} "
          f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
