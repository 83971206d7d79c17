"""Everything a calibration writes: calibration.json, protocol.txt, residuals.png, the corrected
SBET and the corrected LAS/LAZ of every run. Each file is written whole or not at all.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from graphcal.adjustment import Adjustment, Problem
from graphcal.drive import Drive
from graphcal.errors import ConfigError
from graphcal.io.atomic import write_text_atomic
from graphcal.io.calibration_json import RESULT_FILE, result_json
from graphcal.io.las import write_like, write_points
from graphcal.io.sbet import write_sbet, write_smrmsg
from graphcal.model import (
    Estimate,
    georeference_run,
    interpolate_nodes,
    node_segments,
    rotate_vectors,
)
from graphcal.plots import CROSS_SECTION_FILE, RESIDUALS_FILE, plot_cross_section, plot_residuals
from graphcal.problem import accuracy_between_nodes
from graphcal.protocol import PROTOCOL_FILE, protocol_from_json
from graphcal.result import CalibrationResult
from graphcal.sections import SectionPlane, facade_of, select_cross_section
from graphcal.trajectory import LocalTrajectory, Trajectory, TrajectoryAccuracy

if TYPE_CHECKING:
    from graphcal.pipeline import Calibration

Array = np.ndarray


def write_result(result: CalibrationResult, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write calibration.json, protocol.txt and residuals.png into out_dir, each atomically.

    Returns
    -------
    dict with keys "result", "protocol", "residuals" and the paths written.
    """
    out = Path(out_dir)
    data = result_json(result)
    paths = {
        "result": out / RESULT_FILE,
        "protocol": out / PROTOCOL_FILE,
        "residuals": out / RESIDUALS_FILE,
    }
    write_text_atomic(paths["result"], json.dumps(data, indent=2, allow_nan=False) + "\n")
    write_text_atomic(paths["protocol"], protocol_from_json(data))
    plot_residuals(result, paths["residuals"])
    return paths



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
        theta, d = interpolate_nodes(est.nodes[i], *node_segments(nt, local.time[sel]))
        p[sel] += d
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
            new = run.crs.from_ecef(drive.frame.local_to_ecef(p_local))
            xyz[slice(None) if run.file_index is None else run.file_index] = new
        stem = path.stem
        if stems.count(stem) > 1:
            stem = f"{cfg.scanner[drive.runs[members[0]].scanner].name}_{stem}"
        suffix = path.suffix if fmt == "same" else f".{fmt}"
        out = out_dir / f"{stem}_adjusted{suffix}"
        write_like(path, out, xyz)
        written.append(out)
    return written


MAP_FILE = "map.laz"


def write_map(calib: Calibration, out_dir: Path, all_points: bool = False) -> Path:
    """A spinning lidar's georeferenced map as out_dir/map.laz: every chunk's points with the final
    extrinsic, clock offset and trajectory (every point of every scan with ``all_points``).

    Coordinates in the project's [frame] crs, or ECEF (EPSG:4978) when it names none; gps_time
    is the measurement time (stamp - clock offset); point_source_id the chunk number.
    """
    from graphcal.geodesy import PointCrs, parse_crs
    from graphcal.spinning.problem import lidar_geometry

    drive, problem, est = calib.drive, calib.problem, calib.solution.estimate
    crs = PointCrs(parse_crs(drive.project.config.frame.crs or "EPSG:4978",
                               source=f"{drive.project.path}: [frame] crs"))
    name = problem.scanners[0].name
    offset = calib.result.scanners[name].time_offset_s or drive.spinning.time_offset_init_s
    if all_points:
        scans = drive.spinning.scans
        xyz, t, ids = [], [], []
        for k, chunk in enumerate(drive.chunks):
            x = np.concatenate([scans[i].x_lidar for i in chunk.scans])
            stamp = np.concatenate([scans[i].t for i in chunk.scans])
            served = drive.local.coverage(stamp - offset).inside
            geom = lidar_geometry(drive, chunk.name, x[served], stamp[served], offset,
                                  problem.node_times[0])
            xyz.append(georeference_run(geom, est))
            t.append(geom.t)
            ids.append(np.full(len(geom.t), k, np.uint16))
    else:
        xyz = [georeference_run(g, est) for g in problem.runs]
        t = [g.t for g in problem.runs]
        ids = [np.full(len(g.t), k, np.uint16) for k, g in enumerate(problem.runs)]
    p_local = np.concatenate(xyz)
    out = out_dir / MAP_FILE
    write_points(out, crs.from_ecef(drive.frame.local_to_ecef(p_local)), np.concatenate(t), crs,
                 point_source_id=np.concatenate(ids))
    return out


