"""Setting up the adjustment problem: run geometry, node groups and the navigation's priors.

    problem = build_problem(drive, mode)   # RunGeometry per run, NodePrior per node group, scanners

The priors are the navigation's own accuracy (smrmsg) at every trajectory node, as covariances of
the node correction [theta, d] and as whitening rows per channel (roll, pitch, heading,
along-track, cross-track, up) for the variance components the adjustment estimates.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from graphcal.adjustment import NodePrior, Problem, ScannerSetup
from graphcal.drive import Drive
from graphcal.model import RunGeometry, node_segments, node_times_for
from graphcal.observability import one_driving_direction
from graphcal.trajectory import LocalTrajectory, ShotNavigation, TrajectoryAccuracy

Array = NDArray[np.float64]


def node_priors(local: LocalTrajectory, accuracy: TrajectoryAccuracy | None, node_times: Array,
                default_pos_m: list[float], default_att_deg: list[float]) -> NodePrior:
    """Covariance of [theta, d] at each node from the navigation's own accuracy.

    Position RMS is north/east/down, reordered to east/north/up. Roll and pitch RMS are about the
    body's x and y axes and heading RMS about the vertical: the rotation-vector covariance in the
    local frame is R_local_body diag(roll^2, pitch^2, heading^2) R_local_body^T.
    The position channels are along-track, cross-track (of the body's heading) and up:
    W = Q diag(1/sigma_E, 1/sigma_N, 1/sigma_U) with Q the rotation of east/north onto
    along/cross, so W cov W^T = I whatever sigma_E and sigma_N are.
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
    # Whitened channels roll, pitch, heading (body axes) and along, cross, up: W cov W^T = I.
    whitening = np.zeros_like(cov)
    whitening[:, :3, :3] = np.swapaxes(R, 1, 2) / att[:, :, None]
    forward = R[:, :2, 0]  # the body's x axis, east/north
    norm = np.linalg.norm(forward, axis=1, keepdims=True)
    along = np.where(norm > 1e-6, forward / np.maximum(norm, 1e-12), [1.0, 0.0])
    Q = np.zeros((len(node_times), 3, 3))
    Q[:, 0, :2] = along
    Q[:, 1, :2] = np.stack([along[:, 1], -along[:, 0]], -1)
    Q[:, 2, 2] = 1.0
    whitening[:, 3:, 3:] = Q / sigma_enu[:, None, :]
    # The chain's increment into node k compares both nodes in node k's channels: a world-fixed
    # position error then costs the same on a straight and through a turn (in each node's own
    # channels a U-turn would turn it into a jump from +along to -along).
    previous = whitening.copy()
    previous[1:, 3:, 3:] = Q[1:] / sigma_enu[:-1, None, :]
    previous[1:, :3, :3] = whitening[:-1, :3, :3]
    return NodePrior(cov, whitening, previous)


def node_accuracy(local: LocalTrajectory, node_times: Array, cov: Array) -> tuple[Array, Array]:
    """The accuracy an smrmsg would state for nodes whose [theta, d] have covariance ``cov``
    (K, 6, 6): position RMS (K, 3) north, east, down in metres and attitude RMS (K, 3) roll,
    pitch, heading in radians, about the body's x and y axes and the vertical (the inverse of
    :func:`node_priors`' mapping: diag(R_local_body^T cov_theta R_local_body))."""
    _, R = local.interpolate(np.clip(node_times, local.time[0], local.time[-1]), source="nodes",
                             check=False)
    attitude = np.einsum("nji,njk,nki->ni", R, cov[:, :3, :3], R)
    position = np.diagonal(cov[:, 3:, 3:], axis1=1, axis2=2)[:, [1, 0, 2]]
    return np.sqrt(np.maximum(position, 0.0)), np.sqrt(np.maximum(attitude, 0.0))


def accuracy_between_nodes(local: LocalTrajectory, node_times: Array, cov: Array, t: Array
                           ) -> tuple[Array, Array]:
    """:func:`node_accuracy` at times ``t`` inside the nodes' span, each sigma interpolated
    linearly between its nodes: the sigma of the interpolated correction were neighbouring
    nodes fully correlated, so never below it."""
    pos, att = node_accuracy(local, node_times, cov)
    seg, alpha = node_segments(node_times, t)
    a = alpha[:, None]
    return (1 - a) * pos[seg] + a * pos[seg + 1], (1 - a) * att[seg] + a * att[seg + 1]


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


WEAK_GNSS_FACTOR = 1.5  # weak GNSS: the horizontal smrmsg above 1.5x its median over the drive
# Weak passages count as seeing the same place when they cross one square of this size (about a
# patch window's length of street at 10 m/s; the passages of one street share its squares).
WEAK_PLACE_CELL_M = 25.0


def weak_passages_per_place(group_times: list[Array], weak: list[NDArray[np.bool_]],
                            position: Callable[[Array], Array]) -> list[Array]:
    """Per group and node step, how many weak passages see the place of that step: the most,
    over the step's start, middle and end, of the passages (stretches of consecutive weak steps,
    over all groups) that cross the same WEAK_PLACE_CELL_M square; 0 on steps that are not weak.

    Every passage over one weak street is coupled to every other through the patches they share:
    the elimination puts their nodes at that place into one clique.
    """
    t0 = np.concatenate([t[:-1][w] for t, w in zip(group_times, weak)])
    t1 = np.concatenate([t[1:][w] for t, w in zip(group_times, weak)])
    out = [np.zeros(len(w)) for w in weak]
    if len(t0) == 0:
        return out
    starts = np.concatenate([w & ~np.r_[False, w[:-1]] for w in weak])  # a passage's first step
    passage = np.cumsum(starts)[np.concatenate(weak)]
    samples = np.stack([t0, 0.5 * (t0 + t1), t1], -1)  # (n, 3)
    xy = position(samples.ravel())[:, :2]
    cell = np.floor(xy / WEAK_PLACE_CELL_M).astype(np.int64)
    _, cell_id = np.unique(cell, axis=0, return_inverse=True)
    cell_id = cell_id.ravel()
    seen = np.unique(np.stack([cell_id, np.repeat(passage, 3)], -1), axis=0)
    count = np.bincount(seen[:, 0], minlength=int(cell_id.max()) + 1)
    per_step = count[cell_id].reshape(-1, 3).max(axis=1).astype(float)
    at = np.cumsum([0] + [int(w.sum()) for w in weak])
    for g, w in enumerate(weak):
        out[g][w] = per_step[at[g]:at[g + 1]]
    return out


def refine_weak(group_times: list[Array], accuracy: TrajectoryAccuracy | None, fine_s: float,
                budget: int = 0, position: Callable[[Array], Array] | None = None,
                density: float = 0.0) -> tuple[list[Array], str | None]:
    """Node times with every step that touches weak GNSS split into steps of at most ``fine_s``,
    and a note when the ``density`` or the ``budget`` made them coarser.

    Where the smrmsg is raised the navigation error is larger and faster (decimetres within a
    few seconds): nodes a second apart, linearly interpolated, cannot follow it, and what they
    miss goes into the other runs and the boresight. Weak: the horizontal smrmsg at a node above
    WEAK_GNSS_FACTOR x its median over all the drive's nodes.

    Where many passages see one weak street (a city's canyon), the patches couple all their
    nodes at that place into one clique of the elimination, at a cost that grows faster than
    linearly with its size. ``density`` (0: none; ``position`` gives the local position at any
    time) bounds the nodes a second of one place holds over all its passages: a step that P
    passages see (:func:`weak_passages_per_place`) is split into steps of about P / ``density``
    s (its length over that, rounded). ``budget`` (0: none) bounds the nodes the splitting adds
    over all groups, splitting every weak step as finely as it allows. Without an accuracy
    file, or with ``fine_s`` 0, the times are kept.
    """
    if accuracy is None or fine_s <= 0:
        return group_times, None
    horizontal = [np.hypot(*accuracy.at(t)[0][:, :2].T) for t in group_times]
    limit = WEAK_GNSS_FACTOR * np.median(np.concatenate(horizontal))
    weak = [(h[:-1] > limit) | (h[1:] > limit) for h in horizontal]
    dt = [np.diff(times) for times in group_times]
    seconds = float(sum(d[w].sum() for d, w in zip(dt, weak)))
    splits = [np.where(w, np.maximum(np.ceil(d / fine_s - 1e-9), 1), 1).astype(np.int64)
              for d, w in zip(dt, weak)]
    notes = []
    if density > 0 and position is not None and seconds > 0:
        passages = weak_passages_per_place(group_times, weak, position)
        wide = [p / density > fine_s for p in passages]  # steps of about P / density there
        splits = [np.where(c, np.minimum(n, np.maximum(np.rint(d * density / np.maximum(p, 1)),
                                                       1)), n).astype(np.int64)
                  for n, c, d, p in zip(splits, wide, dt, passages)]
        if any(c.any() for c in wide):
            most = int(max(float(p.max(initial=0)) for p in passages))
            widest = max(float((d / n)[w].max(initial=0.0)) for d, n, w in zip(dt, splits, weak))
            notes.append(f"weak-GNSS nodes up to {widest:.2f} s apart instead of {fine_s:g} "
                         f"where up to {most} passages see the same place ([solver] "
                         f"weak_node_density {density:g} nodes a second of one place)")
    added = sum(int((n - 1).sum()) for n in splits)
    if 0 < budget < added:  # each weak step split into floor(its length / step) parts, at most
        step = max(seconds / (budget + int(sum(w.sum() for w in weak))), fine_s)
        splits = [np.minimum(n, np.where(w, np.maximum(np.floor(d / step + 1e-9), 1), 1)
                             ).astype(np.int64) for n, d, w in zip(splits, dt, weak)]
        parts = sum(int(n[w].sum()) for n, w in zip(splits, weak))
        notes.append(f"weak-GNSS nodes {seconds / parts:.2f} s apart on average instead of "
                     f"{fine_s:g}: {seconds:.0f} s of weak GNSS would have added {added} nodes, "
                     f"more than [solver] weak_node_budget ({budget})")
    out = []
    for times, d, n in zip(group_times, dt, splits):
        first = np.repeat(np.cumsum(n) - n, n)
        frac = (np.arange(n.sum()) - first) / np.repeat(n, n)
        out.append(np.r_[np.repeat(times[:-1], n) + np.repeat(d, n) * frac, times[-1]])
    return out, "; ".join(notes) or None


def positions_of(local: LocalTrajectory) -> Callable[[Array], Array]:
    """The trajectory's local position at any times (linear between its epochs)."""
    return lambda t: np.stack([np.interp(t, local.time, local.p_local[:, k]) for k in range(3)],
                              -1)


def preceding_groups(node_times: list[Array]) -> NDArray[np.int64]:
    """For each node group (disjoint in time), the group just before it in time (-1: the
    first)."""
    order = np.argsort([t[0] for t in node_times], kind="stable")
    out = np.full(len(node_times), -1, np.int64)
    out[order[1:]] = order[:-1]
    return out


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
    group_times, note = refine_weak(
        [node_times_for(t0, t1, solver.node_interval_s) for t0, t1 in spans], drive.accuracy,
        solver.weak_node_interval_s, solver.weak_node_budget, positions_of(drive.local),
        solver.weak_node_density)
    priors = [node_priors(drive.local, drive.accuracy, times, solver.default_position_sigma_m,
                          solver.default_attitude_sigma_deg) for times in group_times]
    runs = []
    for i, run in enumerate(chosen):
        navigation = run.navigation
        if navigation is None:
            navigation = ShotNavigation.of(*drive.local.interpolate(run.t, source=str(run.path))
                                           ).kept(drive.store.keep)
        g = group_of[i]
        runs.append(RunGeometry.from_navigation(run.name, g, run.scanner, run.t, run.x_scanner,
                                                navigation, group_times[g],
                                                C=drive.mountings[run.scanner].C,
                                                keep=drive.store.keep))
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
    if mode == "joint" and any(
            sc.estimate_boresight and one_driving_direction([r for r in runs if r.scanner == s])
            for s, sc in enumerate(scanners)):
        # With the trajectory held, lateral navigation errors between runs driven one way look
        # like a roll boresight: the first stage walked 1.53 deg off (configs/degenerate.toml,
        # a worse fixed point than the joint's own: RMS 0.695 against 0.675 mm).
        cfg_mode.solver.coarse_to_fine = False
    return Problem(runs, scanners, priors, cfg_mode, estimate_trajectory=mode != "boresight-only",
                   run_pairs=run_pairs, notes=[note] if note else [],
                   preceding_group=preceding_groups(group_times))

