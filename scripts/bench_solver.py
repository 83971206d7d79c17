"""Time one calibration and check it against the truth: the solver core's benchmark (issue 11).

    python scripts/bench_solver.py PROJECT.toml [--core blocks|custom] [--profile out.html]

Prints one JSON object: wall time of calibrate, the stage timings, each outer iteration's time
and correspondence count, the boresight error against the truth (truth.json beside the project:
graphcal's own simulator or an independent one), the trajectory accuracy, sigmas, the variance
components. Peak memory: run it under ``/usr/bin/time -v``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from graphcal.config import load_project
from graphcal.evaluation import compare_to_independent_truth, compare_to_truth
from graphcal.pipeline import calibrate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("project", type=Path)
    ap.add_argument("--core", choices=["blocks", "custom"], default=None,
                    help="[solver] factor_core (default: the project's)")
    ap.add_argument("--optimizer", choices=["isam2", "lm"], default=None)
    ap.add_argument("--profile", type=Path, default=None, help="write a pyinstrument HTML here")
    args = ap.parse_args()

    solver: dict = {}
    if args.core:
        solver["factor_core"] = args.core
    if args.optimizer:
        solver["optimizer"] = args.optimizer
    overrides = {"output": {"rerun": False}, **({"solver": solver} if solver else {})}
    project = load_project(args.project, overrides=overrides)
    profiler = None
    if args.profile:
        from pyinstrument import Profiler
        profiler = Profiler(interval=0.002)
        profiler.start()
    t0 = time.perf_counter()
    calib = calibrate(project, "joint")
    wall = time.perf_counter() - t0
    if profiler is not None:
        profiler.stop()
        args.profile.write_text(profiler.output_html())
        print(profiler.output_text(unicode=False, color=False, show_all=False))

    sol, res = calib.solution, calib.result
    out: dict = {
        "project": str(args.project), "core": project.config.solver.factor_core
        if hasattr(project.config.solver, "factor_core") else "custom",
        "wall_s": round(wall, 2), "n_points": int(sum(len(r.t) for r in calib.problem.runs)),
        "timings_s": {k: round(v, 2) for k, v in sol.timings.items()},
        "iterations": [{"stage": h.stage, "n": h.n_correspondences, "s": round(h.runtime_s, 3),
                        "solve_s": round(h.solve_s, 3)} for h in sol.history],
        "variance_factor": sol.variance_factor,
        "prior_scale_median": (np.median(np.sqrt(sol.prior_variance), axis=0).tolist()
                               if sol.prior_variance is not None else None),
    }
    truth = args.project.parent / "truth.json"
    for name, sc in res.scanners.items():
        out[name] = {"rpy_deg": sc.boresight_rpy_deg.tolist(),
                     "sigma_deg": sc.boresight_sigma_deg.tolist()}
    if truth.is_file():
        if (args.project.parent / "truth.npz").is_file():
            cmp = compare_to_truth(calib, truth)
            out["trajectory_rms_m"] = [cmp.trajectory_rms_before_m, cmp.trajectory_rms_after_m]
        else:
            cmp = compare_to_independent_truth(calib, truth)
            out["trajectory_rms_m"] = cmp.trajectory_rms_after_m
        out["error_deg"] = {k: v.tolist() for k, v in cmp.boresight_error_deg.items()}
        out["error_sigma"] = {k: v.tolist() for k, v in cmp.sigma_ratio.items()}
    node_sigma = np.concatenate(sol.node_sigma)
    out["node_sigma_median"] = np.median(node_sigma, axis=0).tolist()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
