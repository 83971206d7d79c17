"""``simulate(config, out_dir)``: a complete synthetic mobile-mapping export with known truth.

Steps (each a function of :mod:`graphcal.simulate`):

1. world      build the street, or a city's street grid (buildings, ground, clutter), from the
              seed;
2. drive      the true trajectory, back and forth along the street (or through the city:
              :mod:`graphcal.simulate.city`);
3. navigation truth + errors (:mod:`graphcal.simulate.navigation`) = the navigation solution
              and its smrmsg;
4. scan       each run's line scans, ray-cast with the TRUE trajectory and TRUE mounting in
              chunks of lines; one run at a time is held, written and dropped;
5. export     each run georeferenced "as exported" (NAVIGATION solution, NOMINAL mounting), local
              -> ECEF -> UTM, written with graphcal's own writers; plus the project file and the
              truth.

Outputs in ``out_dir`` (written atomically; other files in the folder are left alone):
``sbet.out``, ``smrmsg.out``, ``run_<k>.las`` (or ``.laz``), optionally ``run_<k>_socs.las``
(scanner frame) with ``project_socs.toml``, ``project.toml``, ``truth.json`` and ``truth.npz``
(per-epoch truth and injected errors; keys listed in :func:`write_truth`).

The same config and seed give byte-identical files (LAS headers carry the creation date, so
"identical" holds for runs on the same day).
"""

from __future__ import annotations

import io
import json
import time as _time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pyproj import CRS

from graphcal.geodesy import LocalFrame, PointCrs
from graphcal.georeference import Mounting, georeference
from graphcal.io.atomic import atomic_path, write_text_atomic
from graphcal.io.las import write_points
from graphcal.io.sbet import write_sbet, write_smrmsg
from graphcal.simulate.config import SimulationConfig
from graphcal.simulate.navigation import (
    Drive,
    Navigation,
    WeakWindow,
    simulate_drive,
    simulate_navigation,
)
from graphcal.simulate.scanner import scan_run
from graphcal.simulate.world import R_local_street, World, build_world

Array = NDArray[np.float64]

#: WKT of the scanner's own coordinate system, the "CRS" of scanner-frame LAS files.
SOCS_WKT = (
    'ENGCRS["RIEGL SOCS",EDATUM["scanner origin"],CS[Cartesian,3],'
    'AXIS["x",unspecified,ORDER[1],LENGTHUNIT["metre",1]],'
    'AXIS["y",unspecified,ORDER[2],LENGTHUNIT["metre",1]],'
    'AXIS["z",unspecified,ORDER[3],LENGTHUNIT["metre",1]]]'
)


@dataclass
class SimulationOutput:
    """What :func:`simulate` wrote, and how long it took.

    Attributes
    ----------
    out_dir : the output folder.
    project : project.toml (world-frame runs).
    sbet, smrmsg : trajectory and accuracy files.
    runs : run_<k>.las/.laz, one per run.
    scanner_runs : run_<k>_socs.las when the scanner-frame copies were asked for.
    truth_json, truth_npz : the truth.
    points_per_run : number of points of each run.
    timings_s : seconds per step.
    """

    out_dir: Path
    project: Path
    sbet: Path
    smrmsg: Path
    runs: list[Path]
    scanner_runs: list[Path]
    truth_json: Path
    truth_npz: Path
    points_per_run: list[int]
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return int(sum(self.points_per_run))

    @property
    def runtime_s(self) -> float:
        return float(sum(self.timings_s.values()))


def utm_crs(lat_deg: float, lon_deg: float) -> str:
    """EPSG code of the WGS84 UTM zone of a position, e.g. 'EPSG:32633'."""
    zone = int(np.floor((lon_deg + 180.0) / 6.0)) % 60 + 1
    return f"EPSG:{(32600 if lat_deg >= 0 else 32700) + zone}"


def site_frame(config: SimulationConfig) -> LocalFrame:
    """The local ENU frame of the simulation (origin: the road at the street centre)."""
    s = config.site
    return LocalFrame(np.radians(s.lat_deg), np.radians(s.lon_deg), s.height_m)


