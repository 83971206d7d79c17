"""Per-revolution scans of a spinning lidar (Velodyne, Ouster, Hesai) in the sensor frame.

The contract every scan reader returns (../shared/CONVENTIONS.md, "Spinning lidars"): :class:`Scan`.
One entry point, :func:`read_scans` (lazy: one scan in memory at a time), and a cheap
:func:`scan_index` (stamps and sources without the points where the format allows it). The ``scans``
key of a ``[[scanner]]`` names either

- a folder of per-scan files: PCD (:mod:`graphcal.io.pcd`), PLY (:mod:`graphcal.io.ply`) or the Leo
  ``.bin`` layout (5 little-endian float32 a point: x, y, z, intensity, time; NaN rows are dropped);
- a ROS 1 ``.bag``, a ROS 2 bag folder or an ``.mcap`` file with sensor_msgs/PointCloud2
  (:mod:`graphcal.io.rosbag`).

Every format yields a :class:`RawCloud` (the named fields as stored); :func:`cloud_to_scan` turns
it into a :class:`Scan` with one rule for all formats:

Time field
    The first of ``time``, ``t``, ``timestamp`` (or ``time_field``). Integer fields are
    nanoseconds (Ouster's uint32 ``t``); float fields are seconds, or nanoseconds when their
    magnitude exceeds 1e12 (a float ``timestamp`` in ns).
Absolute or relative (``time_base = "auto"``)
    A scan whose median time is within 10 s of zero is relative to the scan's stamp (the file name
    or the message header); a median above 1e8 s is Unix time (UTC, as ROS stamps); a median in
    [0, 604800) s is already GPS seconds of week. Anything else, a relative scan without a stamp,
    or absolute times more than 10 s from the stamp, is an :class:`~graphcal.errors.InputError`.
    ``time_base = "relative" | "unix" | "gps"`` forces one reading.
Stamps
    File names that are stamps: ``SEC_NSEC`` (Unix; NSEC is an integer of nanoseconds, not
    always zero-padded: ``1766566979_57446656`` is .057446656 s, as the Leo scans and ROS
    tools write them), 16 or more digits (Unix ns), or a decimal number of seconds (Unix above
    1e8, else GPS seconds of week). Other names (``000123.pcd``) carry no stamp; the scan's stamp
    is then its first point's time. Header stamps of ROS messages are Unix time.
Constant time (the Leo recorder bug)
    When every point of a scan has the same time and the cloud is organised (the reader knows each
    point's firing column: the Leo ``.bin`` is column-major with ``rings`` points a column, an
    organised PCD or PointCloud2 is ring-major with one row per ring), the time is rebuilt as
    ``time + column * revolution_s / columns`` (``rebuild_time = "auto"``; ``columns``: the scan's
    own column count unless given). An unorganised cloud
    with constant times is refused unless ``rebuild_time = "never"``.

All times end in GPS seconds of week (the trajectory's time, CONVENTIONS "Time"); the one
conversion from Unix time is :func:`unix_to_gps`. A drive that crosses the end of a GPS week is
not supported (its seconds of week would wrap).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from graphcal.errors import InputError

if TYPE_CHECKING:
    from graphcal.config import Project, ScannerConfig

TIME_FIELDS = ("time", "t", "timestamp")
SECONDS_PER_WEEK = 604800
#: Unix time of the GPS epoch, 1980-01-06 00:00:00 UTC.
GPS_EPOCH_UNIX_S = 315964800
#: Dates (UTC) from which GPS time leads UTC by one more second: 1 s in mid-1981 ... 18 s in 2017.
_LEAP_DATES = ("1981-07-01", "1982-07-01", "1983-07-01", "1985-07-01", "1988-01-01", "1990-01-01",
               "1991-01-01", "1992-07-01", "1993-07-01", "1994-07-01", "1996-01-01", "1997-07-01",
               "1999-01-01", "2006-01-01", "2009-01-01", "2012-07-01", "2015-07-01", "2017-01-01")
_LEAP_UNIX_S = np.array([int(datetime.fromisoformat(d).replace(tzinfo=UTC).timestamp())
                         for d in _LEAP_DATES], np.int64)

RELATIVE_LIMIT_S = 10.0     # |median time| below this: relative to the stamp
UNIX_MIN_S = 1e8            # above: Unix seconds (1973 on); below one week: GPS seconds of week
FLOAT_NS_MIN = 1e12         # a float time field larger than this is in nanoseconds

TimeBase = Literal["auto", "relative", "unix", "gps"]
RebuildTime = Literal["auto", "always", "never"]


@dataclass(frozen=True)
class Scan:
    """One revolution of a spinning lidar.

    Attributes
    ----------
    x_lidar : (N, 3) float64, metres in the lidar frame (x forward, y left, z up for Velodyne);
        no NaN rows.
    t : (N,) float64, GPS seconds of week of each point as stamped by the lidar clock (a point
        stamped t was measured at t - time_offset_s).
    stamp : float, GPS seconds of week of the scan (its file name or message header).
    source : str, the file (and message) it came from, for error messages.
    ring : (N,) int16 or None, the laser ring of each point when the format carries it.
    intensity : (N,) float32 or None.
    gps_week : int or None, the GPS week when the times came from Unix time (else unknown).
    """

    x_lidar: np.ndarray
    t: np.ndarray
    stamp: float
    source: str
    ring: np.ndarray | None = None
    intensity: np.ndarray | None = None
    gps_week: int | None = None

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class ScanOptions:
    """How to read the per-point times (the module docstring has the rules).

    Attributes
    ----------
    time_field : name of the per-point time field; None: the first of time, t, timestamp.
    time_base : "auto", or force "relative" (to the stamp), "unix" or "gps" (seconds of week).
    rebuild_time : "auto" (when constant within an organised scan), "always" or "never".
    revolution_s : duration of one revolution, for a rebuilt time, s.
    rings : points per firing column of the Leo ``.bin`` layout.
    columns : firing columns of a full revolution, for a rebuilt time (a column is
        ``revolution_s / columns`` after the previous one); None: the scan's own column count
        (a scan short of a few columns then spreads them over the revolution: 0.1 % of it
        for the Leo scans of 1822 instead of 1824 columns).
    topic : PointCloud2 topic of a bag; None: the only PointCloud2 topic.
    """

    time_field: str | None = None
    time_base: TimeBase = "auto"
    rebuild_time: RebuildTime = "auto"
    revolution_s: float = 0.1
    rings: int = 16
    topic: str | None = None
    columns: int | None = None


@dataclass
class RawCloud:
    """The fields of one stored scan, as stored (before any time rule).

    Attributes
    ----------
    fields : name -> (N,) array in the stored dtype (x, y, z, and whatever else the file holds).
    source : file (and message) name for error messages.
    stamp : the stamp of the file name or message header, or None: an int is Unix time in
        nanoseconds (exact), a float is seconds (Unix above 1e8, else GPS seconds of week).
    column : (N,) int64 firing column of each point when the cloud is organised, else None.
    n_columns : number of firing columns when ``column`` is given.
    """

    fields: dict[str, np.ndarray]
    source: str
    stamp: int | float | None = None
    column: NDArray[np.int64] | None = None
    n_columns: int = 0


@dataclass(frozen=True)
class ScanInfo:
    """What :func:`scan_index` knows of a scan without reading its points.

    Attributes
    ----------
    source : the file (and message).
    stamp : GPS seconds of week from the file name or header, or None (name is no stamp).
    n_points : stored points (NaN rows included), or None when unknown without reading.
    """

    source: str
    stamp: float | None
    n_points: int | None


class ScanReader(Protocol):
    """A source of scans: a folder of per-scan files, or a bag."""

    path: Path

    def index(self) -> list[ScanInfo]:
        """Stamps and sources of the scans in order, without reading their points."""
        ...

    def clouds(self) -> Iterator[RawCloud]:
        """The stored clouds in order, one at a time."""
        ...


# ----------------------------------------------------------------------------------- time base
def unix_to_gps(t_unix: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Unix time (UTC) to GPS seconds of week and GPS week, with the leap seconds.

    Parameters
    ----------
    t_unix : seconds (float) or nanoseconds (integer dtype) since 1970-01-01 UTC; integers are
        converted exactly (float64 Unix seconds resolve about 0.2 microseconds today).

    Returns
    -------
    (seconds of week (float64), week (int64)), shaped like the input.
    """
    t = np.asarray(t_unix)
    if np.issubdtype(t.dtype, np.integer):
        ns = t.astype(np.int64)
        leap = np.searchsorted(_LEAP_UNIX_S, ns // 1_000_000_000, side="right")
        gps_ns = ns - GPS_EPOCH_UNIX_S * 1_000_000_000 + leap * 1_000_000_000
        week_ns = SECONDS_PER_WEEK * 1_000_000_000
        week = gps_ns // week_ns
        return (gps_ns - week * week_ns).astype(np.float64) * 1e-9, week
    t = t.astype(np.float64)
    leap = np.searchsorted(_LEAP_UNIX_S, np.floor(t), side="right")
    week = np.floor((t - GPS_EPOCH_UNIX_S + leap) / SECONDS_PER_WEEK).astype(np.int64)
    return (t - GPS_EPOCH_UNIX_S + leap) - week * SECONDS_PER_WEEK, week


def unix_to_gps_offset_s(t_unix_s: float) -> float:
    """What to add to Unix seconds near ``t_unix_s`` to get GPS seconds of its week.

    The ``[trajectory.csv] time_offset_s`` of a trajectory stamped in Unix time (as the Leo
    drive's): valid within that GPS week and while no leap second intervenes.
    """
    sow, _ = unix_to_gps(np.float64(t_unix_s))
    return float(np.round(float(sow) - t_unix_s))


def stamp_to_gps(stamp: float, *, source: str) -> tuple[float, int | None]:
    """A stamp (int: Unix ns; float: seconds, Unix above 1e8 else GPS seconds of week)."""
    if isinstance(stamp, (int, np.integer)):
        sow, week = unix_to_gps(np.int64(stamp))
        return float(sow), int(week)
    if stamp > UNIX_MIN_S:
        sow, week = unix_to_gps(np.float64(stamp))
        return float(sow), int(week)
    if 0.0 <= stamp < SECONDS_PER_WEEK:
        return float(stamp), None
    raise InputError(f"{source}: stamp {stamp} is neither Unix time nor GPS seconds of week; "
                     "name the scans SEC_NSEC (Unix) or by GPS seconds of week")


_SEC_NSEC = re.compile(r"^(\d+)_(\d{1,9})$")
_NS = re.compile(r"^\d{16,}$")
_SECONDS = re.compile(r"^\d+\.\d+$")


def stamp_from_name(path: Path) -> int | float | None:
    """The stamp a file name carries (int: Unix ns, float: seconds), or None (module docstring)."""
    stem = path.stem
    if m := _SEC_NSEC.match(stem):
        return int(m.group(1)) * 1_000_000_000 + int(m.group(2))
    if _NS.match(stem):
        return int(stem)
    if _SECONDS.match(stem):
        return float(stem)
    return None


def _time_seconds(values: np.ndarray) -> np.ndarray:
    """A time field in seconds: integers are ns, floats are s unless larger than 1e12 (ns)."""
    if np.issubdtype(values.dtype, np.integer):
        return values.astype(np.float64) * 1e-9
    t = values.astype(np.float64)
    finite = t[np.isfinite(t)]
    if len(finite) and np.abs(finite).max() > FLOAT_NS_MIN:
        return t * 1e-9
    return t


def _absolute_times(values: np.ndarray, stamp: float | None, base: TimeBase,
                    source: str) -> tuple[np.ndarray, int | None]:
    """Per-point GPS seconds of week (and week, when from Unix) from a time field."""
    t = _time_seconds(values)
    median = float(np.median(t))
    if base == "auto":
        base = ("relative" if abs(median) < RELATIVE_LIMIT_S else
                "unix" if median > UNIX_MIN_S else
                "gps" if 0.0 <= median < SECONDS_PER_WEEK else "bad")  # type: ignore[assignment]
    week = None
    if base == "relative":
        if stamp is None:
            raise InputError(f"{source}: the point times are relative (median {median:.3f} s) "
                             "but the file name is no stamp; name the scans SEC_NSEC or by GPS "
                             "seconds of week, or store absolute times")
        return stamp + t, None
    if base == "unix":
        exact_ns = np.issubdtype(values.dtype, np.integer) and values.dtype.itemsize == 8
        t, weeks = unix_to_gps(values.astype(np.int64) if exact_ns else t)
        week = int(weeks[0])
    elif base != "gps":
        raise InputError(f"{source}: point times (median {median:.1f} s) are neither relative, "
                         "Unix time nor GPS seconds of week; set time_base in [[scanner]]")
    if stamp is not None and abs(float(np.median(t)) - stamp) > RELATIVE_LIMIT_S:
        raise InputError(f"{source}: the point times (GPS {float(np.median(t)):.3f} s of week) "
                         f"are {float(np.median(t)) - stamp:+.1f} s from the stamp "
                         f"({stamp:.3f}); set time_base in [[scanner]] or fix the file names")
    return t, week


def cloud_to_scan(cloud: RawCloud, options: ScanOptions = ScanOptions()) -> Scan:
    """Apply the time rules of the module docstring to one stored cloud.

    Raises
    ------
    InputError
        No x/y/z or time field, no valid point, relative times without a stamp, times that
        disagree with the stamp, or constant times that cannot be rebuilt.
    """
    f, source = cloud.fields, cloud.source
    missing = [k for k in ("x", "y", "z") if k not in f]
    if missing:
        raise InputError(f"{source}: no field {'/'.join(missing)} (fields: {', '.join(f)}); "
                         "scans need x, y, z in metres in the lidar frame")
    names = (options.time_field,) if options.time_field else TIME_FIELDS
    time_name = next((n for n in names if n in f), None)
    if time_name is None:
        raise InputError(f"{source}: no per-point time field {' / '.join(names)} (fields: "
                         f"{', '.join(f)}); set time_field in [[scanner]]")
    x = np.stack([f["x"], f["y"], f["z"]], axis=1).astype(np.float64)
    raw_t = f[time_name]
    valid = np.isfinite(x).all(axis=1)
    if np.issubdtype(raw_t.dtype, np.floating):
        valid &= np.isfinite(raw_t)
    if not valid.any():
        raise InputError(f"{source}: no valid point ({len(valid)} stored, all NaN); remove the "
                         "file or re-export the scan")
    stamp, week = (None, None) if cloud.stamp is None else stamp_to_gps(cloud.stamp, source=source)
    t_valid = raw_t[valid]
    t, t_week = _absolute_times(t_valid, stamp, options.time_base, source)
    week = t_week if t_week is not None else week
    constant = len(t) > 1 and float(np.ptp(t_valid.astype(np.float64))) == 0.0
    if options.rebuild_time == "always" or (options.rebuild_time == "auto" and constant):
        if cloud.column is None or cloud.n_columns <= 0:
            raise InputError(f"{source}: the time field '{time_name}' is constant within the scan"
                             " and the cloud is not organised, so per-point times cannot be "
                             "rebuilt; export per-point times or set rebuild_time = \"never\" "
                             "in [[scanner]]")
        t = t + cloud.column[valid] * (options.revolution_s / (options.columns or cloud.n_columns))
    ring = f["ring"][valid].astype(np.int16) if "ring" in f else None
    intensity = f["intensity"][valid].astype(np.float32) if "intensity" in f else None
    if stamp is None:
        stamp = float(t.min())
    return Scan(x[valid], t, float(stamp), source, ring, intensity, week)


# ------------------------------------------------------------------------------ Leo .bin layout
LEO_BIN_FIELDS = ("x", "y", "z", "intensity", "time")


def read_leo_bin(path: Path, options: ScanOptions = ScanOptions()) -> RawCloud:
    """One Leo ``.bin`` scan: little-endian float32 records x, y, z, intensity, time.

    The cloud is organised column-major (``options.rings`` points a firing column).
    """
    size = path.stat().st_size
    record = 4 * len(LEO_BIN_FIELDS)
    if size == 0 or size % record:
        raise InputError(f"{path}: {size} bytes is not a whole number of {record}-byte records "
                         "(x, y, z, intensity, time float32); the scan is truncated or not in "
                         "the Leo .bin layout")
    data = np.fromfile(path, dtype="<f4").reshape(-1, len(LEO_BIN_FIELDS))
    n = len(data)
    organised = n % options.rings == 0
    return RawCloud({k: data[:, i] for i, k in enumerate(LEO_BIN_FIELDS)}, str(path),
                    stamp_from_name(path),
                    np.arange(n, dtype=np.int64) // options.rings if organised else None,
                    n // options.rings if organised else 0)


# ------------------------------------------------------------------------------ folder of files
def _file_readers() -> dict[str, Callable[[Path, ScanOptions], RawCloud]]:
    from graphcal.io.pcd import read_pcd
    from graphcal.io.ply import read_ply

    return {".pcd": lambda p, o: read_pcd(p), ".ply": lambda p, o: read_ply(p),
            ".bin": read_leo_bin}


def _point_count(path: Path) -> int | None:
    if path.suffix.lower() == ".bin":
        return path.stat().st_size // (4 * len(LEO_BIN_FIELDS))
    if path.suffix.lower() == ".pcd":
        from graphcal.io.pcd import read_pcd_header

        return read_pcd_header(path).points
    from graphcal.io.ply import read_ply_vertex_count

    return read_ply_vertex_count(path)


@dataclass
class FolderReader:
    """A folder of per-scan files of one format (PCD, PLY or Leo .bin), in stamp or name order
    (or one such file)."""

    path: Path
    options: ScanOptions = field(default_factory=ScanOptions)

    def files(self) -> list[Path]:
        readers = _file_readers()
        if self.path.is_file():
            return [self.path]
        files = [p for p in self.path.iterdir() if p.is_file() and p.suffix.lower() in readers]
        if not files:
            raise InputError(f"{self.path}: no scan files (.pcd, .ply, .bin) in the folder; "
                             "check the scans key of [[scanner]]")
        kinds = sorted({p.suffix.lower() for p in files})
        if len(kinds) > 1:
            raise InputError(f"{self.path}: scan files of several formats ({', '.join(kinds)}); "
                             "keep one format a folder")
        stamps = [stamp_from_name(p) for p in files]
        if all(s is not None for s in stamps):
            order = sorted(range(len(files)), key=lambda i: (float(stamps[i]), files[i].name))
        else:
            order = sorted(range(len(files)), key=lambda i: files[i].name)
        return [files[i] for i in order]

    def index(self) -> list[ScanInfo]:
        out = []
        for p in self.files():
            s = stamp_from_name(p)
            out.append(ScanInfo(str(p), None if s is None else stamp_to_gps(s, source=str(p))[0],
                                _point_count(p)))
        return out

    def clouds(self) -> Iterator[RawCloud]:
        readers = _file_readers()
        for p in self.files():
            try:
                cloud = readers[p.suffix.lower()](p, self.options)
            except OSError as exc:
                raise InputError(f"{p}: cannot read the scan ({exc.strerror or exc}); check the "
                                 "file and its permissions") from None
            yield cloud


_BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def open_scans(path: str | Path, options: ScanOptions = ScanOptions()) -> ScanReader:
    """The reader of a ``scans`` key: a folder of files, a ROS 2 bag folder, a .bag or .mcap."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: scans not found; the scans key of [[scanner]] names a folder "
                         "of scan files or a ROS bag / MCAP file, relative to the project file")
    if path.is_file() and path.suffix.lower() in _BAG_SUFFIXES or \
            path.is_dir() and (path / "metadata.yaml").is_file():
        from graphcal.io.rosbag import BagReader

        return BagReader(path, options)
    if path.is_dir() or path.suffix.lower() in _file_readers():
        return FolderReader(path, options)
    raise InputError(f"{path}: not a folder of scans nor a ROS bag (.bag, .mcap, bag folder)")


def read_scans(path: str | Path, *, time_field: str | None = None, time_base: TimeBase = "auto",
               rebuild_time: RebuildTime = "auto", revolution_s: float = 0.1, rings: int = 16,
               topic: str | None = None, columns: int | None = None) -> Iterator[Scan]:
    """The scans of a folder or bag, lazily, in time order.

    Parameters
    ----------
    path : a folder of per-scan PCD / PLY / Leo .bin files (or one such file), a ROS 1 .bag, a
        ROS 2 bag folder or an .mcap file.
    time_field, time_base, rebuild_time, revolution_s, rings, topic, columns : see
        :class:`ScanOptions`.

    Yields
    ------
    Scan
        One revolution at a time (GPS seconds of week, lidar frame, NaN rows dropped).

    Raises
    ------
    InputError
        A missing path, an unreadable, empty or inconsistent scan (one line naming it).
    """
    options = ScanOptions(time_field, time_base, rebuild_time, revolution_s, rings, topic, columns)
    reader = open_scans(path, options)
    for cloud in reader.clouds():
        yield cloud_to_scan(cloud, options)


def read_scanner_scans(project: Project, scanner: ScannerConfig) -> Iterator[Scan]:
    """The scans of a ``[[scanner]]`` with a ``scans`` key, read with its time settings.

    Raises
    ------
    InputError
        As :func:`read_scans`; also when the scanner has runs instead of scans.
    """
    if scanner.scans is None:
        raise InputError(f"{project.path}: scanner {scanner.name!r} has runs, not scans")
    return read_scans(project.resolve(scanner.scans), time_field=scanner.time_field,
                      time_base=scanner.time_base, rebuild_time=scanner.rebuild_time,
                      revolution_s=scanner.revolution_s, topic=scanner.topic)


def scan_index(path: str | Path, *, topic: str | None = None) -> list[ScanInfo]:
    """Sources, stamps (GPS seconds of week) and point counts of the scans, without their points."""
    return open_scans(path, ScanOptions(topic=topic)).index()
