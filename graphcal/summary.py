"""From a solution to the result a surveyor reads: sigmas, verdicts, noise model and history.

    result = to_result(drive, problem, solution, runtime_s)   # CalibrationResult

Angles leave the adjustment in radians and enter the result in degrees; everything here is
bookkeeping, no estimation.
"""

from __future__ import annotations

import numpy as np

from graphcal.adjustment import Problem, Solution
from graphcal.drive import Drive
from graphcal.jackknife import Jackknife
from graphcal.model import RunGeometry
from graphcal.observability import boresight_verdicts
from graphcal.problem import node_accuracy
from graphcal.result import (
    CalibrationResult,
    IterationStats,
    NoiseModel,
    RunCorrection,
    ScannerResult,
)


def to_result(drive: Drive, problem: Problem, sol: Solution, runtime_s: float,
              jackknife: Jackknife | None = None) -> CalibrationResult:
    """The CalibrationResult of a solution: values, sigmas, verdicts, noise model and history.

    With a ``jackknife`` each angle's sigma is the largest of the formal, the run and the block
    jackknife one; an estimated lever arm's, the larger of the formal and the block one.
    """
    cfg = problem.config
    mode = cfg.solver.mode
    scanners: dict[str, ScannerResult] = {}
    warnings: list[str] = []
    for s, sc in enumerate(problem.scanners):
        formal = np.degrees(np.sqrt(np.clip(np.diag(sol.boresight_cov[s]), 0, None)))
        held = None
        if sol.held_navigation_cov is not None:  # the trajectory held: its errors count too
            held = np.degrees(np.sqrt(np.clip(np.diag(sol.boresight_cov[s]
                                                      + sol.held_navigation_cov[s]), 0, None)))
        spread = (jackknife.sigma_deg[s] if jackknife is not None
                  and jackknife.sigma_deg is not None else None)
        block = (jackknife.block_sigma_deg[s] if jackknife is not None
                 and jackknife.block_sigma_deg is not None else None)
        sigma = formal if spread is None else np.maximum(formal, spread)
        if held is not None:
            sigma = np.maximum(sigma, held)
        if block is not None:
            sigma = np.maximum(sigma, block)
        cond = np.degrees(sol.boresight_cond_sigma[s])
        obs = boresight_verdicts(sigma, cond, cfg.solver.boresight_prior_sigma_deg, mode,
                                 [r for r in problem.runs if r.scanner == s],
                                 spinning=drive.spinning is not None) \
            if sc.estimate_boresight else []
        if obs:  # a verdict may widen a sigma (roll with one driving direction: the prior's)
            sigma = np.maximum(sigma, [o.sigma_deg for o in obs])
        lever_formal = (np.sqrt(np.clip(np.diag(sol.lever_cov[s]), 0, None))
                        if sol.lever_cov[s] is not None else None)
        lever_block = (jackknife.block_lever_sigma_m[s] if lever_formal is not None
                       and block is not None and jackknife.block_lever_sigma_m is not None
                       else None)
        lever_sigma = lever_formal if lever_block is None else np.maximum(lever_formal,
                                                                           lever_block)
        scanners[sc.name] = ScannerResult(
            name=sc.name, boresight_rpy_deg=np.degrees(sol.estimate.boresight_rpy[s]),
            boresight_sigma_deg=sigma if sc.estimate_boresight else np.full(3, np.nan),
            lever_arm_m=sol.estimate.lever_arm[s].copy(), lever_arm_sigma_m=lever_sigma,
            nominal_boresight_rpy_deg=np.degrees(sc.boresight_rpy),
            estimated=sc.estimate_boresight, observability=obs,
            formal_sigma_deg=(formal if spread is not None or block is not None
                              or held is not None or np.any(sigma > formal) else None),
            jackknife_sigma_deg=spread,
            jackknife_groups=jackknife.groups if jackknife is not None and spread is not None
            and jackknife.grouped else None,
            block_jackknife_sigma_deg=block,
            jackknife_blocks=jackknife.blocks if block is not None else None,
            lever_arm_formal_sigma_m=lever_formal if lever_block is not None else None,
            lever_arm_block_jackknife_sigma_m=lever_block)
        for o in obs:
            if o.verdict != "determined":
                warnings.append(f"{sc.name} {o.angle}: {o.verdict} ({o.note})")
    warnings.extend(sol.warnings)
    if mode == "boresight-only":
        warnings.append("boresight-only: the trajectory is held as given, so the sigmas ignore "
                        "the navigation errors and are far too optimistic")
    history = [IterationStats(h.iteration, h.rms_m, h.n_correspondences,
                              {sc.name: np.degrees(h.boresight_rpy[s]).tolist()
                               for s, sc in enumerate(problem.scanners)}, h.sigma0, h.runtime_s,
                              h.stage, h.gate_m, h.n_outliers,
                              None if h.prior_variance is None else
                              np.sqrt(np.median(h.prior_variance, axis=0)).tolist())
               for h in sol.history]
    prior_scale = None
    if sol.prior_variance is not None:
        group_runs: dict[int, list[str]] = {}
        for r in problem.runs:
            group_runs.setdefault(r.group, []).append(r.name)
        prior_scale = {"+".join(names): np.sqrt(sol.prior_variance[g]).tolist()
                       for g, names in sorted(group_runs.items())}
    noise_model = NoiseModel(sol.variance_factor, prior_scale, sol.predicted_std_m,
                             sol.converged, None if sol.correlation_time_s is None
                             else [float(t) for t in sol.correlation_time_s])
    corrections = [run_correction(drive, problem, sol, r) for r in problem.runs]
    timings = dict(drive.timings)
    timings.update({k: v for k, v in sol.timings.items() if k != "total"})
    return CalibrationResult(
        mode=mode, optimizer=cfg.solver.optimizer, scanners=scanners,
        observations=len(sol.correspondences),
        residual_std_before_m=float(np.sqrt(np.mean(sol.residuals_before ** 2))),
        residual_std_after_m=float(np.sqrt(np.mean(sol.residuals_after ** 2))),
        sigma0=sol.sigma0, observation_sigma_m=float(np.median(sol.observation_sigma)),
        iterations=sol.iterations, runtime_s=runtime_s, timings_s=timings,
        n_patches=int(sum(len(p) for p in sol.patches)),
        n_points=int(sum(len(r) for r in problem.runs)),
        settings={
            "min_change_m": cfg.solver.min_change_m,
            "search_radius_m": cfg.matching.search_radius_m,
            "angle_tolerance_deg": cfg.matching.angle_tolerance_deg,
            "max_normal_distance_m": cfg.matching.max_normal_distance_m,
            "max_correspondences": cfg.matching.max_correspondences,
            "cell_size_m": cfg.patches.cell_size_m, "node_interval_s": cfg.solver.node_interval_s,
            "weak_node_interval_s": cfg.solver.weak_node_interval_s,
            "correlation_time_s": cfg.solver.correlation_time_s,
            "robust_kernel": cfg.solver.robust_kernel,
        },
        residuals_before_m=sol.residuals_before, residuals_after_m=sol.residuals_after,
        normals=sol.correspondences.normal, history=history, corrections=corrections,
        warnings=warnings, noise_model=noise_model,
    )