def true_mounting(config: SimulationConfig) -> Mounting:
    s = config.scanner
    return Mounting.from_degrees(s.lever_arm_m, s.rotation, s.true_boresight_rpy_deg, name=s.name)


def nominal_mounting(config: SimulationConfig) -> Mounting:
    s = config.scanner
    return Mounting.from_degrees(s.lever_arm_m, s.rotation, s.nominal_boresight_rpy_deg,
                                 name=s.name)


def _rngs(seed: int, n_runs: int) -> tuple[np.random.Generator, ...]:
    """Independent streams: world, drive, navigation errors, then one per run's range noise."""
    children = np.random.SeedSequence(seed).spawn(3 + n_runs)
    return tuple(np.random.default_rng(c) for c in children)


def make_world(config: SimulationConfig, rng: np.random.Generator | None = None) -> World:
    """The world of a config: one street or a city (the same as :func:`simulate` builds for its
    seed, unless ``rng`` is given)."""
    rng = _rngs(config.seed, 0)[0] if rng is None else rng
    if config.city is not None:
        from graphcal.simulate.city import build_city

        return build_city(config.world, config.city, config.site.street_azimuth_deg, rng)
    return build_world(config.world, config.site.street_azimuth_deg, rng)


def make_drive(config: SimulationConfig, rng: np.random.Generator
               ) -> tuple[Drive, list[WeakWindow]]:
    """The true drive of a config, and the weak-GNSS stretches its route causes (a city's canyon)."""
    if config.city is not None:
        from graphcal.simulate.city import canyon_windows, simulate_city_drive

        az = config.site.street_azimuth_deg
        drive = simulate_city_drive(config.drive, config.world, config.city, az, rng)
        return drive, canyon_windows(drive, config.city, az, config.drive.lane_offset_m)
    return simulate_drive(config.drive, config.world, config.site.street_azimuth_deg,
                          config.runs, rng), []


def stopwatch() -> tuple[dict[str, float], Callable[[str], None]]:
    """(timings, lap): ``lap(name)`` adds the seconds since the previous lap to timings[name]."""
    timings: dict[str, float] = {}
    clock = _time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = _time.perf_counter()
        timings[name] = timings.get(name, 0.0) + now - clock
        clock = now

    return timings, lap


