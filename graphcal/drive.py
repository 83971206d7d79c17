"""Reading a drive: the trajectory, its accuracy and every run, brought into the scanner frame.

    drive = load_drive(project)   # Drive: local frame, trajectory, mountings, runs (SOCS points)

Points exported georeferenced (points_frame = "world") are un-georeferenced with the navigation
and the nominal mounting, so that every later stage works on scanner-frame points and shot times.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from graphcal.config import Project
from graphcal.errors import ConfigError, InputError
from graphcal.geodesy import LocalFrame, PointCrs
from graphcal.georeference import (
    CHUNK,
    Mounting,
    ungeoreference_into,
    ungeoreference_keeping_navigation,
)
from graphcal.io.csv_trajectory import read_trajectory
from graphcal.io.las import (
    count_points,
    read_points,
    split_by_point_source_id,
    stream_points,
    streamable,
)
from graphcal.io.sbet import read_smrmsg
from graphcal.store import ShotStore, StoreWriter, mapped_dict, restored_dict
from graphcal.trajectory import LocalTrajectory, ShotNavigation, Trajectory, TrajectoryAccuracy

if TYPE_CHECKING:  # the spinning path imports kiss-icp and open3d (0.55 s, 150 MB): only for it
    from graphcal.spinning.drive import Chunk, SpinningLidar

Array = NDArray[np.float64]
Progress = Callable[[str, float], None]


class Workers(Protocol):
    """Where files can be read in parallel (graphcal.tiles.TileEngine): ``fn(item, *shared)``
    of every item, in order."""

    def map(self, fn: Callable[..., Any], items: list, *shared: Any) -> list: ...

    def check_shared(self, folder: str) -> None: ...


def no_progress(_: str, __: float) -> None:
    """A progress callback that reports nothing."""
    return None


@dataclass
class Run:
    """One run (strip) in the scanner frame, with what is needed to write it back corrected."""

    name: str
    scanner: int
    path: Path
    x_scanner: Array  # (N, 3) SOCS metres
    t: Array  # (N,) GPS seconds of week
    crs: PointCrs | None  # of the file, to write it back; None for a spinning lidar's chunk
    file_index: NDArray[np.int64] | None = None  # indices in the file when split by source id
    # The navigation at each shot, kept from un-georeferencing (files in the scanner frame and
    # spinning lidars' chunks have none: graphcal.problem interpolates it for them).
    navigation: ShotNavigation | None = None

    def __getstate__(self) -> dict:  # a store's memory maps as their files' names
        return mapped_dict(self.__dict__)

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(restored_dict(state))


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
    spinning: SpinningLidar | None = None  # the spinning lidar whose chunks are the runs
    chunks: list[Chunk] = field(default_factory=list)
    store: ShotStore = field(default_factory=ShotStore)  # where the runs' shots live


def load_drive(project: Project, progress: Progress = no_progress,
               only: set[Path] | None = None, workers: Workers | None = None) -> Drive:
    """Read the trajectory, its accuracy and every run, and bring the runs into the scanner frame.

    With ``workers`` (the Dask tiles' engine) and the shot store on disk, the files are read on
    the workers, each straight into the store; the rest in this process.

    With ``only`` (resolved paths) just those run files are read (runs added to a stored
    adjustment, graphcal.incremental).

    A spinning lidar (``scans``) is read, registered and initialised by graphcal.spinning.drive;
    its runs are chunks of consecutive revolutions (lidar frame, stamped times).
    """
    cfg = project.config
    spinning = [s for s, sc in enumerate(cfg.scanner) if sc.scans is not None]
    if spinning and (len(spinning) > 1 or len(cfg.scanner) > 1):
        raise ConfigError(f"{project.path}: a project with a spinning lidar (scans) holds that "
                          "one scanner only in this graphcal version; calibrate each lidar in "
                          "a project of its own")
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
    if spinning:
        return _spinning_drive(project, spinning[0], frame, trajectory, local, accuracy,
                               timings, progress)

    # Scanner-frame files carry their own (engineering) CRS record: [frame] crs is for
    # georeferenced files only.
    files = [(path, s, sc.points_frame, None if sc.points_frame == "scanner" else cfg.frame.crs)
             for s, sc in enumerate(cfg.scanner) for path in map(project.resolve, sc.runs)
             if only is None or path.resolve() in only]
    n_files = len(files)
    counted = sum(count_points(f[0]) for f in files) if cfg.memory.shots == "auto" else 0
    store = ShotStore.for_drive(project, counted)
    drive_frame = _DriveFrame(frame, trajectory, local, project)
    mountings = [Mounting.from_degrees(sc.lever_arm_m, sc.rotation, sc.boresight_rpy_deg,
                                       name=sc.name) for sc in cfg.scanner]
    streamed: dict[tuple[Path, int], tuple[Run, float, float]] = {}  # by file and scanner
    if store.on_disk:
        jobs = [(path, s, points_frame, crs, mountings[s]) for path, s, points_frame, crs in files
                if not cfg.scanner[s].split_by_point_source_id
                and streamable(path, cfg.trajectory.gps_week)]
        if workers is not None and jobs:
            progress(f"reading {len(jobs)} files on the workers", 0.0)
            jobs = [job + (store.writer(f"r{k:04d}-"),) for k, job in enumerate(jobs)]
            workers.check_shared(jobs[0][-1].folder)
            for job, (run, *seconds) in zip(jobs, workers.map(_read_job, jobs, drive_frame)):
                streamed[job[0], job[1]] = (_adopted(run, store), *seconds)
        else:
            for k, job in enumerate(jobs):
                progress(f"reading {job[0].name}", k / max(n_files, 1))
                streamed[job[0], job[1]] = _read_job(job + (store,), drive_frame)
    runs = []
    done = 0
    t_read = t_georef = 0.0
    for path, s, points_frame, crs in files:
        sc, mounting = cfg.scanner[s], mountings[s]
        if (path, s) in streamed:
            run, reading, seconds = streamed[path, s]
            runs.append(run)
            t_read, t_georef = t_read + reading, t_georef + seconds - reading
            done += 1
            continue
        progress(f"reading {path.name}", done / max(n_files, 1))
        ta = time.perf_counter()
        cloud = read_points(path, crs=crs, gps_week=cfg.trajectory.gps_week)
        _check_week(cloud.time_encoding, cloud.gps_week, trajectory, path)
        t_read += time.perf_counter() - ta
        parts = (split_by_point_source_id(cloud) if sc.split_by_point_source_id
                 else [(None, cloud)])
        for source_id, part in parts:
            tb = time.perf_counter()
            name = path.stem if source_id is None else f"{path.stem}_{source_id}"
            navigation = None
            if points_frame == "scanner":
                x_scanner = part.xyz
            else:
                p_local = frame.ecef_to_local(part.crs.to_ecef(*part.xyz.T, source=str(path)))
                x_scanner, navigation = ungeoreference_keeping_navigation(
                    p_local, part.gps_time, local, mounting, source=str(path))
                del p_local
                navigation = navigation.kept(store.keep)
            x_scanner, gps_time = store.keep(x_scanner), store.keep(part.gps_time)
            index = (store.keep(np.flatnonzero(cloud.point_source_id == source_id))
                     if source_id is not None else None)
            # Only the CRS of the file is kept: its coordinates are not needed again.
            runs.append(Run(name, s, path, x_scanner, gps_time, part.crs, index,
                            navigation))
            t_georef += time.perf_counter() - tb
        done += 1
    if len({r.name for r in runs}) != len(runs):  # e.g. run_1.las of two scanners
        for r in runs:
            r.name = f"{cfg.scanner[r.scanner].name}_{r.name}"
    if len({r.name for r in runs}) != len(runs):
        raise ConfigError(f"{project.path}: a run file is listed twice; list each file once")
    timings["read_points"] = t_read
    timings["ungeoreference"] = t_georef
    return Drive(project, frame, trajectory, local, accuracy, mountings, runs, timings,
                 store=store)


def _spinning_drive(project: Project, s: int, frame: LocalFrame, trajectory: Trajectory,
                    local: LocalTrajectory, accuracy: TrajectoryAccuracy | None,
                    timings: dict[str, float], progress: Progress) -> Drive:
    """The drive of one spinning lidar: initialised (odometry, hand-eye), its chunks as runs."""
    from graphcal.spinning.drive import initialise, make_chunks

    cfg = project.config
    sc = cfg.scanner[s]
    progress(f"reading and registering the scans of {sc.name}", 0.1)
    lidar = initialise(project, s, local)
    chunks = make_chunks(lidar, cfg.spinning, local, sc.name)
    mounting = Mounting(np.asarray(sc.lever_arm_m, float), lidar.C,
                        np.radians(np.asarray(sc.boresight_rpy_deg, float))
                        if lidar.C_source == "project" else np.zeros(3))
    runs = [Run(c.name, s, lidar.path, c.x_lidar, c.t_stamp, None) for c in chunks]
    timings.update(lidar.timings)
    return Drive(project, frame, trajectory, local, accuracy, [mounting], runs, timings,
                 spinning=lidar, chunks=chunks)


def _check_week(encoding: str, week: int | None, trajectory: Trajectory, path: Path) -> None:
    if encoding == "adjusted" and trajectory.gps_week is not None \
            and week is not None and week != trajectory.gps_week:
        raise InputError(f"{path}: points are from GPS week {week}, the trajectory "
                         f"from week {trajectory.gps_week}; check [trajectory] gps_week")


@dataclass
class _DriveFrame:
    """What reading a run needs of the drive: its frame, trajectory, project."""

    frame: LocalFrame
    trajectory: Trajectory
    local: LocalTrajectory
    project: Project


def _read_job(job: tuple, drive: _DriveFrame) -> tuple[Run, float, float]:
    """One file read into the store (on a worker, or here): the run, the seconds spent reading
    the file and in all. ``job``: path, scanner, points frame, CRS, mounting, store (writer)."""
    path, scanner, points_frame, crs, mounting, store = job
    start = time.perf_counter()
    run, reading = _streamed_run(path, scanner, points_frame, crs, drive, store, mounting)
    return run, reading, time.perf_counter() - start


def _adopted(run: Run, store: ShotStore) -> Run:
    """A run a worker read into ``store``, its arrays the store's own (kept while in use)."""
    nav = run.navigation
    return replace(run, x_scanner=store.adopt(run.x_scanner), t=store.adopt(run.t),
                   navigation=None if nav is None else nav.kept(store.adopt))


def _streamed_run(path: Path, scanner: int, points_frame: str, crs: str | None,
                  drive: _DriveFrame, store: StoreWriter, mounting: Mounting
                  ) -> tuple[Run, float]:
    """A run read chunk by chunk straight into the shot store, and the seconds spent reading.

    Each chunk is converted, un-georeferenced (a file in the world frame) and written, so that
    a file of any size is read in memory for one chunk; the shots are those the whole-file
    reading gives, to the bit (the navigation's float32 positions are offsets from the mean of
    the run's positions, which are kept in float64 on disk until every chunk is in).
    """
    source, gps_week = str(path), drive.project.config.trajectory.gps_week
    reading = 0.0
    with stream_points(path, crs=crs, gps_week=gps_week) as stream:
        _check_week(stream.time_encoding, stream.gps_week, drive.trajectory, path)
        n = stream.n
        if store.on_disk:  # what the reading holds on disk at its most, 104 B a shot
            store.check_room(104 * n, source, n)
        x, t = store.empty((n, 3), np.float64), store.empty((n,), np.float64)
        p, R = store.empty((n, 3), np.float64), store.empty((n, 3, 3), np.float32)
        done = 0
        chunks = iter(stream.chunks)
        while True:
            ta = time.perf_counter()
            chunk = next(chunks, None)
            reading += time.perf_counter() - ta
            if chunk is None:
                break
            xyz, times = chunk
            sl = slice(done, done + len(times))
            t[sl] = times
            if points_frame == "scanner":
                x[sl] = xyz
                p[sl], R[sl] = drive.local.interpolate(times, source=source)
            else:
                p_local = drive.frame.ecef_to_local(stream.crs.to_ecef(*xyz.T, source=source))
                x[sl] = ungeoreference_into(p_local, times, drive.local, mounting, p[sl], R[sl],
                                            source=source)
            done += len(times)
    origin = p.mean(axis=0)
    offset = store.empty((n, 3), np.float32)
    for start in range(0, n, CHUNK):
        sl = slice(start, start + CHUNK)
        offset[sl] = p[sl] - origin
    store.discard(p)
    del p
    navigation = ShotNavigation(origin, store.seal(offset), store.seal(R))
    return (Run(path.stem, scanner, path, store.seal(x), store.seal(t), stream.crs, None,
                navigation), reading)

