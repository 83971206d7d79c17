"""Time one calibration and check it against the truth: the solver core's benchmark (issue 11).

    python scripts/bench_solver.py PROJECT.toml [--core blocks|custom] [--profile out.html]
    python scripts/bench_solver.py --scaling

Prints one JSON object: wall time of calibrate, the stage timings, each outer iteration's time
and correspondence count, the boresight error against the truth (truth.json beside the project:
graphcal's own simulator or an independent one), the trajectory accuracy, sigmas, the variance
components. Peak memory: run it under ``/usr/bin/time -v``.

``--scaling`` times the covariance blocks (graphcal.covariance) on synthetic graphs shaped like a
drive's (six runs of K nodes along one street, each node tied to its neighbour and to the nodes
of the other runs at the same place, all to the boresight) for growing K, against the dense
inverse while it fits.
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


def scaling(sizes: tuple[int, ...] = (250, 500, 1000, 2000, 4000), runs: int = 6) -> None:
    """Covariance blocks of a drive-shaped linear graph: time per node stays flat."""
    import gtsam

    from graphcal.covariance import CliqueCovariance, fill_reducing_ordering

    rng = np.random.default_rng(0)
    unit6, unit3 = gtsam.noiseModel.Unit.Create(6), gtsam.noiseModel.Unit.Create(3)
    bore = gtsam.symbol("b", 0)
    for K in sizes:
        graph = gtsam.GaussianFactorGraph()
        key = [[gtsam.symbol("n", r * K + k) for k in range(K)] for r in range(runs)]
        for r in range(runs):
            graph.add(gtsam.JacobianFactor(key[r][0], np.eye(6), np.zeros(6), unit6))
            for k in range(K - 1):
                graph.add(gtsam.JacobianFactor(key[r][k], -np.eye(6), key[r][k + 1], np.eye(6),
                                               rng.normal(size=6), unit6))
        for _ in range(2 * runs * K):  # correspondences: two runs at one place and the boresight
            r0, r1 = rng.choice(runs, 2, replace=False)
            k = int(rng.integers(K))
            k1 = int(np.clip(k + rng.integers(-1, 2), 0, K - 1))
            graph.add(gtsam.JacobianFactor(key[r0][k], rng.normal(size=(3, 6)), key[r1][k1],
                                           rng.normal(size=(3, 6)), bore,
                                           rng.normal(size=(3, 3)), rng.normal(size=3), unit3))
        graph.add(gtsam.JacobianFactor(bore, np.eye(3), np.zeros(3), unit3))
        dims = {k: 6 for row in key for k in row} | {bore: 3}
        t0 = time.perf_counter()
        ordering = fill_reducing_ordering(graph, [bore])
        t1 = time.perf_counter()
        tree = graph.eliminateMultifrontal(ordering)
        t2 = time.perf_counter()
        cov = CliqueCovariance(tree, dims)
        sigma = np.array([np.diag(cov.block(k)) for row in key for k in row])
        t3 = time.perf_counter()
        n = runs * K
        row = {"nodes": n, "unknowns": 6 * n + 3, "colamd_s": round(t1 - t0, 3),
               "eliminate_s": round(t2 - t1, 3), "covariance_blocks_s": round(t3 - t2, 3),
               "blocks_us_per_node": round(1e6 * (t3 - t2) / n, 1),
               "largest_clique": max(cov.clique_sizes()), "kept_bytes_per_node": cov.nbytes // n}
        if 6 * n <= 12000:
            t3 = time.perf_counter()
            order = gtsam.Ordering()
            for k in dims:
                order.push_back(k)
            Q = np.linalg.inv(graph.hessian(order)[0])
            row["dense_inverse_s"] = round(time.perf_counter() - t3, 3)
            row["max_sigma_rel_diff"] = float(np.max(np.abs(
                np.sqrt(np.diag(Q)[:-3].reshape(-1, 6)) / np.sqrt(sigma) - 1)))
        print(json.dumps(row), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("project", type=Path, nargs="?")
    ap.add_argument("--scaling", action="store_true", help="time the covariance blocks only")
    ap.add_argument("--core", choices=["blocks", "custom"], default=None,
                    help="[solver] factor_core (default: the project's)")
    ap.add_argument("--covariance", choices=["sparse", "dense"], default=None,
                    help="[solver] covariance (default: the project's)")
    ap.add_argument("--optimizer", choices=["isam2", "lm"], default=None)
    ap.add_argument("--profile", type=Path, default=None, help="write a pyinstrument HTML here")
    args = ap.parse_args()
    if args.scaling:
        scaling()
        return
    if args.project is None:
        ap.error("a project file, or --scaling")

    solver: dict = {}
    if args.core:
        solver["factor_core"] = args.core
    if args.covariance:
        solver["covariance"] = args.covariance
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
        "project": str(args.project), "core": project.config.solver.factor_core,
        "covariance": project.config.solver.covariance,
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