def write_corrected_sbet(calib: Calibration, out_dir: Path) -> Path:
    """The corrected navigation as out_dir/sbet_adjusted.out (see :func:`corrected_trajectory`)."""
    out = out_dir / "sbet_adjusted.out"
    write_sbet(out, corrected_trajectory(calib.drive, calib.problem, calib.solution.estimate))
    return out


ADJUSTED_ACCURACY_FILE = "smrmsg_adjusted.out"


def corrected_accuracy(drive: Drive, problem: Problem, node_cov: list[Array]
                       ) -> TrajectoryAccuracy:
    """The accuracy of the corrected trajectory at the navigation's epochs, as an smrmsg states it.

    Inside every run's span the position and attitude RMS are the adjustment's a-posteriori
    sigmas of the nodes (``node_cov``, per node group, from Solution.node_cov), interpolated
    linearly between nodes (:func:`graphcal.problem.accuracy_between_nodes`). Outside the runs,
    and for the velocity everywhere (graphcal does not estimate velocities), the navigation's
    own accuracy as it was: the input smrmsg, or without one the [solver] default sigmas and a
    velocity RMS of zero.
    """
    local, acc = drive.local, drive.accuracy
    t = local.time
    if acc is not None:
        def at(columns: Array) -> Array:
            return np.stack([np.interp(t, acc.time, c) for c in columns.T], -1)
        position, attitude, velocity = at(acc.position_rms), at(acc.attitude_rms), \
            at(acc.velocity_rms)
    else:
        solver = drive.project.config.solver
        position = np.tile(np.asarray(solver.default_position_sigma_m, float), (len(t), 1))
        attitude = np.tile(np.radians(solver.default_attitude_sigma_deg), (len(t), 1))
        velocity = np.zeros((len(t), 3))
    for nt, cov in zip(problem.node_times, node_cov):
        sel = np.flatnonzero((t >= nt[0]) & (t <= nt[-1]))
        if len(sel) == 0:
            continue
        position[sel], attitude[sel] = accuracy_between_nodes(local, nt, cov, t[sel])
    return TrajectoryAccuracy(t.copy(), position, velocity, attitude,
                              source=ADJUSTED_ACCURACY_FILE)


def write_corrected_accuracy(calib: Calibration, out_dir: Path) -> Path | None:
    """The corrected trajectory's accuracy as out_dir/smrmsg_adjusted.out, record for record
    beside sbet_adjusted.out (see :func:`corrected_accuracy`); None with the trajectory held
    (``--mode boresight-only``: sbet_adjusted.out is the navigation, its accuracy the input's)."""
    if not calib.problem.estimate_trajectory:
        return None
    out = out_dir / ADJUSTED_ACCURACY_FILE
    write_smrmsg(out, corrected_accuracy(calib.drive, calib.problem, calib.solution.node_cov))
    return out



def section_clouds(calib: Calibration, width_m: float
                   ) -> tuple[SectionPlane, dict[str, Array], dict[str, Array]] | None:
    """The points of every run in a width_m slab through the densest facade, before and after.

    The same plane and slab as the recording's cross-section; None when no patch is vertical.
    """
    problem, sol = calib.problem, calib.solution
    plane = facade_of(sol.patches)
    if plane is None:
        return None
    initial = Adjustment(problem).initial_estimate()
    before, after = {}, {}
    for run in problem.runs:
        p = georeference_run(run, initial)
        inside = np.flatnonzero(select_cross_section(p, plane.origin, plane.normal, width_m))
        before[run.name] = p[inside]
        after[run.name] = georeference_run(run, sol.estimate, inside)
    return plane, before, after


def write_cross_section(calib: Calibration, out_dir: Path) -> Path | None:
    """out_dir/cross_section.png, the seed's Figure 8; None when the drive has no facade."""
    width = calib.drive.project.config.output.cross_section_width_m
    section = section_clouds(calib, width)
    if section is None:
        return None
    plane, before, after = section
    out = out_dir / CROSS_SECTION_FILE
    plot_cross_section(before, after, plane, out,
                       f"{width:g} m cross-section through the densest facade "
                       f"({plane.n_points:,} patch points)")
    return out