def run_correction(drive: Drive, problem: Problem, sol: Solution, run: RunGeometry
                   ) -> RunCorrection:
    """The corrections of ``run`` at its group's nodes inside its time span (and the one node
    either side), with the position sigmas before (smrmsg) and after the adjustment."""
    nt, g = run.node_times, run.group
    inside = np.flatnonzero((nt >= run.t.min()) & (nt <= run.t.max())) if len(run.t) else []
    lo = max(int(inside[0]) - 1, 0) if len(inside) else 0
    hi = min(int(inside[-1]) + 2, len(nt)) if len(inside) else len(nt)
    return group_correction(drive, problem, sol, run.name, g, slice(lo, hi))


def group_correction(drive: Drive, problem: Problem, sol: Solution, name: str, g: int,
                     k: slice = slice(None)) -> RunCorrection:
    """The corrections of node group g at its nodes ``k``, with the position sigmas before
    (smrmsg) and after the adjustment (None with the trajectory held)."""
    nt = problem.node_times[g][k]
    nodes = sol.estimate.nodes[g][k]
    before = node_accuracy(drive.local, nt, problem.node_priors[g].covariance[k])[0]
    after = (node_accuracy(drive.local, nt, sol.node_cov[g][k])[0]
             if problem.estimate_trajectory and sol.node_cov else None)
    return RunCorrection(name, nt, nodes[:, :3], nodes[:, 3:], before, after)
