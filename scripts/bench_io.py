"""Benchmark the input path on ONE core: read a LAS drive, convert it to local ENU, un-georeference.

    .venv/bin/python scripts/bench_io.py [--points 2400000] [--laz] [--profile]

Builds a synthetic straight 60 s drive (UTM 33N, ellipsoidal heights) of georeferenced points in
a temporary folder with graphcal.io.las.write_points, then times the steps calibration runs on
every input file: read_points, PointCrs.to_ecef, LocalFrame.ecef_to_local, ungeoreference.
Target: >= 1 million points/s overall.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
             "VECLIB_MAXIMUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import graphcal.georeference  # noqa: E402

from graphcal.geodesy import LocalFrame, PointCrs, parse_crs  # noqa: E402
from graphcal.georeference import Mounting, georeference, ungeoreference  # noqa: E402
from graphcal.io.las import read_points, write_points  # noqa: E402
from graphcal.trajectory import Trajectory  # noqa: E402

CRS = "EPSG:32633"


def synthetic_drive(n_points: int) -> tuple[Trajectory, Mounting, np.ndarray, np.ndarray]:
    """A 60 s straight drive north-east at 15 m/s, 200 Hz SBET, and scanner points along it."""
    t = 400_000.0 + np.arange(0.0, 60.0 + 1e-9, 0.005)
    s = t - t[0]
    frame = LocalFrame(np.radians(48.0), np.radians(15.0), 300.0)
    p_local = np.column_stack([10.6 * s, 10.6 * s, 0.01 * s])
    lat, lon, h = frame.local_to_geodetic(p_local)
    traj = Trajectory(time=t, lat=lat, lon=lon, height=h, roll=np.full_like(s, 0.01),
                      pitch=np.full_like(s, -0.02), heading=np.full_like(s, np.pi / 4),
                      source="synthetic SBET")
    mounting = Mounting.from_degrees([0.2, 0.0, -0.3], np.diag([1.0, -1.0, -1.0]),
                                     [0.1, -0.05, 0.2])
    rng = np.random.default_rng(0)
    t_shot = np.sort(rng.uniform(t[0] + 0.01, t[-1] - 0.01, n_points))
    azimuth = rng.uniform(0, 2 * np.pi, n_points)
    rng_m = rng.uniform(2.0, 40.0, n_points)
    x_scanner = np.column_stack([rng_m * np.cos(azimuth), rng_m * np.sin(azimuth),
                                 rng.uniform(-2.0, 5.0, n_points)])
    return traj, mounting, t_shot, x_scanner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=2_400_000)
    ap.add_argument("--laz", action="store_true", help="write and read LAZ instead of LAS")
    ap.add_argument("--profile", action="store_true", help="profile the timed steps (pyinstrument)")
    ap.add_argument("--georef-chunk", type=int, default=None,
                    help="what-if: override graphcal.georeference.CHUNK (points per chunk)")
    args = ap.parse_args()
    if args.georef_chunk:
        graphcal.georeference.CHUNK = args.georef_chunk

    traj, mounting, t_shot, x_scanner = synthetic_drive(args.points)
    frame = LocalFrame(float(traj.lat.mean()), float(traj.lon.mean()), float(traj.height.mean()))
    local = traj.in_frame(frame)
    point_crs = PointCrs(parse_crs(CRS, source="bench"))
    p_local = georeference(x_scanner, t_shot, local, mounting)
    xyz = point_crs.from_ecef(frame.local_to_ecef(p_local))

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / ("drive.laz" if args.laz else "drive.las")
        t0 = time.perf_counter()
        write_points(path, xyz, t_shot, CRS)
        t_write = time.perf_counter() - t0
        size_mb = path.stat().st_size / 1e6

        profiler = None
        if args.profile:
            from pyinstrument import Profiler

            profiler = Profiler(interval=0.0005)
            profiler.start()
        steps: list[tuple[str, float]] = []
        t0 = time.perf_counter()
        cloud = read_points(path)
        steps.append(("read_points", time.perf_counter() - t0))
        t0 = time.perf_counter()
        x_ecef = cloud.crs.to_ecef(cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2],
                                   source=str(path))
        steps.append(("PointCrs.to_ecef", time.perf_counter() - t0))
        t0 = time.perf_counter()
        p_read = frame.ecef_to_local(x_ecef)
        steps.append(("LocalFrame.ecef_to_local", time.perf_counter() - t0))
        t0 = time.perf_counter()
        x_back = ungeoreference(p_read, cloud.gps_time, local, mounting, source=str(path))
        steps.append(("ungeoreference", time.perf_counter() - t0))
        if profiler is not None:
            profiler.stop()

    n = len(cloud)
    err = np.abs(x_back - x_scanner).max()
    total = sum(dt for _, dt in steps)
    print(f"## bench_io: {n:,} points, {'LAZ' if args.laz else 'LAS'} {size_mb:.0f} MB, one core, "
          f"georeference.CHUNK = {graphcal.georeference.CHUNK:,}\n")
    print(f"write_points (setup, not timed in the total): {t_write:.2f} s, "
          f"{n / t_write / 1e6:.2f} M points/s\n")
    print("| step | seconds | M points/s |")
    print("|---|---:|---:|")
    for name, dt in steps:
        print(f"| {name} | {dt:.3f} | {n / dt / 1e6:.2f} |")
    print(f"| **overall** | **{total:.3f}** | **{n / total / 1e6:.2f}** |\n")
    print(f"round trip: max |x_scanner error| = {err * 1000:.2f} mm (LAS quantisation 1 mm)")
    verdict = "meets" if n / total >= 1e6 else "MISSES"
    print(f"target >= 1.00 M points/s overall: {verdict}")
    if profiler is not None:
        print(profiler.output_text(unicode=True, color=False, show_all=False))


if __name__ == "__main__":
    main()
