"""Calibrating a spinning lidar end to end: hand-eye start, the factor graph, the clock offset.

    calib = calibrate_spinning(project, drive, recorder, progress, start)   # pipeline.Calibration

1. The drive (graphcal.spinning.drive) holds the scans, kiss-icp's odometry, the hand-eye (the
   peer) and the chunks; the problem (graphcal.spinning.problem) puts every chunk on one
   trajectory, pairs only between chunks far apart in time.
2. graphcal.adjustment solves boresight (against C), lever arm (with [solver] estimate_lever_arm)
   and trajectory, starting from the hand-eye.
3. With [solver] estimate_time_offset, the clock offset is found in two phases.
   a. Far from it (the hand-eye's offset can be 10 ms off), the residual gate would leave out
      exactly the pairs a wrong offset moves apart (cross walls seen going out and coming
      back). So the offset and the graph's unknowns first take joint Gauss-Newton steps from
      the solution, each on a fresh association without the gate and with Cauchy weights
      (graphcal.spinning.timing), until a step moves the offset less than
      ``time_offset_coarse_s`` (or half its sigma).
   b. Those steps settle off the solve's own optimum (on the spinning demo with perfect
      navigation -0.53 ms at 3.5 sigma, and the lever arm's x -4.0 mm with it). From there the
      offset is a variable of the factor graph: its change from the offset the geometry was
      built at, its Jacobian from the navigation's velocity and angular rate at every point
      (graphcal.model, graphcal.factors), solved with the boresight, lever arm and trajectory
      in the joint stage from the steps' estimate. A solve that moves it further than
      ``time_offset_coarse_s`` has the geometry rebuilt at its offset and solves again (at
      most ``time_offset_refine_rounds`` times).
   The boresight's and lever arm's covariances are then the graph's own, with the offset among
   its unknowns, bounded from below per angle and axis by the block jackknife ([solver]
   jackknife_blocks bands of the drive left out in turn, graphcal.jackknife): on the outage
   drive of seed 11 the formal yaw sigma was 5.6 mdeg against a -17.2 mdeg error; the bands
   gave 7.8.
4. The result carries R_bs, the lever-arm sigma, the offset and its sigma, the hand-eye beside
   them, and what the drive could not determine, why, and which manoeuvre would.
5. The recording shows kiss-icp's odometry against the INS (:func:`record_odometry`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from graphcal.adjustment import Adjustment, Problem, Solution
from graphcal.drive import Drive, Progress
from graphcal.errors import ConfigError
from graphcal.jackknife import Jackknife, with_blocks
from graphcal.model import Estimate, interpolate_nodes, node_segments
from graphcal.recording import Recorder, record_after, record_before
from graphcal.result import ANGLES, CalibrationResult
from graphcal.rotations import rpy_to_matrix
from graphcal.spinning.drive import OFFSET_MARGIN_S
from graphcal.spinning.handeye import HandEyeResult
from graphcal.spinning.odometry import odometry_in_local, pose_matrix
from graphcal.spinning.problem import spinning_problem, with_time_offset
from graphcal.spinning.timing import apply_step, offset_step
from graphcal.summary import group_correction, to_result

if TYPE_CHECKING:
    from graphcal.config import Project
    from graphcal.pipeline import Calibration

Array = NDArray[np.float64]

_AXES = ("x", "y", "z")
WEAK_ROTATION_DEG = 0.01
WEAK_LEVER_ARM_M = 0.005
WEAK_TIME_OFFSET_S = 0.0005


def calibrate_spinning(project: Project, drive: Drive, mode: str, recorder: Recorder,
                       progress: Progress, start: float) -> Calibration:
    """Joint calibration of the project's spinning lidar (see the module docstring)."""
    from graphcal.pipeline import Calibration

    if mode != "joint":
        raise ConfigError(f"{project.path}: a spinning lidar calibrates in joint mode only "
                          f"(asked for {mode!r}); set [solver] mode = \"joint\"")
    cfg = project.config
    lidar = drive.spinning
    offset = lidar.time_offset_init_s
    problem = spinning_problem(drive, offset)
    problem.initial = Estimate(lidar.boresight_rpy_init[None, :].copy(),
                               lidar.lever_arm_init[None, :].copy(),
                               [np.zeros((len(problem.node_times[0]), 6))])
    output = cfg.output
    before = record_before(recorder, problem, problem.initial, drive,
                                  output.max_points_per_run)

    def on_iteration(rec, corr, patches) -> None:
        recorder.iteration(rec.iteration, rec.rms_m, {problem.scanners[0].name:
                                                      np.degrees(rec.boresight_rpy[0])},
                           rec.n_correspondences, rec.sigma0)

    t0 = time.perf_counter()
    adjustment = Adjustment(problem, progress=progress, on_iteration=on_iteration)
    first = sol = adjustment.solve()
    history = list(sol.history)
    rounds: list[dict] = []  # the clock offset's steps and solves (calibration.json)
    clock: ClockOffset | None = None
    if cfg.solver.estimate_time_offset:
        spin = cfg.spinning
        est = sol.estimate
        lo, hi = (lidar.time_offset_init_s - OFFSET_MARGIN_S,
                  lidar.time_offset_init_s + OFFSET_MARGIN_S)
        # 1. Steps on fresh associations (the gate would leave out what a wrong offset moves
        #    apart) until one is below time_offset_coarse_s or the offset reaches its margin.
        for _ in range(spin.time_offset_rounds):
            ts = time.perf_counter()
            step = offset_step(with_time_offset(problem, drive, offset, variable=True), sol,
                               offset, est)
            rounds.append({"kind": "fresh association", "time_offset_s": offset,
                           "step_s": step.delta_s, "sigma_s": step.sigma_s,
                           "seconds": time.perf_counter() - ts})
            if not lo <= offset + step.delta_s <= hi:
                lidar.notes.append(f"the clock offset left the +/- {OFFSET_MARGIN_S} s its "
                                   "chunks were cut for around the hand-eye's; held at the edge")
                step.delta_s = float(np.clip(offset + step.delta_s, lo, hi) - offset)
                rounds[-1]["step_s"] = step.delta_s
                offset += step.delta_s
                break
            offset += step.delta_s
            est = apply_step(est, step)
            if abs(step.delta_s) < max(spin.time_offset_coarse_s, 0.5 * step.sigma_s):
                break
        # 2. The offset as a variable of the graph, from the steps' estimate (the joint stage
        #    alone): its change from ``offset``, the geometry's, one more unknown beside the
        #    boresight, lever arm and trajectory, its Jacobian from the navigation's velocity
        #    and angular rate at every point. A solve that moves it further than
        #    time_offset_coarse_s has the geometry rebuilt there and solves again.
        config = problem.config.model_copy(deep=True)
        config.solver.coarse_to_fine = False
        config.solver.max_iterations = min(config.solver.max_iterations, spin.round_iterations)
        est = est.copy()
        for rebuild in range(spin.time_offset_refine_rounds + 1):
            ts = time.perf_counter()
            est.time_offset[:] = 0.0
            problem = with_time_offset(problem, drive, offset, variable=True)
            problem.config, problem.initial = config, est
            adjustment = Adjustment(problem, progress=progress, on_iteration=on_iteration)
            sol = adjustment.solve()
            history += sol.history
            delta = float(sol.estimate.time_offset[0])
            clock = ClockOffset.of(sol, offset)
            rounds.append({"kind": "graph", "time_offset_s": offset, "step_s": delta,
                           "sigma_s": clock.sigma_s, "seconds": time.perf_counter() - ts})
            if abs(delta) < spin.time_offset_coarse_s or rebuild == spin.time_offset_refine_rounds:
                break
            offset += delta
            est = sol.estimate.copy()
        offset = clock.time_offset_s
        sol.residuals_before = first.residuals_before
    for i, h in enumerate(history):
        h.iteration = i + 1
    sol.history, sol.iterations = history, len(history)
    solve_s = time.perf_counter() - t0
    blocks = (with_blocks(None, adjustment, sol) if cfg.solver.jackknife != "off" else None)
    result = to_result(drive, problem, sol, time.perf_counter() - start, blocks)
    result.timings_s["graph_and_clock"] = solve_s
    _spinning_result(result, drive, problem, sol, clock, blocks)
    result.scanners[problem.scanners[0].name].time_offset_rounds = rounds
    record_after(recorder, problem, sol, before, output.cross_section_width_m,
                 output.max_points_per_run, drive)
    R_body_lidar = result.scanners[problem.scanners[0].name].rotation
    record_odometry(recorder, drive, problem, sol, R_body_lidar, offset)
    return Calibration(result, drive, problem, sol)


