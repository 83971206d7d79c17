"""The calibration pipeline, a table of contents: read, frame, un-georeference, adjust, report.

    drive = load_drive(project)                  # trajectory, accuracy, runs in the scanner frame
    problem = build_problem(drive, mode)        # RunGeometry per run, node priors, scanners
    solution = Adjustment(problem).solve()      # patches -> matches -> factor graph, iterated
    result = to_result(drive, problem, solution) # CalibrationResult: protocol, json, plots
    write_outputs(...)                          # calibration.json, protocol.txt, png, SBET, LAS

Stage functions take data and config and return dataclasses; they never print or exit.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from graphcal.adjustment import Adjustment, NodePrior, Problem, ScannerSetup, Solution
from graphcal.config import Project
from graphcal.errors import ConfigError, InputError
from graphcal.geodesy import LocalFrame
from graphcal.georeference import Mounting, ungeoreference
from graphcal.io.csv_trajectory import read_trajectory
from graphcal.io.las import PointCloud, read_points, split_by_point_source_id, write_like
from graphcal.io.sbet import read_smrmsg, write_sbet
from graphcal.model import Estimate, RunGeometry, georeference_run, node_times_for, rotate_vectors
from graphcal.rerun_bridge import Recorder, densest_facade
from graphcal.result import (
    ANGLES,
    AngleObservability,
    CalibrationResult,
    IterationStats,
    NoiseModel,
    RunCorrection,
    ScannerResult,
)
from graphcal.trajectory import LocalTrajectory, Trajectory, TrajectoryAccuracy

Array = NDArray[np.float64]
Progress = Callable[[str, float], None]

# Observability verdicts: a posterior sigma above this share of the prior means the data did not
# determine the angle; above WEAK_SIGMA_DEG, or above WEAK_INFLATED_SIGMA_DEG while inflated
# WEAK_INFLATION times by the trajectory unknowns, it is weak.
NOT_DETERMINED_RATIO = 0.5
WEAK_SIGMA_DEG = 0.01
WEAK_INFLATION = 30.0
WEAK_INFLATED_SIGMA_DEG = 0.005


@dataclass
class Run:
    """One run (strip) in the scanner frame, with what is needed to write it back corrected."""

    name: str
    scanner: int
    path: Path
    x_scanner: Array  # (N, 3) SOCS metres
    t: Array  # (N,) GPS seconds of week
    cloud: PointCloud
    file_index: NDArray[np.int64] | None = None  # indices in the file when split by source id


@dataclass
class Drive:
    project: Project
    frame: LocalFrame
    trajectory: Trajectory
    local: LocalTrajectory
    accuracy: TrajectoryAccuracy | None
    mountings: list[Mounting]
    runs: list[Run]
    timings: dict[str, float] = field(default_factory=dict)


def _noop(_: str, __: float) -> None:
    return None


def load_drive(project: Project, progress: Progress = _noop) -> Drive:
    """Read the trajectory, its accuracy and every run, and bring the runs into the scanner frame."""
    cfg = project.config
    t0 = time.perf_counter()
    progress("reading the trajectory", 0.0)
    trajectory = read_trajectory(project.resolve(cfg.trajectory.path), cfg.trajectory)
    accuracy = (read_smrmsg(project.resolve(cfg.trajectory.accuracy))
                if cfg.trajectory.accuracy else None)
    f = cfg.frame
    if None in (f.origin_lat_deg, f.origin_lon_deg, f.origin_height_m) and any(
            v is not None for v in (f.origin_lat_deg, f.origin_lon_deg, f.origin_height_m)):
        raise ConfigError(f"{project.path}: give all of [frame] origin_lat_deg, origin_lon_deg "
                          "and origin_height_m, or none")
    if f.origin_lat_deg is not None:
        frame = LocalFrame(np.radians(f.origin_lat_deg), np.radians(f.origin_lon_deg),
                           float(f.origin_height_m))
    else:
        mid = len(trajectory) // 2
        frame = LocalFrame(float(trajectory.lat[mid]), float(trajectory.lon[mid]),
                           float(trajectory.height[mid]))
    local = trajectory.in_frame(frame, cfg.trajectory.gap_factor)
    timings = {"read_trajectory": time.perf_counter() - t0}

    mountings, runs = [], []
    n_files = sum(len(s.runs) for s in cfg.scanner)
    done = 0
    t_read = t_georef = 0.0
    for s, sc in enumerate(cfg.scanner):
        mounting = Mounting.from_degrees(sc.lever_arm_m, sc.rotation, sc.boresight_rpy_deg,
                                         name=sc.name)
        mountings.append(mounting)
        for rel in sc.runs:
            path = project.resolve(rel)
            progress(f"reading {path.name}", done / max(n_files, 1))
            ta = time.perf_counter()
            # Scanner-frame files carry their own (engineering) CRS record: [frame] crs is for
            # georeferenced files only.
            crs = None if sc.points_frame == "scanner" else cfg.frame.crs
            cloud = read_points(path, crs=crs, gps_week=cfg.trajectory.gps_week)
            _check_week(cloud, trajectory, path)
            t_read += time.perf_counter() - ta
            parts = (split_by_point_source_id(cloud) if sc.split_by_point_source_id
                     else [(None, cloud)])
            for source_id, part in parts:
                tb = time.perf_counter()
                name = path.stem if source_id is None else f"{path.stem}_{source_id}"
                if sc.points_frame == "scanner":
                    x_scanner = part.xyz
                else:
                    p_local = frame.ecef_to_local(part.crs.to_ecef(*part.xyz.T, source=str(path)))
                    x_scanner = ungeoreference(p_local, part.gps_time, local, mounting,
                                               source=str(path))
                index = (np.flatnonzero(cloud.point_source_id == source_id)
                         if source_id is not None else None)
                runs.append(Run(name, s, path, x_scanner, part.gps_time, part, index))
                t_georef += time.perf_counter() - tb
            done += 1
    if len({r.name for r in runs}) != len(runs):  # e.g. run_1.las of two scanners
        for r in runs:
            r.name = f"{cfg.scanner[r.scanner].name}_{r.name}"
    if len({r.name for r in runs}) != len(runs):
        raise ConfigError(f"{project.path}: a run file is listed twice; list each file once")
    timings["read_points"] = t_read
    timings["ungeoreference"] = t_georef
    return Drive(project, frame, trajectory, local, accuracy, mountings, runs, timings)


def _check_week(cloud: PointCloud, trajectory: Trajectory, path: Path) -> None:
    if cloud.time_encoding == "adjusted" and trajectory.gps_week is not None \
            and cloud.gps_week is not None and cloud.gps_week != trajectory.gps_week:
        raise InputError(f"{path}: points are from GPS week {cloud.gps_week}, the trajectory "
                         f"from week {trajectory.gps_week}; check [trajectory] gps_week")


# ------------------------------------------------------------------------------------ problem

def node_priors(local: LocalTrajectory, accuracy: TrajectoryAccuracy | None, node_times: Array,
                default_pos_m: list[float], default_att_deg: list[float]) -> NodePrior:
    """Covariance of [theta, d] at each node from the navigation's own accuracy.

    Position RMS is north/east/down, reordered to east/north/up. Roll and pitch RMS are about the
    body's x and y axes and heading RMS about the vertical: the rotation-vector covariance in the
    local frame is R_local_body diag(roll^2, pitch^2, heading^2) R_local_body^T.
    """
    if accuracy is not None:
        pos, att = accuracy.at(node_times)
    else:
        pos = np.tile(np.asarray(default_pos_m, float), (len(node_times), 1))
        att = np.tile(np.radians(np.asarray(default_att_deg, float)), (len(node_times), 1))
    pos = np.maximum(pos, 1e-4)
    att = np.maximum(att, np.radians(1e-4))
    _, R = local.interpolate(np.clip(node_times, local.time[0], local.time[-1]), source="nodes")
    cov = np.zeros((len(node_times), 6, 6))
    cov[:, :3, :3] = np.einsum("nij,nj,nkj->nik", R, att**2, R)
    sigma_enu = pos[:, [1, 0, 2]]
    cov[:, 3:, 3:] = np.einsum("nj,jk->njk", sigma_enu**2, np.eye(3))
    # Whitened channels roll, pitch, heading (body axes) and east, north, up: W cov W^T = I.
    whitening = np.zeros_like(cov)
    whitening[:, :3, :3] = np.swapaxes(R, 1, 2) / att[:, :, None]
    whitening[:, 3:, 3:] = np.einsum("nj,jk->njk", 1.0 / sigma_enu, np.eye(3))
    return NodePrior(cov, whitening)


def node_groups(spans: list[tuple[float, float]]) -> tuple[list[int], list[tuple[float, float]]]:
    """Runs whose time spans overlap share one group of trajectory nodes (one trajectory).

    Returns the group of each run and each group's time span, groups in time order.
    """
    order = sorted(range(len(spans)), key=lambda i: spans[i][0])
    group_of = [0] * len(spans)
    merged: list[list[float]] = []
    for i in order:
        t0, t1 = spans[i]
        if merged and t0 <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], t1)
        else:
            merged.append([t0, t1])
        group_of[i] = len(merged) - 1
    return group_of, [(a, b) for a, b in merged]


def build_problem(drive: Drive, mode: str, boresight_deg: dict[str, Array] | None = None,
                  lever_arm: dict[str, Array] | None = None, only: list[int] | None = None
                  ) -> Problem:
    """The adjustment problem for a mode: joint, boresight-only or strip.

    ``boresight_deg`` / ``lever_arm`` replace the project's mounting per scanner name (strip
    adjustment with a calibration); ``only`` restricts the problem to some of the drive's runs.
    """
    cfg = drive.project.config
    solver = cfg.solver
    chosen = [drive.runs[i] for i in (only if only is not None else range(len(drive.runs)))]
    group_of, spans = node_groups([(float(r.t.min()), float(r.t.max())) for r in chosen])
    group_times = [node_times_for(t0, t1, solver.node_interval_s) for t0, t1 in spans]
    priors = [node_priors(drive.local, drive.accuracy, times, solver.default_position_sigma_m,
                          solver.default_attitude_sigma_deg) for times in group_times]
    runs = []
    for i, run in enumerate(chosen):
        p_nav, R_nav = drive.local.interpolate(run.t, source=str(run.path))
        C = drive.mountings[run.scanner].C
        g = group_of[i]
        runs.append(RunGeometry(run.name, g, run.scanner, run.t, run.x_scanner @ C.T, p_nav,
                                R_nav, group_times[g]))
    scanners = []
    for s, sc in enumerate(cfg.scanner):
        m = drive.mountings[s]
        rpy = m.boresight_rpy
        if boresight_deg and sc.name in boresight_deg:
            rpy = np.radians(np.asarray(boresight_deg[sc.name], float))
        arm = m.lever_arm if not (lever_arm and sc.name in lever_arm) else \
            np.asarray(lever_arm[sc.name], float)
        estimate = mode != "strip" and not sc.reference
        scanners.append(ScannerSetup(sc.name, rpy, arm, estimate_boresight=estimate,
                                     estimate_lever_arm=estimate and solver.estimate_lever_arm))
    run_pairs = None
    chosen_ref = [cfg.scanner[r.scanner].reference for r in chosen]
    if any(chosen_ref) and not all(chosen_ref):
        # Reference scanners' runs only anchor the others: no pair of two reference runs.
        ref = np.array([cfg.scanner[r.scanner].reference for r in chosen])
        run_pairs = ~(ref[:, None] & ref[None, :])
    cfg_mode = cfg.model_copy(deep=True)
    cfg_mode.solver.mode = mode
    return Problem(runs, scanners, priors, cfg_mode, estimate_trajectory=mode != "boresight-only",
                   run_pairs=run_pairs)


# ------------------------------------------------------------------------------------- result

def observability(sigma_deg: Array, cond_sigma_deg: Array, prior_deg: float, mode: str
                  ) -> list[AngleObservability]:
    out = []
    for k, angle in enumerate(ANGLES):
        sigma, cond = float(sigma_deg[k]), float(cond_sigma_deg[k])
        inflation = sigma / cond if cond > 0 else 1.0
        if sigma > NOT_DETERMINED_RATIO * prior_deg:
            verdict = "not determined"
            note = (f"the data add little to the {prior_deg:g} deg prior: no pair of runs sees "
                    f"a {angle} error differently (one driving direction, or parallel planes)")
        elif sigma > WEAK_SIGMA_DEG or (mode == "joint" and inflation > WEAK_INFLATION
                                         and sigma > WEAK_INFLATED_SIGMA_DEG):
            verdict = "weak"
            trades = ("lateral shifts of the trajectory nodes" if angle == "yaw"
                      else f"the nodes' {angle} corrections")
            note = (f"sigma {sigma:.4f} deg, {inflation:.0f}x the value with the trajectory held: "
                    f"it trades with {trades}; add runs at forward/backward frame angles, "
                    "turned facades or side walls")
        else:
            verdict = "determined"
            note = ""
        out.append(AngleObservability(angle, sigma, prior_deg, verdict, note))
    return out


def one_driving_direction(runs: list[RunGeometry]) -> bool:
    """True when every run's mean forward direction is within 90 deg of every other's."""
    forward = np.array([r.R_nav[:, :2, 0].mean(axis=0) for r in runs])
    if len(forward) < 2:
        return True
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    return bool(np.all(forward @ forward.T > 0.0))


def to_result(drive: Drive, problem: Problem, sol: Solution, runtime_s: float) -> CalibrationResult:
    cfg = problem.config
    mode = cfg.solver.mode
    scanners: dict[str, ScannerResult] = {}
    warnings: list[str] = []
    for s, sc in enumerate(problem.scanners):
        sigma = np.degrees(np.sqrt(np.clip(np.diag(sol.boresight_cov[s]), 0, None)))
        cond = np.degrees(sol.boresight_cond_sigma[s])
        obs = observability(sigma, cond, cfg.solver.boresight_prior_sigma_deg, mode) \
            if sc.estimate_boresight else []
        if obs and one_driving_direction([r for r in problem.runs if r.scanner == s]):
            obs[0].verdict = "not determined"
            obs[0].note = ("every run drives the same way: a roll error moves all runs alike, "
                           "so nothing separates it (the seed's protocol needs opposite "
                           "directions); the sigma is formal only")
        lever_sigma = (np.sqrt(np.clip(np.diag(sol.lever_cov[s]), 0, None))
                       if sol.lever_cov[s] is not None else None)
        scanners[sc.name] = ScannerResult(
            name=sc.name, boresight_rpy_deg=np.degrees(sol.estimate.boresight_rpy[s]),
            boresight_sigma_deg=sigma if sc.estimate_boresight else np.full(3, np.nan),
            lever_arm_m=sol.estimate.lever_arm[s].copy(), lever_arm_sigma_m=lever_sigma,
            nominal_boresight_rpy_deg=np.degrees(sc.boresight_rpy),
            estimated=sc.estimate_boresight, observability=obs)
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
                             sol.converged)
    corrections = [RunCorrection(r.name, r.node_times, sol.estimate.nodes[r.group][:, :3],
                                 sol.estimate.nodes[r.group][:, 3:]) for r in problem.runs]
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
            "correlation_time_s": cfg.solver.correlation_time_s,
            "robust_kernel": cfg.solver.robust_kernel,
        },
        residuals_before_m=sol.residuals_before, residuals_after_m=sol.residuals_after,
        normals=sol.correspondences.normal, history=history, corrections=corrections,
        warnings=warnings, noise_model=noise_model,
    )


@dataclass
class Calibration:
    """What :func:`calibrate` returns: the result and what is needed to export corrected data."""

    result: CalibrationResult
    drive: Drive
    problem: Problem
    solution: Solution


def calibrate(project: Project, mode: str | None = None, *, recorder: Recorder | None = None,
              progress: Progress = _noop, boresight_deg: dict[str, Array] | None = None,
              lever_arm: dict[str, Array] | None = None) -> Calibration:
    """Calibrate (or strip-adjust) a project; nothing is written here."""
    start = time.perf_counter()
    recorder = recorder or Recorder.disabled()
    mode = mode or project.config.solver.mode
    drive = load_drive(project, progress)
    reference = [sc.reference for sc in project.config.scanner]
    if any(reference) and not all(reference) and mode != "strip":
        return _calibrate_against_reference(project, drive, mode, recorder, progress,
                                             boresight_deg, lever_arm, start)
    problem = build_problem(drive, mode, boresight_deg, lever_arm)
    max_points = project.config.output.max_points_per_run
    recorder.world_axes()
    initial = Adjustment(problem).initial_estimate()
    clouds_before: dict[str, Array] = {}
    if recorder.enabled:  # georeferencing every run once more is for the recording only
        clouds_before = {r.name: georeference_run(r, initial) for r in problem.runs}
        for i, r in enumerate(problem.runs):
            recorder.cloud("before", r.name, i, clouds_before[r.name], max_points)
            recorder.trajectory("navigation", r.name,
                                drive.local.interpolate(r.node_times)[0], i)

    def on_iteration(rec, corr, patches) -> None:
        recorder.iteration(rec.iteration, rec.rms_m,
                           {sc.name: np.degrees(rec.boresight_rpy[s])
                            for s, sc in enumerate(problem.scanners)},
                           rec.n_correspondences, rec.sigma0)

    adjustment = Adjustment(problem, progress=progress, on_iteration=on_iteration)
    solution = adjustment.solve()
    result = to_result(drive, problem, solution, time.perf_counter() - start)
    _record_after(recorder, problem, solution, clouds_before, initial, max_points,
                  project.config.output.cross_section_width_m, drive)
    return Calibration(result, drive, problem, solution)


def _calibrate_against_reference(project: Project, drive: Drive, mode: str, recorder: Recorder,
                                 progress: Progress, boresight_deg, lever_arm,
                                 start: float) -> Calibration:
    """The seed's extension to more scanners, in two stages.

    1. The reference scanner(s) alone, in ``mode``: their boresight and the trajectory
       corrections (the adjusted reference cloud).
    2. Every other scanner's boresight against that cloud: the reference boresight held at
       stage 1, the trajectory estimated again from stage 1's with every pair (the reference's
       own pairs keep it where stage 1 put it).
    """
    cfg = project.config
    ref_runs = [i for i, r in enumerate(drive.runs) if cfg.scanner[r.scanner].reference]
    stage1 = build_problem(drive, mode, boresight_deg, lever_arm, only=ref_runs)
    for s in stage1.scanners:  # in stage 1 the reference scanners are the ones calibrated
        s.estimate_boresight = True
        s.estimate_lever_arm = cfg.solver.estimate_lever_arm
    sol1 = Adjustment(stage1, progress=progress).solve()
    result1 = to_result(drive, stage1, sol1, time.perf_counter() - start)

    # Stage 2 frees the trajectory again (from stage 1's), with every pair, the reference's own
    # too, so that the trajectory stays pinned by the reference while the other scanners'
    # sigmas carry its uncertainty (held as known, they would be formal only).
    stage2 = build_problem(drive, mode, boresight_deg, lever_arm)
    stage2.run_pairs = None
    est = Adjustment(stage2).initial_estimate()
    for s, sc in enumerate(cfg.scanner):
        if sc.reference:
            stage2.scanners[s].boresight_rpy = sol1.estimate.boresight_rpy[s].copy()
            stage2.scanners[s].lever_arm = sol1.estimate.lever_arm[s].copy()
            est.boresight_rpy[s] = sol1.estimate.boresight_rpy[s]
            est.lever_arm[s] = sol1.estimate.lever_arm[s]
    t1 = np.concatenate(stage1.node_times)
    v1 = np.concatenate(sol1.estimate.nodes)
    est.nodes = [np.stack([np.interp(times, t1, v1[:, k]) for k in range(6)], -1)
                 for times in stage2.node_times]
    stage2.initial = est
    sol2 = Adjustment(stage2, progress=progress).solve()
    result = to_result(drive, stage2, sol2, time.perf_counter() - start)
    for s, sc in enumerate(cfg.scanner):
        if sc.reference:
            result.scanners[sc.name] = result1.scanners[sc.name]
    result.warnings.insert(0, "two stages: reference scanner(s) "
                           f"{[sc.name for sc in cfg.scanner if sc.reference]} calibrated with "
                           f"the trajectory ({result1.observations} observations), then the "
                           "others with the trajectory again and the reference's boresight "
                           "held; their sigmas carry the trajectory's uncertainty, not the "
                           "reference boresight's")
    result.corrections = result1.corrections
    return Calibration(result, drive, stage2, sol2)


def _record_after(recorder: Recorder, problem: Problem, sol: Solution,
                  clouds_before: dict[str, Array], initial: Estimate, max_points: int,
                  width: float, drive: Drive) -> None:
    if not recorder.enabled:
        return
    after = {r.name: georeference_run(r, sol.estimate) for r in problem.runs}
    for i, r in enumerate(problem.runs):
        recorder.cloud("after", r.name, i, after[r.name], max_points)
        corrected = drive.local.interpolate(r.node_times)[0] + sol.estimate.nodes[r.group][:, 3:]
        recorder.trajectory("corrected", r.name, corrected, i)
        p = sol.patches[i]
        recorder.patches(r.name, p.centroid, p.normal, p.size, i)
    corr = sol.correspondences
    ca = np.concatenate([sol.patches[r].centroid for r in range(len(sol.patches))])
    offset = np.cumsum([0] + [len(p) for p in sol.patches])
    p1 = ca[offset[corr.run_a] + corr.patch_a]
    p2 = ca[offset[corr.run_b] + corr.patch_b]
    recorder.correspondences("before", p1, p2, sol.residuals_final_at_start)
    recorder.correspondences("after", p1, p2, sol.residuals_after)
    recorder.histogram("before", sol.residuals_before)
    recorder.histogram("after", sol.residuals_after)
    plane = densest_facade(ca, np.concatenate([p.normal for p in sol.patches]),
                           np.concatenate([p.count for p in sol.patches]))
    if plane is not None:
        idx = {r.name: i for i, r in enumerate(problem.runs)}
        recorder.cross_section("before", clouds_before, plane.origin, plane.normal, width, idx)
        recorder.cross_section("after", after, plane.origin, plane.normal, width, idx)


# ------------------------------------------------------------------------------------ exports

def corrected_trajectory(drive: Drive, problem: Problem, est: Estimate) -> Trajectory:
    """The navigation solution with the estimated corrections applied inside every run's span.

    Outside the runs the solution is kept as it was (no data there to correct it).
    """
    local = drive.local
    p = local.p_local.copy()
    R = local.R_local_body.copy()
    for i, nt in enumerate(problem.node_times):
        sel = np.flatnonzero((local.time >= nt[0]) & (local.time <= nt[-1]))
        if len(sel) == 0:
            continue
        k = np.clip(np.searchsorted(nt, local.time[sel], side="right") - 1, 0, len(nt) - 2)
        a = ((local.time[sel] - nt[k]) / (nt[k + 1] - nt[k]))[:, None]
        v = est.nodes[i][k] * (1 - a) + est.nodes[i][k + 1] * a
        p[sel] += v[:, 3:]
        theta = v[:, :3]
        for col in range(3):
            R[sel, :, col] = rotate_vectors(theta, R[sel, :, col])
    fixed = LocalTrajectory(local.time, p, R, source=local.source, gap_factor=local.gap_factor)
    return fixed.to_trajectory(drive.frame, drive.trajectory)


def write_corrected_points(calib: Calibration, out_dir: Path, fmt: str = "same") -> list[Path]:
    """Corrected LAS/LAZ per input file: every attribute kept, coordinates replaced.

    Written as ``<file stem>_adjusted.<las|laz>`` (the scanner's name in front when two scanners'
    files share a stem).
    """
    drive, problem, est = calib.drive, calib.problem, calib.solution.estimate
    cfg = drive.project.config
    by_file: dict[Path, list[int]] = {}
    for i, run in enumerate(drive.runs):
        if cfg.scanner[run.scanner].points_frame == "scanner":
            raise ConfigError(f"{run.path}: corrected export of scanner-frame runs is not "
                              "supported; export the world-frame runs instead")
        by_file.setdefault(run.path, []).append(i)
    stems = [p.stem for p in by_file]
    written = []
    for path, members in by_file.items():
        xyz = np.empty((sum(len(drive.runs[i].t) for i in members), 3))
        for i in members:
            run = drive.runs[i]
            p_local = georeference_run(problem.runs[i], est)
            new = run.cloud.crs.from_ecef(drive.frame.local_to_ecef(p_local))
            xyz[slice(None) if run.file_index is None else run.file_index] = new
        stem = path.stem
        if stems.count(stem) > 1:
            stem = f"{cfg.scanner[drive.runs[members[0]].scanner].name}_{stem}"
        suffix = path.suffix if fmt == "same" else f".{fmt}"
        out = out_dir / f"{stem}_adjusted{suffix}"
        write_like(path, out, xyz)
        written.append(out)
    return written


def write_corrected_sbet(calib: Calibration, out_dir: Path) -> Path:
    out = out_dir / "sbet_adjusted.out"
    write_sbet(out, corrected_trajectory(calib.drive, calib.problem, calib.solution.estimate))
    return out
