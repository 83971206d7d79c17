"""A spinning lidar's drive: its scans, their odometry and hand-eye, and chunks that act as runs.

    lidar = initialise(project, scanner_index, local)   # scans, kiss-icp, hand-eye: C, arm, offset
    chunks = chunk_runs(lidar, cfg.spinning, local)      # drive.Run per chunk of consecutive scans

The factor graph works on runs; a spinning lidar has revolutions of a fraction of a second. A
chunk gathers ``chunk_s`` seconds of consecutive revolutions (thinned uniformly to
``max_points_per_chunk``) and becomes one run: lidar-frame points and their STAMPED times. All
chunks of a drive share one trajectory (graphcal.spinning.problem).

Initialisation (issue 10 item 2): kiss-icp odometry over every scan, then the hand-eye
(graphcal.spinning.handeye). The rotation C the graph linearises around is the project's when it
gives one (the boresight then starts from the hand-eye's R C^T when the hand-eye determines it:
a nominal degrees off) and the hand-eye's rotation when ``rotation`` is omitted (any mounting);
the lever arm starts from the hand-eye wherever it determined a component, and the clock offset
from the hand-eye's when plausible.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from graphcal.config import Project, SpinningConfig
from graphcal.errors import InputError
from graphcal.io.scans import Scan, read_scanner_scans
from graphcal.rotations import matrix_to_rpy
from graphcal.spinning.handeye import HandEyeResult, hand_eye
from graphcal.spinning.odometry import LidarOdometry, run_odometry
from graphcal.trajectory import LocalTrajectory

Array = NDArray[np.float64]


@dataclass
class SpinningLidar:
    """One spinning lidar of a project, initialised.

    Attributes
    ----------
    scanner : index of its ``[[scanner]]``.
    path : its scans folder or bag.
    scans : every revolution read (lidar frame, stamped times).
    odometry, hand_eye : kiss-icp's poses and the hand-eye mounting found from them.
    C : (3, 3) the rotation lidar -> body the adjustment linearises around: the project's, or
        the hand-eye's when the project gives none (``C_source`` "project" or "hand-eye").
    boresight_rpy_init : (3,) rad, the boresight the solve starts from (against C).
    lever_arm_init : (3,) m, the lever arm it starts from.
    time_offset_init_s : the clock offset it starts from (a point stamped t was measured at
        t - offset).
    timings : seconds spent reading, registering and in the hand-eye.
    """

    scanner: int
    path: Path
    scans: list[Scan]
    odometry: LidarOdometry
    hand_eye: HandEyeResult
    C: Array
    C_source: str
    boresight_rpy_init: Array
    lever_arm_init: Array
    time_offset_init_s: float
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def orthonormal(R: Array) -> Array:
    """The rotation nearest to R (SVD), det +1."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def initialise(project: Project, s: int, local: LocalTrajectory) -> SpinningLidar:
    """Read the scans of scanner ``s``, run kiss-icp and the hand-eye, and choose the start.

    Raises
    ------
    InputError
        No scan within the trajectory, or the scans cannot be read (named by the readers).
    """
    cfg = project.config
    sc = cfg.scanner[s]
    path = project.resolve(sc.scans)
    t0 = time.perf_counter()
    scans = [scan for scan in read_scanner_scans(project, sc) if len(scan)]
    inside = [scan for scan in scans if local.coverage(np.array([scan.t.min(), scan.t.max()]))
              .inside.all()]
    if len(inside) < 3:
        raise InputError(f"{path}: {len(inside)} of {len(scans)} scans lie within the trajectory "
                         f"{local.time[0]:.3f} .. {local.time[-1]:.3f} s (GPS seconds of week); "
                         "check the time base of the scans ([[scanner]] time_base) and the "
                         "trajectory")
    t1 = time.perf_counter()
    odometry = run_odometry(inside)
    t2 = time.perf_counter()
    he = hand_eye(odometry.time, odometry.T_odom_lidar, local, ok=odometry.ok,
                  estimate_offset=cfg.solver.estimate_time_offset)
    t3 = time.perf_counter()
    notes = []
    R_he = orthonormal(he.R_body_lidar)
    nominal_rpy = np.radians(np.asarray(sc.boresight_rpy_deg, float))
    if sc.rotation is None:
        C, source, rpy = R_he, "hand-eye", np.zeros(3)
        if not he.rotation_determined.all():
            notes.append("rotation omitted and the hand-eye did not determine it (sigma "
                         f"{np.round(he.rotation_sigma_deg, 2).tolist()} deg): the graph starts "
                         "from a poor rotation; give a nominal rotation")
    else:
        C, source = np.asarray(sc.rotation, float), "project"
        rpy = nominal_rpy
        if he.rotation_determined.all():
            rpy = matrix_to_rpy(R_he @ C.T)
    lever = np.asarray(sc.lever_arm_m, float).copy()
    lever[he.lever_arm_determined] = he.lever_arm_m[he.lever_arm_determined]
    offset = 0.0
    if cfg.solver.estimate_time_offset and he.time_offset is not None and \
            he.time_offset.plausible:
        offset = he.time_offset.time_offset_s
    return SpinningLidar(s, path, inside, odometry, he, C, source, np.asarray(rpy, float), lever,
                         float(offset), {"read_scans": t1 - t0, "odometry": t2 - t1,
                                         "hand_eye": t3 - t2}, notes)


@dataclass
class Chunk:
    """Consecutive revolutions of one lidar gathered into one run of the adjustment."""

    name: str
    scans: NDArray[np.int64]  # indices into SpinningLidar.scans
    x_lidar: Array  # (N, 3) thinned points, lidar frame
    t_stamp: Array  # (N,) their stamped times (lidar clock)


OFFSET_MARGIN_S = 0.1  # the clock offset may move this far from its start


def make_chunks(lidar: SpinningLidar, cfg: SpinningConfig, local: LocalTrajectory,
                name: str, margin_s: float = OFFSET_MARGIN_S) -> list[Chunk]:
    """Chunks of ``cfg.chunk_s`` seconds of scans, each thinned to ``cfg.max_points_per_chunk``.

    Points whose time (shifted by up to ``margin_s`` for the clock offset) the trajectory cannot
    serve (beyond its ends, in a gap) are left out.
    """
    start = np.array([s.t.min() for s in lidar.scans])
    index = np.floor((start - start[0]) / cfg.chunk_s).astype(np.int64)
    chunks = []
    for k in np.unique(index):
        members = np.flatnonzero(index == k)
        x = np.concatenate([lidar.scans[i].x_lidar for i in members])
        t = np.concatenate([lidar.scans[i].t for i in members])
        # at every time the offset may take within the margin
        keep = np.flatnonzero(local.served_within(t - lidar.time_offset_init_s, margin_s))
        if len(keep) > cfg.max_points_per_chunk:
            keep = keep[np.linspace(0, len(keep) - 1, cfg.max_points_per_chunk).astype(np.int64)]
        if len(keep) < 100:
            continue
        chunks.append(Chunk(f"{name}_{len(chunks):03d}", members, x[keep], t[keep]))
    if len(chunks) < 2:
        raise InputError(f"{lidar.path}: the scans make {len(chunks)} chunk(s) of "
                         f"{cfg.chunk_s:g} s within the trajectory; at least 2 are needed")
    return chunks