@dataclass
class ClockOffset:
    """The clock offset as the graph estimated it (a variable around the geometry's offset).

    time_offset_s : the geometry's offset plus the graph's change of it.  sigma_s : its sigma
    (every other unknown free).  conditional_sigma_s : were everything else known.
    lever_correlation : (3,) its correlations with the lever arm (NaN: lever arm held).
    """

    time_offset_s: float
    sigma_s: float
    conditional_sigma_s: float
    lever_correlation: Array

    @staticmethod
    def of(sol: Solution, geometry_offset_s: float, scanner: int = 0) -> ClockOffset:
        var = sol.time_offset_var[scanner]
        cross = sol.time_offset_lever_cov[scanner]
        lever_cov = sol.lever_cov[scanner]
        rho = np.full(3, np.nan)
        if cross is not None and lever_cov is not None:
            sd = np.sqrt(np.clip(np.diag(lever_cov), 0, None) * var)
            rho = cross / np.where(sd > 0, sd, np.inf)
        return ClockOffset(geometry_offset_s + float(sol.estimate.time_offset[scanner]),
                           float(np.sqrt(max(var, 0.0))),
                           float(sol.time_offset_cond_sigma[scanner]), rho)


def record_odometry(recorder: Recorder, drive: Drive, problem: Problem, sol: Solution,
                    R_body_lidar: Array, time_offset_s: float) -> None:
    """Record kiss-icp's odometry beside the INS and the corrected trajectory at every scan.

    The odometry is carried to the body through the final mounting (``R_body_lidar``, the
    solution's lever arm) and aligned with the INS pose at the first scan
    (:func:`graphcal.spinning.odometry.odometry_in_local`); the INS and the corrected trajectory
    are read at the scans' times on the navigation's clock (stamp - ``time_offset_s``). Scans
    whose time the trajectory cannot serve are left out.
    """
    if not recorder.enabled:
        return
    lidar = drive.spinning
    odometry = lidar.odometry
    t = odometry.time - time_offset_s
    served = drive.local.coverage(t).inside
    if served.sum() < 2:
        return
    t = t[served]
    p_nav, R_nav = drive.local.interpolate(t, source=f"{lidar.path} (odometry)")
    T_body_lidar = pose_matrix(R_body_lidar, sol.estimate.lever_arm[0])
    T_local_body = odometry_in_local(odometry.T_odom_lidar[served], T_body_lidar,
                                     pose_matrix(R_nav[0], p_nav[0]))
    _, d = interpolate_nodes(sol.estimate.nodes[0], *node_segments(problem.node_times[0], t))
    recorder.odometry_vs_ins(problem.scanners[0].name, t, T_local_body[:, :3, 3], p_nav,
                             p_nav + d)