def simulate(config: SimulationConfig, out_dir: str | Path) -> SimulationOutput:
    """Simulate a six-run (or as configured) VZ-400 survey and write it like a real export.

    Parameters
    ----------
    config : the simulation config (:func:`graphcal.simulate.load_simulation_config`).
    out_dir : output folder; created if needed, only graphcal's own file names are written.

    Returns
    -------
    SimulationOutput
        Paths written, point counts and timings.
    """
    if config.lidar is not None:  # a spinning lidar instead of the line scanner
        from graphcal.simulate.spinning import simulate_spinning

        return simulate_spinning(config, out_dir)
    out_dir = Path(out_dir)
    timings, lap = stopwatch()
    rng_world, rng_drive, rng_nav, *rng_runs = _rngs(config.seed, len(config.scan_runs))
    frame = site_frame(config)
    crs_name = config.site.crs or utm_crs(config.site.lat_deg, config.site.lon_deg)
    point_crs = PointCrs(CRS.from_user_input(crs_name))

    world = make_world(config, rng_world)
    lap("world")
    drive, route_weak = make_drive(config, rng_drive)
    nav = simulate_navigation(drive, frame, config.navigation, config.drive.rate_hz,
                              config.drive.gps_week, config.drive.wander_angle_deg, rng_nav,
                              route_weak)
    truth_local = drive.local_trajectory()
    nav_local = nav.trajectory.in_frame(frame)
    lap("trajectory")

    # one run at a time: scanned, georeferenced, written and dropped before the next
    m_true, m_nominal = true_mounting(config), nominal_mounting(config)
    ext = ".laz" if config.output.laz else ".las"
    runs, socs_runs, counts = [], [], []
    for k, (run, rng) in enumerate(zip(config.scan_runs, rng_runs), start=1):
        scan = scan_run(world, truth_local, m_true, config.scanner, run.frame_angle_deg,
                        tuple(drive.run_windows[k - 1]), rng)
        lap("scan")
        p_local = georeference(scan.x_scanner, scan.time, nav_local, m_nominal,
                               source=f"run_{k}")
        xyz = point_crs.from_ecef(frame.local_to_ecef(p_local))
        lap("georeference")
        intensity = scan.intensity if config.output.intensity else None
        path = out_dir / f"run_{k}{ext}"
        write_points(path, xyz, scan.time, point_crs, point_source_id=k, intensity=intensity,
                     scale=config.output.scale_m, laz=config.output.laz)
        runs.append(path)
        if config.output.scanner_frame:
            socs = out_dir / f"run_{k}_socs{ext}"
            write_points(socs, scan.x_scanner, scan.time, SOCS_WKT, point_source_id=k,
                         intensity=intensity, scale=config.output.scale_m, laz=config.output.laz)
            socs_runs.append(socs)
        counts.append(len(scan.time))
        del scan, p_local, xyz, intensity
        lap("write points")

    sbet, smrmsg = out_dir / "sbet.out", out_dir / "smrmsg.out"
    write_sbet(sbet, nav.trajectory)
    write_smrmsg(smrmsg, nav.accuracy)
    project = out_dir / "project.toml"
    write_text_atomic(project, project_toml(config, crs_name, [p.name for p in runs], "world"))
    if socs_runs:
        write_text_atomic(out_dir / "project_socs.toml",
                          project_toml(config, crs_name, [p.name for p in socs_runs], "scanner"))
    truth_json, truth_npz = out_dir / "truth.json", out_dir / "truth.npz"
    write_truth(truth_json, truth_npz, config, crs_name, drive, nav, counts,
                [p.name for p in runs])
    lap("write trajectory and truth")
    return SimulationOutput(out_dir, project, sbet, smrmsg, runs, socs_runs, truth_json,
                            truth_npz, counts, timings)


def _toml_list(values) -> str:
    return "[" + ", ".join(_toml_value(v) for v in values) + "]"


