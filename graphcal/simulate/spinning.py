"""A spinning lidar (Velodyne / Ouster-like) on the simulated drive, written as PCD scans.

The world, the true drive and the navigation solution are those of :mod:`graphcal.simulate.run`
(same seed streams); only the sensor differs. The lidar scans the whole drive, U-turn included, so
the same walls are seen going out and coming back.

Lidar frame: x forward, y left, z up (Velodyne). Ring ``i`` looks at elevation ``el_i`` (evenly
spread over ``vertical_fov_deg``); column ``c`` of a revolution fires all rings together at
``c / (rate_hz * columns)`` after the revolution's start, at azimuth ``-2 pi c / columns`` (the
head turns clockwise seen from above, azimuth decreasing with time, as a Velodyne). A beam's
direction is ``(cos el cos az, cos el sin az, sin el)``.

Truth: ``R_body_lidar = Rbore(true_boresight_rpy_deg) C`` and the true lever arm; each ray is cast
from the TRUE trajectory at its true time. The lidar clock runs late by ``time_offset_s``: a point
measured at ``t`` is stamped ``t + time_offset_s`` (CONVENTIONS: a point stamped t was measured at
t - time_offset_s). The measured range is the true range plus Gaussian noise.

Files (``out_dir``): ``scans/<stamp>.pcd``, one per written revolution, named by the stamp of its
first column (GPS seconds of week, 6 decimals; the lidar clock), with fields x y z (float32, m,
lidar frame), intensity (float32), ring (uint16) and time (float32, s relative to the stamp);
``sbet.out``, ``smrmsg.out`` (the navigation solution), ``project.toml`` (``scans = "scans"``, the
NOMINAL rotation C and lever arm), ``truth.json`` (key ``lidar``: the truth) and ``truth.npz``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from graphcal.io.atomic import write_text_atomic
from graphcal.io.pcd import write_pcd
from graphcal.io.sbet import write_sbet, write_smrmsg
from graphcal.rotations import rpy_to_matrix
from graphcal.simulate.config import SimulationConfig, SpinningLidarSimConfig
from graphcal.simulate.navigation import Drive, simulate_navigation
from graphcal.simulate.run import (
    SimulationOutput,
    _rngs,
    _toml_list,
    _toml_value,
    make_drive,
    make_world,
    project_header,
    site_frame,
    stopwatch,
    utm_crs,
    write_truth,
)
from graphcal.simulate.scanner import _MAX_INCIDENCE_DEG, return_intensity
from graphcal.simulate.world import World
from graphcal.trajectory import LocalTrajectory

Array = NDArray[np.float64]

_CHUNK_RAYS = 400_000
_EDGE_S = 0.5   # no revolution closer than this to the ends of the drive


@dataclass(frozen=True)
class LidarTruth:
    """The true mounting and clock of the simulated lidar.

    Attributes
    ----------
    R_body_lidar : (3, 3) true rotation lidar -> body.
    lever_arm : (3,) true lever arm IMU -> lidar, body frame, m.
    time_offset_s : the lidar clock's lag: a point stamped t was measured at t - time_offset_s.
    C : (3, 3) the nominal rotation written to the project file.
    nominal_lever_arm : (3,) the nominal lever arm written to the project file, m.
    """

    R_body_lidar: Array
    lever_arm: Array
    time_offset_s: float
    C: Array
    nominal_lever_arm: Array


def lidar_truth(cfg: SpinningLidarSimConfig) -> LidarTruth:
    """The truth and the nominal of a lidar config."""
    C = np.asarray(cfg.rotation, np.float64)
    lever = np.asarray(cfg.lever_arm_m, np.float64)
    return LidarTruth(rpy_to_matrix(*np.radians(cfg.true_boresight_rpy_deg)) @ C, lever,
                      cfg.time_offset_s, C, lever + np.asarray(cfg.nominal_lever_arm_error_m))


def beam_directions(cfg: SpinningLidarSimConfig) -> tuple[Array, NDArray[np.uint16]]:
    """Unit beam directions (columns x rings, 3) in the lidar frame, column-major, and rings."""
    el = np.radians(np.linspace(*cfg.vertical_fov_deg, cfg.rings))
    az = -2.0 * np.pi * np.arange(cfg.columns) / cfg.columns
    d = np.stack([np.cos(el)[None, :] * np.cos(az)[:, None],
                  np.cos(el)[None, :] * np.sin(az)[:, None],
                  np.broadcast_to(np.sin(el), (cfg.columns, cfg.rings))], axis=-1)
    ring = np.broadcast_to(np.arange(cfg.rings, dtype=np.uint16), (cfg.columns, cfg.rings))
    return d.reshape(-1, 3), ring.reshape(-1).copy()


@dataclass
class Revolution:
    """The returns of one revolution.

    Attributes
    ----------
    stamp : GPS seconds of week of its first column, by the lidar clock.
    x_lidar : (N, 3) measured points, lidar frame, m (range noise included).
    t_rel : (N,) point times relative to the stamp, s (lidar clock).
    ring : (N,) uint16 ring of each point.
    intensity : (N,) uint16 simulated intensity.
    """

    stamp: float
    x_lidar: Array
    t_rel: Array
    ring: NDArray[np.uint16]
    intensity: NDArray[np.uint16]


def revolution_stamps(drive_time: Array, cfg: SpinningLidarSimConfig, time_offset_s: float
                      ) -> Array:
    """Stamps (lidar clock, whole microseconds) of the written revolutions within the drive."""
    period = 1.0 / cfg.rate_hz
    t0, t1 = drive_time[0] + _EDGE_S, drive_time[-1] - _EDGE_S - period
    k = np.arange(0, int(np.floor((t1 - t0) / period)) + 1, cfg.scan_stride)
    return np.round(t0 + time_offset_s + k * period, 6)


def scan_revolutions(world: World, trajectory: LocalTrajectory, truth: LidarTruth,
                     cfg: SpinningLidarSimConfig, stamps: Array, rng: np.random.Generator
                     ) -> list[Revolution]:
    """Ray-cast the revolutions starting at ``stamps`` (lidar clock) from the TRUE trajectory.

    Vectorised over all rays of a chunk of revolutions (rings x columns each).
    """
    d_lidar, ring = beam_directions(cfg)
    d_body = d_lidar @ truth.R_body_lidar.T
    n_cols, n_rays = cfg.columns, len(d_lidar)
    t_col = np.arange(n_cols) / (cfg.rate_hz * n_cols)                  # relative column times
    per_chunk = max(1, _CHUNK_RAYS // n_rays)
    cos_max = np.cos(np.radians(_MAX_INCIDENCE_DEG))
    out: list[Revolution] = []
    for first in range(0, len(stamps), per_chunk):
        chunk = stamps[first:first + per_chunk]
        t_true = (chunk[:, None] - truth.time_offset_s + t_col[None, :]).reshape(-1)
        p, R = trajectory.interpolate(t_true, source="simulated lidar columns")
        origin = p + R @ truth.lever_arm                                     # (K C, 3)
        direction = np.einsum("kcij,crj->kcri", R.reshape(len(chunk), n_cols, 3, 3),
                              d_body.reshape(n_cols, cfg.rings, 3)).reshape(-1, 3)
        origin = np.repeat(origin, cfg.rings, axis=0)
        t_hit, tri, normal = world.cast(origin, direction)
        cos_inc = np.abs(np.einsum("ij,ij->i", normal, direction))
        keep = (np.isfinite(t_hit) & (t_hit >= cfg.min_range_m) & (t_hit <= cfg.max_range_m)
                & (cos_inc >= cos_max)).reshape(len(chunk), n_rays)
        r_all = t_hit.reshape(len(chunk), n_rays)
        for k, stamp in enumerate(chunk):
            sel = np.flatnonzero(keep[k])
            r = r_all[k, sel] + rng.normal(0.0, cfg.range_noise_m, len(sel))
            j = k * n_rays + sel
            out.append(Revolution(float(stamp), r[:, None] * d_lidar[sel], t_col[sel // cfg.rings],
                                  ring[sel], return_intensity(world, tri[j], cos_inc[j], r)))
    return out


def true_drive(config: SimulationConfig) -> tuple[World, Drive]:
    """The world and true drive of a config, from the same seed streams as :func:`simulate`."""
    rng_world, rng_drive, *_ = _rngs(config.seed, len(config.scan_runs))
    return make_world(config, rng_world), make_drive(config, rng_drive)[0]


def simulate_spinning(config: SimulationConfig, out_dir: str | Path) -> SimulationOutput:
    """Simulate the drive with the spinning lidar of ``config.lidar`` and write it.

    Parameters
    ----------
    config : a simulation config with a ``[lidar]`` section.
    out_dir : output folder (scans/ inside it); only graphcal's own file names are written.

    Returns
    -------
    SimulationOutput
        ``runs`` are the scan files, ``points_per_run`` their point counts.
    """
    if config.lidar is None:
        raise ValueError("simulate_spinning needs a config with a [lidar] section")
    cfg, out_dir = config.lidar, Path(out_dir)
    timings, lap = stopwatch()
    rng_world, rng_drive, rng_nav, *rng_runs = _rngs(config.seed, len(config.scan_runs))
    world = make_world(config, rng_world)
    drive, route_weak = make_drive(config, rng_drive)
    frame = site_frame(config)
    nav = simulate_navigation(drive, frame, config.navigation, config.drive.rate_hz,
                              config.drive.gps_week, config.drive.wander_angle_deg, rng_nav,
                              route_weak)
    lap("world and trajectory")
    truth = lidar_truth(cfg)
    stamps = revolution_stamps(drive.time, cfg, truth.time_offset_s)
    revolutions = scan_revolutions(world, drive.local_trajectory(), truth, cfg, stamps,
                                   rng_runs[0])
    lap("scan")
    files = []
    for rev in revolutions:
        path = out_dir / "scans" / f"{rev.stamp:.6f}.pcd"
        write_pcd(path, {"x": rev.x_lidar[:, 0].astype(np.float32),
                         "y": rev.x_lidar[:, 1].astype(np.float32),
                         "z": rev.x_lidar[:, 2].astype(np.float32),
                         "intensity": rev.intensity.astype(np.float32), "ring": rev.ring,
                         "time": rev.t_rel.astype(np.float32)})
        files.append(path)
    lap("write scans")
    crs_name = config.site.crs or utm_crs(config.site.lat_deg, config.site.lon_deg)
    sbet, smrmsg = out_dir / "sbet.out", out_dir / "smrmsg.out"
    write_sbet(sbet, nav.trajectory)
    write_smrmsg(smrmsg, nav.accuracy)
    project = out_dir / "project.toml"
    write_text_atomic(project, spinning_project_toml(config, crs_name, truth))
    truth_json, truth_npz = out_dir / "truth.json", out_dir / "truth.npz"
    write_truth(truth_json, truth_npz, config, crs_name, drive, nav, [], [])
    doc = json.loads(truth_json.read_text(encoding="utf-8"))
    del doc["scanner"], doc["runs"]
    doc["passes"] = [{"start_time_s": float(a), "end_time_s": float(b), "heading_deg": float(h)}
                     for (a, b), h in zip(drive.run_windows, drive.run_heading_deg)]
    doc["lidar"] = {
        "name": cfg.name,
        "R_body_lidar": truth.R_body_lidar.tolist(),
        "true_boresight_rpy_deg": list(cfg.true_boresight_rpy_deg),
        "rotation_nominal": truth.C.tolist(),
        "rotation_in_project": cfg.write_rotation,
        "lever_arm_m": truth.lever_arm.tolist(),
        "nominal_lever_arm_m": truth.nominal_lever_arm.tolist(),
        "time_offset_s": truth.time_offset_s,
        "time_offset_convention": "a point stamped t was measured at t - time_offset_s",
        "rings": cfg.rings, "rate_hz": cfg.rate_hz, "columns": cfg.columns,
        "vertical_fov_deg": list(cfg.vertical_fov_deg), "range_noise_m": cfg.range_noise_m,
        "scans_folder": "scans", "scans": len(files),
        "points": int(sum(len(r.t_rel) for r in revolutions)),
    }
    write_text_atomic(truth_json, json.dumps(doc, indent=2) + "\n")
    lap("write trajectory and truth")
    return SimulationOutput(out_dir, project, sbet, smrmsg, files, [], truth_json, truth_npz,
                            [len(r.t_rel) for r in revolutions], timings)


def spinning_project_toml(config: SimulationConfig, crs: str, truth: LidarTruth) -> str:
    """The project file of a simulated spinning-lidar drive (nominal mounting, scans folder)."""
    cfg = config.lidar
    assert cfg is not None
    lines = [
        *project_header(config, crs, [
            f"# graphcal project written by graphcal simulate (seed {config.seed}, spinning lidar);",
            "# the truth is in truth.json, which graphcal calibrate does not read."]),
        f"name = {_toml_value(cfg.name)}",
        'scans = "scans"',
        f"lever_arm_m = {_toml_list([round(float(x), 6) for x in truth.nominal_lever_arm])}",
    ]
    if cfg.write_rotation:
        lines.append(f"rotation = {_toml_list(truth.C.tolist())}")
    lines += ["boresight_rpy_deg = [0.0, 0.0, 0.0]", f"revolution_s = {1.0 / cfg.rate_hz!r}", "",
              "[solver]", "estimate_lever_arm = true", "estimate_time_offset = true", ""]
    return "\n".join(lines)