def hand_eye_peer(he: HandEyeResult, n_scans: int, scans_per_second: float, n_ok: int) -> dict:
    """The hand-eye result as plain values for calibration.json (the peer)."""
    offset = he.time_offset
    return {
        "rotation": he.R_body_lidar.tolist(),
        "rotation_sigma_deg": he.rotation_sigma_deg.tolist(),
        "rotation_determined": he.rotation_determined.tolist(),
        "lever_arm_m": [float(v) if ok else None
                        for v, ok in zip(he.lever_arm_m, he.lever_arm_determined)],
        "lever_arm_sigma_m": he.lever_arm_sigma_m.tolist(),
        "lever_arm_determined": he.lever_arm_determined.tolist(),
        "rotation_singular_values": he.rotation_singular_values.tolist(),
        "lever_arm_singular_values": he.lever_arm_singular_values.tolist(),
        "lever_arm_directions": he.lever_arm_directions.tolist(),
        "time_offset_s": None if offset is None or not offset.plausible else offset.time_offset_s,
        "time_offset_sigma_s": None if offset is None or not offset.plausible else offset.sigma_s,
        "n_pairs": he.n_pairs, "n_inliers": he.n_inliers,
        "odometry_scans": n_scans, "odometry_ok": n_ok,
        "odometry_scans_per_second": scans_per_second,
        "notes": list(he.notes),
    }


