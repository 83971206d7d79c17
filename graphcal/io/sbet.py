"""Applanix SBET trajectories and their smrmsg accuracy files (../shared/CONVENTIONS.md).

SBET: no header, records of 17 little-endian float64: time (GPS s of week), latitude, longitude
(rad), ellipsoidal height (m), x/y/z velocity (m/s, wander frame), roll, pitch, platform heading,
wander angle (rad), x/y/z body acceleration, x/y/z body angular rate.
smrmsg: no header, records of 10 little-endian float64: time, north/east/down position RMS (m),
north/east/down velocity RMS (m/s), roll/pitch/heading RMS (arc-minutes).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from graphcal.errors import InputError
from graphcal.io.atomic import write_bytes_atomic
from graphcal.trajectory import Trajectory, TrajectoryAccuracy

SBET_FIELDS = 17
SMRMSG_FIELDS = 10
ARCMIN = np.pi / (180.0 * 60.0)


def _read_records(path: str | os.PathLike[str], n_fields: int, kind: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: {kind} file not found; check [trajectory] in the project file")
    size = path.stat().st_size
    record = 8 * n_fields
    if size == 0:
        raise InputError(f"{path}: {kind} file is empty")
    if size % record:
        raise InputError(
            f"{path}: size {size} bytes is not a whole number of {record}-byte {kind} records "
            f"(record {size // record} is cut short after {size % record} bytes); the file is "
            "truncated or not an Applanix " + kind
        )
    return np.fromfile(path, dtype="<f8").reshape(-1, n_fields)


def read_sbet(path: str | os.PathLike[str], gps_week: int | None = None) -> Trajectory:
    """Read an SBET; validates sizes, times, NaN and angle ranges, naming the bad record."""
    rec = _read_records(path, SBET_FIELDS, "SBET")
    bad = ~np.isfinite(rec).all(axis=1)
    if bad.any():
        raise InputError(f"{path}: SBET record {int(np.argmax(bad))} contains NaN or infinity; "
                         "export the trajectory again")
    platform_heading, wander = rec[:, 9], rec[:, 10]
    traj = Trajectory(
        time=rec[:, 0].copy(), lat=rec[:, 1].copy(), lon=rec[:, 2].copy(), height=rec[:, 3].copy(),
        velocity=rec[:, 4:7].copy(), roll=rec[:, 7].copy(), pitch=rec[:, 8].copy(),
        heading=np.angle(np.exp(1j * (platform_heading - wander))),
        wander=wander.copy(), acceleration=rec[:, 11:14].copy(), angular_rate=rec[:, 14:17].copy(),
        source=str(path), gps_week=gps_week,
    )
    traj.validate()
    return traj


def write_sbet(path: str | os.PathLike[str], traj: Trajectory) -> None:
    """Write an SBET (atomically); platform heading = true heading + wander angle."""
    rec = np.empty((len(traj), SBET_FIELDS), dtype="<f8")
    rec[:, 0], rec[:, 1], rec[:, 2], rec[:, 3] = traj.time, traj.lat, traj.lon, traj.height
    rec[:, 4:7] = traj.velocity
    rec[:, 7], rec[:, 8] = traj.roll, traj.pitch
    rec[:, 9] = np.mod(traj.heading + traj.wander, 2 * np.pi)
    rec[:, 10] = traj.wander
    rec[:, 11:14], rec[:, 14:17] = traj.acceleration, traj.angular_rate
    write_bytes_atomic(path, rec.tobytes())


def read_smrmsg(path: str | os.PathLike[str]) -> TrajectoryAccuracy:
    """Read an smrmsg accuracy file; attitude RMS comes back in radians."""
    rec = _read_records(path, SMRMSG_FIELDS, "smrmsg")
    acc = TrajectoryAccuracy(
        time=rec[:, 0].copy(), position_rms=rec[:, 1:4].copy(), velocity_rms=rec[:, 4:7].copy(),
        attitude_rms=rec[:, 7:10] * ARCMIN, source=str(path),
    )
    acc.validate()
    return acc


def write_smrmsg(path: str | os.PathLike[str], acc: TrajectoryAccuracy) -> None:
    """Write an smrmsg file (atomically); attitude RMS converted to arc-minutes."""
    rec = np.empty((len(acc.time), SMRMSG_FIELDS), dtype="<f8")
    rec[:, 0] = acc.time
    rec[:, 1:4], rec[:, 4:7] = acc.position_rms, acc.velocity_rms
    rec[:, 7:10] = acc.attitude_rms / ARCMIN
    write_bytes_atomic(path, rec.tobytes())


def velocity_ned_to_wander(v_ned: np.ndarray, wander: np.ndarray) -> np.ndarray:
    """NED velocity (N, 3) to the SBET's wander frame (x, y, z), wander angle (N,) in radians.

    The wander frame's x axis points at azimuth -wander (platform heading = heading + wander).
    """
    c, s = np.cos(wander), np.sin(wander)
    vn, ve, vd = v_ned[:, 0], v_ned[:, 1], v_ned[:, 2]
    return np.stack([vn * c - ve * s, vn * s + ve * c, vd], -1)