def _toml_value(v) -> str:
    if isinstance(v, (list, tuple)):
        return _toml_list(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(float(v)) if isinstance(v, float) else repr(v)


def project_header(config: SimulationConfig, crs: str, comment: list[str]) -> list[str]:
    """The lines of a simulated project file up to its [[scanner]]: comment, frame, trajectory."""
    return [*comment, "[frame]", f"crs = {_toml_value(crs)}", "", "[trajectory]",
            'path = "sbet.out"', 'accuracy = "smrmsg.out"', f"gps_week = {config.drive.gps_week}",
            "", "[[scanner]]"]


def project_toml(config: SimulationConfig, crs: str, runs: list[str], points_frame: str) -> str:
    """The project file (../shared/CONVENTIONS.md) for the written runs."""
    s = config.scanner
    rotation = [[float(x) for x in row] for row in s.rotation]
    return "\n".join([
        *project_header(config, crs, [
            f"# graphcal project written by graphcal simulate (seed {config.seed}); the truth is in",
            "# truth.json, which graphcal calibrate does not read."]),
        f"name = {_toml_value(s.name)}",
        f"lever_arm_m = {_toml_list([float(x) for x in s.lever_arm_m])}",
        f"rotation = {_toml_list(rotation)}",
        f"boresight_rpy_deg = {_toml_list([float(x) for x in s.nominal_boresight_rpy_deg])}",
        f"points_frame = {_toml_value(points_frame)}",
        f"runs = {_toml_list(runs)}",
        "",
    ])


def _describe_view(direction: str, frame_angle_deg: float) -> tuple[str, str]:
    """(looking relative to the vehicle, street side seen) for a run."""
    a = np.radians(frame_angle_deg)
    lateral = "left" if np.sin(a) > 1e-9 else "right" if np.sin(a) < -1e-9 else ""
    longitudinal = "forward" if np.cos(a) > 1e-9 else "backward" if np.cos(a) < -1e-9 else ""
    if lateral and longitudinal and abs(np.cos(a)) < 0.05:
        longitudinal = ""
    looking = "-".join(x for x in (lateral, longitudinal) if x) or "forward"
    if not lateral:
        side = "none"
    else:
        side = lateral if direction == "forward" else ("right" if lateral == "left" else "left")
    return looking, side


def write_npz_deterministic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """An .npz (readable by numpy.load) with fixed zip timestamps, so equal data gives equal bytes."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key, value in arrays.items():
            array_bytes = io.BytesIO()
            np.lib.format.write_array(array_bytes, np.ascontiguousarray(value),
                                      allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, array_bytes.getvalue())
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getvalue())


def write_truth(json_path: Path, npz_path: Path, config: SimulationConfig, crs: str,
                drive: Drive, nav: Navigation, points_per_run: list[int],
                run_files: list[str]) -> None:
    """Write truth.json and truth.npz.

    truth.npz holds, at every SBET epoch (N = number of SBET records, same times):

    - ``time`` (N,) GPS seconds of week;
    - ``true_lat_rad``, ``true_lon_rad``, ``true_height_m`` (N,) true IMU position (WGS84,
      ellipsoidal height); ``true_roll_rad``, ``true_pitch_rad``, ``true_heading_rad`` (N,) true
      attitude, ``R_ned_body = Rz(h) Ry(p) Rx(r)``, true heading (no wander);
    - ``true_p_local`` (N, 3) true IMU position in the local ENU frame of truth.json
      ``local_frame``, metres;
    - ``position_error_ned_m`` (N, 3) injected navigation - true position, north/east/down at the
      true position, metres; ``position_error_local_m`` (N, 3) the same in local ENU;
    - ``attitude_error_rad`` (N, 3) injected navigation - true roll, pitch, heading, radians;
      ``attitude_error_local_rad`` (N, 3) rotation vector of ``R_local_body_nav @
      R_local_body_true.T`` (local ENU axes), radians;
    - ``position_sigma_m`` (N, 3) north/east/down and ``attitude_sigma_rad`` (N, 3)
      roll/pitch/heading true sigma of the error process (what smrmsg reports, interpolated,
      unless the config's navigation sets ``smrmsg_scale``, ``smrmsg_constant_in_weak``,
      ``heading_factor`` or ``zero_errors``).

    truth.json's ``navigation`` names the error model and those settings, and what the model drew
    (``random_walk_windows_s``: [t0, t1] per window; ``sinusoid_periods_s``: per axis north,
    east, down, roll, pitch, heading, the periods of its sinusoids).
    """
    t = nav.truth
    write_npz_deterministic(npz_path, {
        "time": t.time,
        "true_lat_rad": t.lat, "true_lon_rad": t.lon, "true_height_m": t.height,
        "true_roll_rad": t.roll, "true_pitch_rad": t.pitch, "true_heading_rad": t.heading,
        "true_p_local": drive.p_local,
        "position_error_ned_m": nav.error[:, :3],
        "position_error_local_m": nav.position_error_local,
        "attitude_error_rad": nav.error[:, 3:],
        "attitude_error_local_rad": nav.attitude_error_local,
        "position_sigma_m": nav.sigma[:, :3],
        "attitude_sigma_rad": nav.sigma[:, 3:],
    })
    s, n = config.scanner, config.navigation
    weak = []
    for seg in nav.weak:
        t0, t1 = seg.start_s, seg.end_s
        weak.append({"run": seg.run, "start_time_s": t0, "end_time_s": t1,
                     "ramp_s": min(seg.ramp_s, (t1 - t0) / 2),
                     "position_sigma_m": list(seg.position_sigma_m),
                     "attitude_sigma_deg": list(seg.attitude_sigma_deg)}
                    | ({} if seg.where == "config" else {"where": seg.where}))
    runs = []
    for k, (run, points) in enumerate(zip(config.scan_runs, points_per_run), start=1):
        t0, t1 = drive.run_windows[k - 1]
        entry = {"name": f"run_{k}", "file": run_files[k - 1], "point_source_id": k,
                 "start_time_s": float(t0), "end_time_s": float(t1),
                 "frame_angle_deg": run.frame_angle_deg}
        if config.city is None:
            looking, side = _describe_view(run.direction, run.frame_angle_deg)
            entry |= {"direction": run.direction,
                      "heading_deg": float(drive.run_heading_deg[k - 1]),
                      "looking": looking, "street_side": side}
        else:
            from graphcal.simulate.city import describe_run

            entry |= {"heading_deg": float(drive.run_heading_deg[k - 1])} | describe_run(run)
        runs.append(entry | {"points": points})
    truth = {
        "format": "graphcal-simulation-truth/1",
        "seed": config.seed,
        "crs": crs,
        "gps_week": config.drive.gps_week,
        "local_frame": {"lat_deg": config.site.lat_deg, "lon_deg": config.site.lon_deg,
                        "height_m": config.site.height_m},
        "street_azimuth_deg": config.site.street_azimuth_deg,
        "scanner": {
            "name": s.name,
            "true_boresight_rpy_deg": list(s.true_boresight_rpy_deg),
            "nominal_boresight_rpy_deg": list(s.nominal_boresight_rpy_deg),
            "lever_arm_m": list(s.lever_arm_m),
            "rotation": s.rotation,
            "range_noise_m": s.range_noise_m,
        },
        "navigation": {
            "process": f"{n.error_model}, independent per axis, x(t) = f sigma(t) g(t)",
            "correlation_time_s": n.correlation_time_s,
            "position_sigma_m": list(n.position_sigma_m),
            "attitude_sigma_deg": list(n.attitude_sigma_deg),
            "weak_gnss": weak,
            "error_model": n.error_model,
            "heading_factor": n.heading_factor,
            "smrmsg_scale": n.smrmsg_scale,
            "smrmsg_constant_in_weak": n.smrmsg_constant_in_weak,
            "zero_errors": n.zero_errors,
            **_drawn_for_json(nav.drawn),
        },
        "trajectory": {
            "file": npz_path.name,
            "rate_hz": config.drive.rate_hz,
            "start_time_s": float(t.time[0]), "end_time_s": float(t.time[-1]),
            "epochs": len(t.time),
        },
        "runs": runs,
        **({"city": city_truth(config)} if config.city is not None else {}),
        "simulation_config": config.model_dump(mode="json",
                                               exclude=None if config.city else {"city"}),
    }
    write_text_atomic(json_path, json.dumps(truth, indent=2) + "\n")


def city_truth(config: SimulationConfig) -> dict:
    """truth.json's ``city``: the grid, its streets and intersections in the local frame."""
    from graphcal.simulate.city import node_uv, plan_route

    city = config.city
    R = R_local_street(config.site.street_azimuth_deg)[:2, :2]
    n_u, n_v = city.blocks
    nodes = [{"node": [i, j], "east_north_m": (R @ node_uv(city, (i, j))).tolist()}
             for i in range(n_u + 1) for j in range(n_v + 1)]
    streets = [f"u{j}" for j in range(n_v + 1)] + [f"v{i}" for i in range(n_u + 1)]
    return {
        "blocks": list(city.blocks), "block_size_m": list(city.block_size_m),
        "azimuth_u_deg": config.site.street_azimuth_deg,
        "streets": streets,
        "canyon_street": city.canyon.street if city.canyon is not None else None,
        "intersections": nodes,
        "legs": [{"run": leg.run, "nodes": [list(n) for n in leg.nodes]}
                 for leg in plan_route(city)],
    }


def _drawn_for_json(drawn: dict) -> dict:
    out = {}
    if "random_walk_windows_s" in drawn:
        out["random_walk_windows_s"] = [[float(a), float(b)]
                                        for a, b in drawn["random_walk_windows_s"]]
    if "sinusoid_periods_s" in drawn:
        out["sinusoid_periods_s"] = np.asarray(drawn["sinusoid_periods_s"]).T.tolist()
    return out