def odometry_note(problem: Problem, has_accuracy: bool = True) -> str:
    """What the odometry factors were: how many node steps, where, and their sigmas."""
    mode = problem.config.spinning.odometry_factors
    m = problem.motions
    if m is None:
        return "odometry factors off ([spinning] odometry_factors = \"off\")"
    where = ("on the node steps where the smrmsg is raised (weak GNSS)" if mode == "weak"
             else "on every node step")
    if not len(m):
        if mode == "weak" and not has_accuracy:
            return ("odometry factors: none (the trajectory gives no accuracy to find weak GNSS "
                    "by; [spinning] odometry_factors = \"all\" puts them on every node step)")
        return (f"odometry factors: none ({where}: no such step, or kiss-icp registered none "
                "of them)")
    rot = ", ".join(f"{1000 * np.degrees(v):.0f}" for v in m.sigma[:3])
    tra = ", ".join(f"{100 * v:.1f}" for v in m.sigma[3:])
    return (f"odometry factors: kiss-icp's motion over {len(m)} node steps {where}; sigma per "
            f"step of the usual length rotation {rot} mdeg, translation {tra} cm about / along "
            "body x, y, z (their spread against the navigation where it is good; a shorter "
            "step's by the square root of its length)")


def _spinning_result(result: CalibrationResult, drive: Drive, problem: Problem, sol: Solution,
                     clock: ClockOffset | None, blocks: Jackknife | None) -> None:
    """Add R_bs, the clock offset, the peer and the observability notes. The clock offset's
    sigma is bounded from below by the bands of the drive left out (``blocks``), as the
    rotation's and the lever arm's are (graphcal.summary.to_result)."""
    lidar = drive.spinning
    name = problem.scanners[0].name
    sr = result.scanners[name]
    C = drive.mountings[0].C
    sr.rotation = rpy_to_matrix(*sol.estimate.boresight_rpy[0]) @ C
    sr.nominal_rotation, sr.nominal_rotation_source = C, lidar.C_source
    if clock is not None:
        # a variable of the final graph: the boresight's and lever arm's covariances (and so
        # their sigmas in to_result) are already the joint ones with it
        sr.time_offset_s, sr.time_offset_sigma_s = clock.time_offset_s, clock.sigma_s
        if blocks is not None and blocks.block_offset_sigma_s is not None:
            block = float(blocks.block_offset_sigma_s[0])
            sr.time_offset_formal_sigma_s, sr.time_offset_block_jackknife_sigma_s = \
                clock.sigma_s, block
            sr.time_offset_sigma_s = clock.sigma_s = max(clock.sigma_s, block)
    odo = lidar.odometry
    sr.hand_eye = hand_eye_peer(lidar.hand_eye, len(odo), odo.scans_per_second, int(odo.ok.sum()))
    sr.spinning_notes = list(lidar.notes) + observability_notes(
        lidar.hand_eye, sr.boresight_sigma_deg, sr.lever_arm_sigma_m,
        problem.config.solver.lever_arm_prior_sigma_m, clock)
    sr.spinning_notes.append(odometry_note(problem, drive.accuracy is not None))
    if lidar.C_source == "hand-eye":
        result.warnings.append(f"{name}: rotation omitted in the project; the boresight is "
                               "against the hand-eye's rotation (calibration.json 'rotation' "
                               "holds the full R_bs)")
    # One trajectory for all chunks: one correction entry and one prior-scale entry.
    result.settings["chunks"] = len(problem.runs)
    result.corrections = [group_correction(drive, problem, sol,
                                           f"{name} drive ({len(problem.runs)} chunks)", 0)]
    if result.noise_model is not None and result.noise_model.prior_scale:
        scale = next(iter(result.noise_model.prior_scale.values()))
        result.noise_model.prior_scale = {f"{name} drive": scale}


