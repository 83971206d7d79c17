"""The adjustment problem of a spinning lidar: chunks as runs on ONE trajectory.

    problem = spinning_problem(drive, time_offset_s)   # graphcal.adjustment.Problem

Unlike graphcal.problem.build_problem (runs that overlap in time share nodes), every chunk of a
drive shares one node group: chunks only touch in time, but they are one drive. Pairs are allowed
only between chunks whose mid-times are more than ``min_pair_separation_s`` apart: the same wall
going out and coming back, before and after a turn; consecutive overlapping chunks would only glue
the trajectory to itself.

Each point's time is its stamp corrected by the clock offset (measured at t - offset); the
navigation is interpolated there. A new offset means new run geometry with the same points
(:func:`with_time_offset`). With ``variable``, the geometry also carries the navigation's
velocity and angular rate at every point and the offset becomes a variable of the graph: its
change from the offset the geometry was built at (graphcal.model.RunGeometry).

With ``[spinning] odometry_factors`` ("weak", the default: the node steps where the smrmsg is
raised; "all"; "off"), kiss-icp's lidar motion over a node step joins the graph as a
relative-pose factor (graphcal.spinning.relative): where GNSS is weak the lidar itself holds
the trajectory's shape.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray

from graphcal.adjustment import Problem, ScannerSetup
from graphcal.drive import Drive
from graphcal.model import RunGeometry, node_times_for
from graphcal.problem import node_priors, positions_of, refine_weak
from graphcal.rotations import rpy_to_matrix
from graphcal.spinning.drive import OFFSET_MARGIN_S
from graphcal.spinning.relative import RelativeMotions, relative_motions, weighted
from graphcal.trajectory import LocalTrajectory

Array = NDArray[np.float64]


def lidar_geometry(drive: Drive, name: str, x_lidar: Array, t_stamp: Array, time_offset_s: float,
                   node_times: Array, rates: bool = False) -> RunGeometry:
    """RunGeometry of lidar points stamped ``t_stamp``, measured at ``t_stamp - time_offset_s``
    (with ``rates``, the navigation's velocity and angular rate there too)."""
    t = t_stamp - time_offset_s
    source = f"{drive.spinning.path} ({name})"
    p_nav, R_nav = drive.local.interpolate(t, source=source)
    return RunGeometry(name, 0, drive.spinning.scanner, t, x_lidar @ drive.mountings[0].C.T,
                       p_nav, R_nav, node_times,
                       rates=drive.local.rates(t, source=source) if rates else None)


def chunk_geometry(drive: Drive, time_offset_s: float, node_times: Array, rates: bool = False
                   ) -> list[RunGeometry]:
    """RunGeometry of every chunk with its points' times corrected by ``time_offset_s``."""
    return [lidar_geometry(drive, run.name, run.x_scanner, run.t, time_offset_s, node_times,
                           rates) for run in drive.runs]


def pair_mask(runs: list[RunGeometry], min_separation_s: float) -> NDArray[np.bool_]:
    """(R, R) chunks far enough apart in time to be matched."""
    mid = np.array([0.5 * (r.t.min() + r.t.max()) for r in runs])
    return np.abs(mid[:, None] - mid[None, :]) > min_separation_s


def spinning_problem(drive: Drive, time_offset_s: float) -> Problem:
    """The joint problem of a spinning lidar: boresight against C, lever arm, one trajectory."""
    cfg = drive.project.config.model_copy(deep=True)
    lidar = drive.spinning
    solver, spin = cfg.solver, cfg.spinning
    cfg.patches.max_rms_m = spin.patch_max_rms_m
    cfg.patches.max_flatness = spin.patch_max_flatness
    cfg.solver.boresight_prior_sigma_deg = max(solver.boresight_prior_sigma_deg,
                                               spin.boresight_prior_sigma_deg)
    cfg.solver.mode = "joint"
    cfg.solver.select_correlation_time = spin.select_correlation_time
    margin = OFFSET_MARGIN_S  # the node span covers every offset the chunks allow
    t_min = min(float(r.t.min()) for r in drive.runs) - lidar.time_offset_init_s - margin
    t_max = max(float(r.t.max()) for r in drive.runs) - lidar.time_offset_init_s + margin
    t_min, t_max = max(t_min, drive.local.time[0]), min(t_max, drive.local.time[-1])
    (node_times,), note = refine_weak([node_times_for(t_min, t_max, solver.node_interval_s)],
                                      drive.accuracy, solver.weak_node_interval_s,
                                      solver.weak_node_budget, positions_of(drive.local),
                                      solver.weak_node_density)
    # A node may fall inside a trajectory gap (chunks skip it, the nodes do not): its prior's
    # attitude (which only turns the covariance into the local frame) is interpolated across it.
    local = drive.local
    bridged = LocalTrajectory(local.time, local.p_local, local.R_local_body, source=local.source,
                              gap_factor=np.inf)
    prior = node_priors(bridged, drive.accuracy, node_times, solver.default_position_sigma_m,
                        solver.default_attitude_sigma_deg)
    runs = chunk_geometry(drive, time_offset_s, node_times)
    m = drive.mountings[0]
    scanner = ScannerSetup(cfg.scanner[lidar.scanner].name, m.boresight_rpy.copy(),
                           m.lever_arm.copy(), estimate_boresight=True,
                           estimate_lever_arm=solver.estimate_lever_arm)
    motions = odometry_motions(drive, node_times, time_offset_s, bridged) \
        if spin.odometry_factors != "off" else None
    return Problem(runs, [scanner], [prior], cfg, estimate_trajectory=True,
                   run_pairs=pair_mask(runs, spin.min_pair_separation_s), motions=motions,
                   notes=[note] if note else [])


def odometry_motions(drive: Drive, node_times: Array, time_offset_s: float,
                     local: LocalTrajectory, sigma: Array | None = None) -> RelativeMotions:
    """kiss-icp's motion over the node steps, weighted by its spread against the navigation
    where the navigation is good (horizontal smrmsg within 1.5x its median), or by ``sigma``;
    steps beyond ``[spinning] odometry_gate`` sigmas at the mounting the solve starts from (the
    hand-eye's) are left out, and with ``odometry_factors = "weak"`` the good steps too (on the
    simulated good-GNSS demo, factors on every step moved the lever arm's x from -9.4 to
    -14.3 mm)."""
    odo, m = drive.spinning.odometry, drive.mountings[0]
    p_nav, R_nav = local.interpolate(node_times, source=str(drive.spinning.path))
    motions = relative_motions(odo.time, odo.T_odom_lidar, odo.ok, node_times, time_offset_s,
                               m.C, R_nav, p_nav)
    if drive.accuracy is not None:
        pos, _ = drive.accuracy.at(node_times)
        horizontal = np.hypot(pos[:, 0], pos[:, 1])
        good_node = horizontal <= 1.5 * np.median(horizontal)
    else:
        good_node = np.ones(len(node_times), bool)
    good = good_node[motions.step] & good_node[motions.step + 1]
    lidar = drive.spinning  # the mounting the solve starts from (the hand-eye's)
    R_bl = rpy_to_matrix(*lidar.boresight_rpy_init) @ m.C
    gate = drive.project.config.spinning.odometry_gate
    motions = weighted(motions, R_bl, lidar.lever_arm_init, good, gate, sigma)
    if drive.project.config.spinning.odometry_factors == "weak":
        weak = ~good_node[motions.step] | ~good_node[motions.step + 1]
        motions = motions.subset(weak)
    return motions


def with_time_offset(problem: Problem, drive: Drive, time_offset_s: float,
                     variable: bool | None = None) -> Problem:
    """The same problem (pairs, priors, scanners, start, odometry weights) with the points'
    times re-corrected; with ``variable`` (default: as the problem had it) the clock offset is
    a variable of the graph around ``time_offset_s``."""
    node_times = problem.runs[0].node_times
    if variable is None:
        variable = any(sc.estimate_time_offset for sc in problem.scanners)
    runs = chunk_geometry(drive, time_offset_s, node_times, rates=variable)
    scanners = [dataclasses.replace(sc, estimate_time_offset=variable,
                                    time_offset_prior_sigma_s=problem.config.spinning
                                    .time_offset_prior_sigma_s)
                for sc in problem.scanners]
    motions = problem.motions
    if motions is not None:
        local = drive.local
        bridged = LocalTrajectory(local.time, local.p_local, local.R_local_body,
                                  source=local.source, gap_factor=np.inf)
        motions = odometry_motions(drive, node_times, time_offset_s, bridged, motions.sigma)
    return Problem(runs, scanners, problem.node_priors, problem.config,
                   problem.estimate_trajectory, problem.run_pairs, problem.initial,
                   motions=motions, notes=problem.notes)
