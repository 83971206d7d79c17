"""CSV trajectories (a header line naming the columns, one epoch a line) and the format dispatch.

What the columns mean is set by :class:`~graphcal.config.CsvTrajectoryConfig`:

- time: ``time_column * time_scale + time_offset_s`` must give GPS seconds of week.
- positions: ``geodetic`` (lat, lon in ``angle_unit``, ellipsoidal height in m) or ``ecef``
  (x, y, z in m). ``local`` is refused: the reader has no project origin to anchor it.
- attitude: ``rph_ned`` (roll, pitch, heading of body -> NED, ``R_ned_body = Rz(h) Ry(p) Rx(r)``;
  with ``wander_column`` the heading is the platform heading and true heading = heading - wander),
  ``rpy_ecef`` (``R_ecef_body = Rz(yaw) Ry(pitch) Rx(roll)``, angles of the body-to-ECEF
  rotation, not local-level angles), ``quaternion_ned`` / ``quaternion_ecef`` (w, x, y, z of body -> NED / ECEF).

Everything becomes a :class:`~graphcal.trajectory.Trajectory` (geodetic radians, ellipsoidal
height, roll/pitch/true heading of body -> NED at each epoch's own position). Velocities,
accelerations and angular rates are not in such files and are left at zero.
"""

from __future__ import annotations

import csv
import os
import warnings
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from graphcal.config import CsvTrajectoryConfig, TrajectoryConfig
from graphcal.errors import ConfigError, InputError
from graphcal.geodesy import R_ecef_ned, ecef_to_geodetic
from graphcal.io.sbet import read_sbet
from graphcal.rotations import matrix_to_rpy, quaternion_to_matrix, rpy_to_matrix
from graphcal.trajectory import Trajectory

Array = NDArray[np.float64]


ENCODING = "utf-8-sig"  # UTF-8, with or without the byte order mark spreadsheets write


def _read_header(path: Path, delimiter: str) -> list[str]:
    try:
        with path.open(newline="", encoding=ENCODING) as f:
            row = next(csv.reader(f, delimiter=delimiter), None)
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text (UTF-8) CSV file") from None
    except csv.Error as exc:
        raise InputError(f"{path}: the header line is not CSV ({exc})") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read the trajectory ({exc.strerror})") from None
    if not row:
        raise InputError(f"{path}: empty trajectory CSV; the first line must name the columns")
    return [name.strip() for name in row]


def _shown_header(header: list[str]) -> str:
    """The header's names for a message: printable characters only, at most 120 of them."""
    text = ", ".join(header)
    text = "".join(c if c.isprintable() else "?" for c in text)
    return text if len(text) <= 120 else text[:117] + "..."


def _is_number(cell: str) -> bool:
    """What np.loadtxt reads as a float: Python's float() without '_' or non-ASCII digits."""
    try:
        float(cell)
    except ValueError:
        return False
    return cell.isascii() and "_" not in cell


def _locate_bad_value(path: Path, delimiter: str, usecols: list[int], names: list[str]) -> str:
    """Slow path, only after loadtxt failed: describe the first cell that is not a number."""
    with path.open(newline="", encoding=ENCODING) as f:
        reader = csv.reader(f, delimiter=delimiter)
        next(reader, None)
        try:
            for line_no, row in enumerate(reader, start=2):
                if not row or all(not cell.strip() for cell in row):
                    continue
                for col, name in zip(usecols, names):
                    if col >= len(row):
                        return f"line {line_no} has {len(row)} fields, no column {name!r}"
                    if not _is_number(row[col]):
                        return f"line {line_no}, column {name!r}: {row[col][:40]!r} is not a number"
        except csv.Error as exc:
            return f"line {reader.line_num} is not CSV ({exc})"
        except UnicodeDecodeError:
            return f"the text after line {reader.line_num} is not UTF-8"
    return "a value could not be read as a number"


def _load_columns(path: Path, cfg: CsvTrajectoryConfig, names: list[str]) -> dict[str, Array]:
    header = _read_header(path, cfg.delimiter)
    missing = [name for name in names if name not in header]
    if missing:
        others = [d for d in (";", "\t", "|", " ") if d != cfg.delimiter and d in header[0]]
        fix = (f"set [trajectory.csv] delimiter = {others[0]!r}" if len(header) == 1 and others
               else "fix the file or [trajectory.csv] in the project file")
        raise InputError(f"{path}: no column {missing[0]!r} (the header has "
                         f"{_shown_header(header)}); {fix}")
    usecols = [header.index(name) for name in names]
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", ".*input contained no data")  # too few: said below
            data = np.loadtxt(path, delimiter=cfg.delimiter, skiprows=1, usecols=usecols,
                              dtype=np.float64, ndmin=2, encoding=ENCODING, quotechar='"')
    except ValueError:
        raise InputError(f"{path}: {_locate_bad_value(path, cfg.delimiter, usecols, names)}; "
                         "every value must be a number") from None
    columns = {name: data[:, k] for k, name in enumerate(names)}
    # Large integer stamps (nanoseconds since 1970 exceed 2**53) lose digits as float64: reread the
    # time column as int64 when it is integral, and scale relative to the first epoch.
    if len(data) and np.all(np.abs(data[:, 0]) > 2.0**53):
        try:
            columns["__time_int__"] = np.loadtxt(
                path, delimiter=cfg.delimiter, skiprows=1, usecols=usecols[0], dtype=np.int64,
                ndmin=1, encoding=ENCODING, quotechar='"')
        except (ValueError, OverflowError):
            pass
    for k, name in enumerate(names):
        bad = ~np.isfinite(data[:, k])
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"{path}: record {i} (line {i + 2}) has a non-finite {name!r}; "
                             "the trajectory file is corrupt, export it again")
    return columns