def observability_notes(he: HandEyeResult, rotation_sigma_deg: Array,
                        lever_sigma_m: Array | None, lever_prior_m: float,
                        clock: ClockOffset | None) -> list[str]:
    """What the drive left weak, why, and which manoeuvre would fix it (issue 10 item 5)."""
    notes = []
    s = he.rotation_singular_values
    planar = s[0] > 0 and s[2] < 0.1 * s[0]
    vertical = np.array([0.0, 0.0, 1.0])
    for k, angle in enumerate(ANGLES):
        sigma = float(rotation_sigma_deg[k])
        if sigma > WEAK_ROTATION_DEG:
            notes.append(f"rotation {angle} weak (sigma {sigma:.4f} deg): few walls seen "
                         "from different headings; drive turns both ways past the same "
                         "buildings")
    if planar:
        notes.append("the drive turned about one axis only (hand-eye singular values "
                     f"{np.round(s, 3).tolist()} rad): the hand-eye's rotation about it rests on "
                     "the directions of travel; graphcal's walls seen from both directions "
                     "determine it")
    if lever_sigma_m is not None:
        d_small = he.lever_arm_directions[-1]
        along_vertical = abs(float(d_small @ vertical)) > 0.9 or abs(float(
            d_small @ -vertical)) > 0.9
        for k in range(3):
            sigma = float(lever_sigma_m[k])
            if sigma <= WEAK_LEVER_ARM_M:
                continue
            verdict = "not determined" if sigma > 0.5 * lever_prior_m else "weak"
            if k == 2 or (along_vertical and abs(d_small[k]) > 0.5):
                why = ("the body hardly rolled or pitched, so the lever arm's height moves every "
                       "point as the trajectory's height does; drive over ramps, kerbs or a "
                       "slope (roll and pitch)")
            else:
                why = ("the lever arm shows across the rotation axes only when the body turns; "
                       "drive turns both ways (a figure-eight)")
            notes.append(f"lever arm {_AXES[k]} {verdict} (sigma {1000 * sigma:.1f} mm): {why}")
    if clock is not None and clock.sigma_s > WEAK_TIME_OFFSET_S:
        rho = clock.lever_correlation
        k = int(np.nanargmax(np.abs(rho))) if np.any(np.isfinite(rho)) else 0
        notes.append(f"clock offset weak (sigma {1000 * clock.sigma_s:.2f} ms, conditional "
                     f"{1000 * clock.conditional_sigma_s:.2f} ms, correlation {rho[k]:+.2f} with "
                     f"lever arm {_AXES[k]}): at a steady speed along a straight line a clock "
                     "offset moves points along the track like a lever arm; change speed and "
                     "turn (a figure-eight)")
    elif clock is not None:
        rho = clock.lever_correlation
        if np.any(np.isfinite(rho)):
            k = int(np.nanargmax(np.abs(rho)))
            notes.append(f"clock offset determined (sigma {1000 * clock.sigma_s:.3f} ms; largest "
                         f"correlation {rho[k]:+.2f}, with lever arm {_AXES[k]})")
    return notes
