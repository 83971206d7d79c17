"""Calibrating a spinning lidar end to end: hand-eye start, the factor graph, the clock offset.

    calib = calibrate_spinning(project, drive, recorder, progress, start)   # pipeline.Calibration

1. The drive (graphcal.spinning.drive) holds the scans, kiss-icp's odometry, the hand-eye (the
   peer) and the chunks; the problem (graphcal.spinning.problem) puts every chunk on one
   trajectory, pairs only between chunks far apart in time.
2. graphcal.adjustment solves boresight (against C), lever arm (with [solver] estimate_lever_arm)
   and trajectory, starting from the hand-eye.
3. With [solver] estimate_time_offset, the clock offset and the graph's unknowns take joint
   Gauss-Newton steps from the solution, each on a fresh association without the residual gate
   (graphcal.spinning.timing), until a step moves the offset less than
   ``time_offset_coarse_s``: far from the offset, the gate would leave out the pairs a wrong
   offset moves apart. Those steps settle off the solve's own optimum (Cauchy weights, pairs
   the gate rejects: -0.53 ms at 3.5 sigma on the spinning demo with perfect navigation, the
   lever arm's x -4.0 mm with it), so the rest of the way the graph solves at the offset (its
   joint stage alone, from the steps' estimate) and the step comes from that solve's own pairs
   and weights, solved again while a step moves the offset by more than
   ``time_offset_tolerance_s`` or half its sigma (at most ``time_offset_refine_rounds``
   times). The reported covariance of the boresight and lever arm is the joint one
   with the offset (the final graph's information, bordered by the offset's column), bounded
   from below per angle and axis by the block jackknife ([solver] jackknife_blocks bands of the
   drive left out in turn, graphcal.jackknife): on the outage drive of seed 11 the formal yaw
   sigma was 5.6 mdeg against a -17.2 mdeg error; the bands give 7.8.
4. The result carries R_bs, the lever-arm sigma, the offset and its sigma, the hand-eye beside
   them, and what the drive could not determine, why, and which manoeuvre would.
5. The recording shows kiss-icp's odometry against the INS (:func:`record_odometry`).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from graphcal.adjustment import Adjustment, Problem, Solution
from graphcal.drive import Drive, Progress
from graphcal.errors import ConfigError
from graphcal.jackknife import with_blocks
from graphcal.model import Estimate, interpolate_nodes, node_segments
from graphcal.recording import Recorder, record_after, record_before
from graphcal.result import ANGLES, CalibrationResult, RunCorrection
from graphcal.rotations import rpy_to_matrix
from graphcal.spinning.drive import OFFSET_MARGIN_S
from graphcal.spinning.handeye import HandEyeResult
from graphcal.spinning.odometry import odometry_in_local, pose_matrix
from graphcal.spinning.problem import spinning_problem, with_time_offset
from graphcal.spinning.timing import OffsetStep, apply_step, offset_step
from graphcal.summary import to_result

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
    steps: list[OffsetStep] = []
    if cfg.solver.estimate_time_offset:
        spin = cfg.spinning
        est = sol.estimate
        lo, hi = (lidar.time_offset_init_s - OFFSET_MARGIN_S,
                  lidar.time_offset_init_s + OFFSET_MARGIN_S)
        # 1. Steps on fresh associations (the gate would leave out what a wrong offset moves
        #    apart) until one is below time_offset_coarse_s or the offset reaches its margin.
        for _ in range(spin.time_offset_rounds):
            ts = time.perf_counter()
            step = offset_step(with_time_offset(problem, drive, offset), drive, sol, offset,
                               spin.time_offset_step_s, reassociate=True, est=est)
            step.seconds = time.perf_counter() - ts
            steps.append(step)
            if not lo <= offset + step.delta_s <= hi:
                lidar.notes.append(f"the clock offset left the +/- {OFFSET_MARGIN_S} s its "
                                   "chunks were cut for around the hand-eye's; held at the edge")
                step.delta_s = float(np.clip(offset + step.delta_s, lo, hi) - offset)
                offset += step.delta_s
                break
            offset += step.delta_s
            est = apply_step(est, step)
            if abs(step.delta_s) < max(spin.time_offset_coarse_s, 0.5 * step.sigma_s):
                break
        # 2. The graph at the offset (its joint stage alone, from the steps' estimate), and a
        #    step from its own pairs and weights: applied and solved again while it moves the
        #    offset by more than the tolerance or half its sigma. The last step's sigma and
        #    joint covariance are the ones reported.
        config = problem.config.model_copy(deep=True)
        config.solver.coarse_to_fine = False
        config.solver.max_iterations = min(config.solver.max_iterations, spin.round_iterations)
        for refine in range(spin.time_offset_refine_rounds + 1):
            ts = time.perf_counter()
            problem = with_time_offset(problem, drive, offset)
            problem.config, problem.initial = config, est
            adjustment = Adjustment(problem, progress=progress, on_iteration=on_iteration)
            sol = adjustment.solve()
            history += sol.history
            step = offset_step(problem, drive, sol, offset, spin.time_offset_step_s)
            step.seconds = time.perf_counter() - ts
            steps.append(step)
            settled = abs(step.delta_s) < max(spin.time_offset_tolerance_s, 0.5 * step.sigma_s)
            if settled or refine == spin.time_offset_refine_rounds \
                    or not lo <= offset + step.delta_s <= hi:
                break
            offset += step.delta_s
            est = apply_step(sol.estimate, step)
        sol.residuals_before = first.residuals_before
    for i, h in enumerate(history):
        h.iteration = i + 1
    sol.history, sol.iterations = history, len(history)
    solve_s = time.perf_counter() - t0
    blocks = (with_blocks(None, adjustment, sol) if cfg.solver.jackknife != "off" else None)
    result = to_result(drive, problem, sol, time.perf_counter() - start, blocks)
    result.timings_s["graph_and_clock"] = solve_s
    _spinning_result(result, drive, problem, sol, steps[-1] if steps else None, offset)
    result.scanners[problem.scanners[0].name].time_offset_rounds = [
        {"time_offset_s": st.time_offset_s, "step_s": st.delta_s, "sigma_s": st.sigma_s,
         "seconds": st.seconds, "left_out": st.n_mismatched} for st in steps]
    record_after(recorder, problem, sol, before, output.cross_section_width_m,
                 output.max_points_per_run, drive)
    R_body_lidar = result.scanners[problem.scanners[0].name].rotation
    record_odometry(recorder, drive, problem, sol, R_body_lidar, offset)
    return Calibration(result, drive, problem, sol)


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
            f"step rotation {rot} mdeg, translation {tra} cm about / along body x, y, z "
            "(their spread against the navigation where it is good)")


def _spinning_result(result: CalibrationResult, drive: Drive, problem: Problem, sol: Solution,
                     step: OffsetStep | None, offset: float) -> None:
    """Add R_bs, the clock offset, the joint sigmas, the peer and the observability notes."""
    lidar = drive.spinning
    name = problem.scanners[0].name
    sr = result.scanners[name]
    C = drive.mountings[0].C
    sr.rotation = rpy_to_matrix(*sol.estimate.boresight_rpy[0]) @ C
    sr.nominal_rotation, sr.nominal_rotation_source = C, lidar.C_source
    if step is not None:
        sr.time_offset_s, sr.time_offset_sigma_s = offset, step.sigma_s
        rpy_cov, lever_cov = step.block("rpy"), step.block("lever")
        # The joint covariance with the offset is the formal one; the bands of the drive left
        # out (the block jackknife, when it ran) bound it from below, as for a line scanner.
        if rpy_cov is not None:
            sr.boresight_sigma_deg = np.degrees(np.sqrt(np.diag(rpy_cov)))
            if sr.block_jackknife_sigma_deg is not None:
                sr.formal_sigma_deg = sr.boresight_sigma_deg
                sr.boresight_sigma_deg = np.maximum(sr.formal_sigma_deg,
                                                    sr.block_jackknife_sigma_deg)
        if lever_cov is not None:
            sr.lever_arm_sigma_m = np.sqrt(np.diag(lever_cov))
            if sr.lever_arm_block_jackknife_sigma_m is not None:
                sr.lever_arm_formal_sigma_m = sr.lever_arm_sigma_m
                sr.lever_arm_sigma_m = np.maximum(sr.lever_arm_formal_sigma_m,
                                                  sr.lever_arm_block_jackknife_sigma_m)
        result.warnings.append(
            f"{name}: the clock offset is estimated beside the factor graph (Gauss-Newton steps "
            "of the offset with the graph's unknowns on fresh associations, then steps from "
            "the graph's own pairs, the graph solved again after each), not as a graph "
            "variable; its sigma and its "
            "correlations with the boresight and lever arm come from the final graph's "
            "information bordered by the offset's column")
    odo = lidar.odometry
    sr.hand_eye = hand_eye_peer(lidar.hand_eye, len(odo), odo.scans_per_second, int(odo.ok.sum()))
    sr.spinning_notes = list(lidar.notes) + observability_notes(
        lidar.hand_eye, sr.boresight_sigma_deg, sr.lever_arm_sigma_m,
        problem.config.solver.lever_arm_prior_sigma_m, step)
    sr.spinning_notes.append(odometry_note(problem, drive.accuracy is not None))
    if lidar.C_source == "hand-eye":
        result.warnings.append(f"{name}: rotation omitted in the project; the boresight is "
                               "against the hand-eye's rotation (calibration.json 'rotation' "
                               "holds the full R_bs)")
    # One trajectory for all chunks: one correction entry and one prior-scale entry.
    nodes = sol.estimate.nodes[0]
    result.settings["chunks"] = len(problem.runs)
    result.corrections = [RunCorrection(f"{name} drive ({len(problem.runs)} chunks)",
                                        problem.node_times[0], nodes[:, :3], nodes[:, 3:])]
    if result.noise_model is not None and result.noise_model.prior_scale:
        scale = next(iter(result.noise_model.prior_scale.values()))
        result.noise_model.prior_scale = {f"{name} drive": scale}


def observability_notes(he: HandEyeResult, rotation_sigma_deg: Array,
                        lever_sigma_m: Array | None, lever_prior_m: float,
                        step: OffsetStep | None) -> list[str]:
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
    if step is not None and step.sigma_s > WEAK_TIME_OFFSET_S:
        rho = step.correlation("lever")
        k = int(np.nanargmax(np.abs(rho))) if np.any(np.isfinite(rho)) else 0
        notes.append(f"clock offset weak (sigma {1000 * step.sigma_s:.2f} ms, conditional "
                     f"{1000 * step.conditional_sigma_s:.2f} ms, correlation {rho[k]:+.2f} with "
                     f"lever arm {_AXES[k]}): at a steady speed along a straight line a clock "
                     "offset moves points along the track like a lever arm; change speed and "
                     "turn (a figure-eight)")
    elif step is not None:
        rho = step.correlation("lever")
        if np.any(np.isfinite(rho)):
            k = int(np.nanargmax(np.abs(rho)))
            notes.append(f"clock offset determined (sigma {1000 * step.sigma_s:.3f} ms; largest "
                         f"correlation {rho[k]:+.2f}, with lever arm {_AXES[k]})")
    return notes