def _times(columns: dict[str, Array], cfg: CsvTrajectoryConfig) -> Array:
    if "__time_int__" in columns:
        t_int = columns["__time_int__"]
        ref = int(t_int[0])
        return (t_int - ref).astype(np.float64) * cfg.time_scale + (ref * cfg.time_scale
                                                                     + cfg.time_offset_s)
    return columns[cfg.time_column] * cfg.time_scale + cfg.time_offset_s


def _check_increasing(time: Array, path: Path) -> None:
    step = np.diff(time)
    if np.any(step <= 0):
        i = int(np.argmax(step <= 0)) + 1
        raise InputError(
            f"{path}: time is not increasing at record {i} (line {i + 2}: {time[i - 1]:.6f} -> "
            f"{time[i]:.6f} s); sort the file or remove duplicate epochs"
        )


def read_csv_trajectory(path: str | os.PathLike[str], cfg: CsvTrajectoryConfig,
                        gps_week: int | None = None) -> Trajectory:
    """Read a CSV trajectory described by ``cfg`` into a validated :class:`Trajectory`.

    Raises
    ------
    InputError
        Missing file or column, a value that is not a number, NaN, non-increasing time (the
        message names the file, the column or the record and its line).
    ConfigError
        ``position = "local"``, or a wander column with an attitude other than ``rph_ned``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: trajectory file not found; check [trajectory] path")
    if cfg.position == "local":
        raise ConfigError(f"{path}: [trajectory.csv] position = 'local' is not supported (a CSV "
                          "has no origin to anchor it); export geodetic or ECEF positions")
    quaternion = cfg.attitude.startswith("quaternion")
    if len(cfg.attitude_columns) != (4 if quaternion else 3):
        raise ConfigError(f"{path}: [trajectory.csv] attitude = {cfg.attitude!r} needs "
                          f"{4 if quaternion else 3} attitude_columns, got "
                          f"{len(cfg.attitude_columns)}; fix attitude_columns")
    if cfg.wander_column is not None and cfg.attitude != "rph_ned":
        raise ConfigError(f"{path}: [trajectory.csv] wander_column only applies to attitude = "
                          "'rph_ned' (platform heading); remove it")

    names = [cfg.time_column, *cfg.position_columns, *cfg.attitude_columns]
    if cfg.wander_column is not None:
        names.append(cfg.wander_column)
    columns = _load_columns(path, cfg, names)
    time = _times(columns, cfg)
    if len(time) < 2:
        raise InputError(f"{path}: holds {len(time)} record(s); a trajectory needs at least 2")
    _check_increasing(time, path)
    to_rad = np.pi / 180.0 if cfg.angle_unit == "deg" else 1.0

    pos = [columns[c] for c in cfg.position_columns]
    if cfg.position == "geodetic":
        lat, lon, height = pos[0] * to_rad, pos[1] * to_rad, pos[2].copy()
    else:
        lat, lon, height = ecef_to_geodetic(np.stack(pos, -1))

    att = [columns[c] for c in cfg.attitude_columns]
    wander = np.zeros_like(time)
    if cfg.attitude == "rph_ned":
        roll, pitch, heading = (a * to_rad for a in att)
        if cfg.wander_column is not None:
            wander = columns[cfg.wander_column] * to_rad
            heading = np.angle(np.exp(1j * (heading - wander)))
    else:
        if quaternion:
            q = np.stack(att, -1)
            norm = np.linalg.norm(q, axis=-1)
            if np.any(norm < 0.5):
                i = int(np.argmax(norm < 0.5))
                raise InputError(f"{path}: record {i} (line {i + 2}) has a quaternion of norm "
                                 f"{norm[i]:.3g}; expected unit quaternions w, x, y, z")
            R = quaternion_to_matrix(q)
        else:
            R = rpy_to_matrix(att[0] * to_rad, att[1] * to_rad, att[2] * to_rad)
        if cfg.attitude.endswith("ecef"):
            R = np.swapaxes(R_ecef_ned(lat, lon), -1, -2) @ R  # R_ned_body = R_ned_ecef R_ecef_body
        rpy = matrix_to_rpy(R)
        roll, pitch, heading = rpy[:, 0], rpy[:, 1], rpy[:, 2]

    traj = Trajectory(time=time, lat=np.asarray(lat, np.float64), lon=np.asarray(lon, np.float64),
                      height=np.asarray(height, np.float64), roll=np.ascontiguousarray(roll),
                      pitch=np.ascontiguousarray(pitch), heading=np.ascontiguousarray(heading),
                      wander=wander, source=str(path), gps_week=gps_week)
    traj.validate()
    return traj


def read_trajectory(path: str | os.PathLike[str], traj_cfg: TrajectoryConfig) -> Trajectory:
    """Read the trajectory of a project: SBET or CSV according to ``traj_cfg.format``."""
    if traj_cfg.format == "sbet":
        return read_sbet(path, gps_week=traj_cfg.gps_week)
    if traj_cfg.format == "csv":
        return read_csv_trajectory(path, traj_cfg.csv, gps_week=traj_cfg.gps_week)
    raise ConfigError(f"{path}: [trajectory] format = {traj_cfg.format!r} is unknown; use 'sbet' "
                      "or 'csv'")
